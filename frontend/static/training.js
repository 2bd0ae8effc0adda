// Training: start jobs, watch progress, loss curves, cancel / resume / export, policies.

import {
  $, background, $$, PLOT_CONFIG, actionButton, badge, every, fmt, get, guard, h, info, mountChrome, notify, on, post, timeOf,
} from "./common.js";

mountChrome();

let jobs = [];
let selectedJob = null;
let lastMetricsKey = "";

// --- datasets & policies ---------------------------------------------------------------------
async function loadDatasets() {
  const sel = $("#train-dataset");
  const keep = sel.value || new URLSearchParams(location.search).get("dataset");
  const list = await get("/api/datasets");
  sel.replaceChildren(...(list.length ? list.map((d) => h("option", { value: d.dataset }, `${d.dataset} (${d.complete} complete demos)`))
    : [h("option", { value: "" }, "no datasets — record demos first")]));
  if (keep && list.some((d) => d.dataset === keep)) sel.value = keep;
}

async function loadPolicies() {
  const list = await get("/api/policies");
  const tbody = $("#policy-table tbody");
  if (!list.length) { tbody.replaceChildren(h("tr", {}, h("td", { colspan: 7, class: "muted" }, "no policies yet — export a finished job"))); return; }
  tbody.replaceChildren(...list.map((p) => h("tr", { dataset: { policyId: p.id } },
    h("td", { class: "num" }, p.id), h("td", {}, h("a", { href: `/trials?policy=${p.id}`, title: "run trials with it" }, p.name)),
    h("td", {}, p.combo), h("td", {}, p.preset), h("td", {}, p.dataset ?? "—"),
    h("td", { class: "num" }, fmt(p.metrics && p.metrics.test_action_err_mm, 1)), h("td", { class: "muted" }, timeOf(p.created_at)))));
}

// --- jobs table ----------------------------------------------------------------------------
const ACTIVE = ["starting", "running"];

function progressBar(status) {
  const frac = Math.max(0, Math.min(1, status.progress || 0));
  const cls = status.state === "finished" ? "done" : status.state === "failed" ? "failed" : "";
  return h("div", { class: `progress ${cls}`, dataset: { progress: frac.toFixed(3) } },
    h("div", { class: "bar", style: { width: `${100 * frac}%` } }), h("span", { class: "label" }, `${Math.round(100 * frac)}%`));
}

function exportCell(job) {
  const e = job.export;
  if (job.policy_id && (!e || e.state === "finished")) return h("a", { href: `/trials?policy=${job.policy_id}` }, `policy ${job.policy_id}`);
  if (!e) return h("span", { class: "muted" }, "—");
  return h("span", { title: e.message || "" }, badge(e.state), e.state === "failed" ? h("span", { class: "muted" }, " " + (e.message || "")) : null);
}

function actionsCell(job) {
  const state = job.status.state;
  const out = [];
  if (ACTIVE.includes(state)) {
    out.push(actionButton("Cancel", async () => { await post(`/api/jobs/${job.id}/cancel`); info(`job ${job.id}: cancel requested`); await loadJobs(); },
      { class: "small warn", dataset: { action: "cancel" } }));
  }
  if (["cancelled", "failed"].includes(state)) {
    out.push(actionButton("Resume", async () => { await post(`/api/jobs/${job.id}/resume`); info(`job ${job.id} resumed`); await loadJobs(); },
      { class: "small", dataset: { action: "resume" } }));
  }
  const exporting = job.export && job.export.state === "running";
  if (["finished", "cancelled"].includes(state) && !exporting) {
    out.push(actionButton(job.policy_id ? "Re-export" : "Export", async () => {
      await post(`/api/jobs/${job.id}/export`, {});
      info(`job ${job.id}: exporting to ONNX`);
      await loadJobs();
    }, { class: "small primary", dataset: { action: "export" } }));
  }
  return h("div", { class: "row" }, out);
}

function jobSignature(job) { return JSON.stringify([job.status.state, job.export, job.policy_id]); }

function renderJobs() {
  const tbody = $("#job-table tbody");
  if (!jobs.length) { tbody.replaceChildren(h("tr", {}, h("td", { colspan: 8, class: "muted" }, "no jobs yet"))); return; }
  const rows = jobs.map((job) => {
    let tr = tbody.querySelector(`tr[data-job-id="${job.id}"]`);
    const sig = jobSignature(job);
    if (!tr || tr.dataset.sig !== sig) {
      tr = h("tr", { class: "clickable", dataset: { jobId: job.id, state: job.status.state, sig } },
        h("td", { class: "num" }, job.id), h("td", { title: job.run_dir }, `${job.dataset ?? "—"} · `, h("b", {}, job.combo || "—"), ` · ${job.preset ?? "—"}`),
        h("td", { class: "state" }, badge(job.status.state)), h("td", { class: "prog" }), h("td", { class: "job-msg muted" }),
        h("td", { class: "export" }, exportCell(job)), h("td", { class: "muted" }, timeOf(job.created_at)), h("td", {}, actionsCell(job)));
      tr.addEventListener("click", (ev) => { if (!ev.target.closest("button, a")) selectJob(job.id); });
    }
    tr.classList.toggle("selected", job.id === selectedJob);
    const prog = tr.querySelector("td.prog");
    prog.replaceChildren(progressBar(job.status));
    const st = job.status;
    const msg = st.message || (st.epoch !== undefined ? `epoch ${st.epoch}/${st.epochs}, step ${st.step}/${st.total_steps}` : "");
    const msgCell = tr.querySelector("td.job-msg");
    if (msgCell.textContent !== msg) msgCell.textContent = msg;
    msgCell.title = msg;
    return tr;
  });
  tbody.replaceChildren(...rows);
}

async function loadJobs() {
  const before = new Map(jobs.map((j) => [j.id, j]));
  jobs = await get("/api/jobs");
  if (selectedJob === null && jobs.length) selectedJob = jobs[0].id;
  renderJobs();
  for (const j of jobs) {
    const old = before.get(j.id);
    if (old && old.export && old.export.state === "running" && j.export && j.export.state !== "running") {
      notify(`job ${j.id}: export ${j.export.state} — ${j.export.message || ""}`, j.export.state === "finished" ? "info" : "error");
      background(loadPolicies());
    }
    if (old && ACTIVE.includes(old.status.state) && !ACTIVE.includes(j.status.state)) {
      notify(`job ${j.id}: ${j.status.state}${j.status.message ? " — " + j.status.message : ""}`, j.status.state === "finished" ? "info" : "warn");
    }
  }
}

// live progress from the server-sent events: merge into the list, reload when jobs appear / vanish
on("jobs", guard(async (payload) => {
  const ids = new Set(jobs.map((j) => j.id));
  if (payload.length !== jobs.length || payload.some((p) => !ids.has(p.id))) { await loadJobs(); return; }
  let reload = false;
  for (const p of payload) {
    const j = jobs.find((x) => x.id === p.id);
    const exportDone = j.export && j.export.state === "running" && p.export && p.export.state !== "running";
    const stateDone = ACTIVE.includes(j.status.state) && !ACTIVE.includes(p.status.state);
    if (exportDone || stateDone) reload = true;
    Object.assign(j, { status: p.status, export: p.export, policy_id: p.policy_id });
  }
  if (reload) await loadJobs(); else renderJobs();
  if (payload.some((p) => p.id === selectedJob)) background(loadMetrics());
}));

// --- loss curves ---------------------------------------------------------------------------
function selectJob(id) { selectedJob = id; lastMetricsKey = ""; renderJobs(); background(loadMetrics()); }

async function loadMetrics() {
  if (selectedJob === null) return;
  const id = selectedJob;
  const rows = await get(`/api/jobs/${id}/metrics`);
  if (id !== selectedJob) return;
  const logY = $("#log-y").checked;
  const key = JSON.stringify([id, rows.length, rows.length ? rows[rows.length - 1].time : 0, logY]);
  if (key === lastMetricsKey) return;
  lastMetricsKey = key;
  const job = jobs.find((j) => j.id === id);
  $("#curves-title").textContent = `— job ${id}${job ? ` (${job.combo}, ${job.dataset})` : ""}`;
  const el = $("#curves");
  el.dataset.jobId = id;
  el.dataset.epochs = rows.length;
  if (!rows.length) {
    if (el.classList.contains("js-plotly-plot")) window.Plotly.purge(el);
    el.replaceChildren(h("div", { class: "empty" }, "no finished epoch yet"));
    $("#curves-summary").textContent = "";
    return;
  }
  if (!el.classList.contains("js-plotly-plot")) el.replaceChildren();
  const x = rows.map((r) => r.epoch);
  const pick = (k) => rows.map((r) => (r[k] === null || r[k] === undefined ? null : r[k]));
  const data = [
    { name: "train loss", x, y: pick("train_loss"), mode: "lines+markers", line: { color: "#4C72B0" } },
    { name: "test loss", x, y: pick("test_loss"), mode: "lines+markers", line: { color: "#DD8452" }, connectgaps: true },
    { name: "test action error (mm)", x, y: pick("test_action_err_mm"), yaxis: "y2", mode: "lines+markers",
      line: { color: "#55A868", dash: "dot" }, connectgaps: true },
  ];
  const layout = {
    font: { family: "system-ui, sans-serif", size: 12 }, margin: { t: 20, l: 60, r: 60, b: 40 },
    xaxis: { title: { text: "epoch" }, dtick: rows.length < 12 ? 1 : undefined },
    yaxis: { title: { text: "loss (ε-MSE)" }, type: logY ? "log" : "linear" },
    yaxis2: { title: { text: "action error (mm)" }, overlaying: "y", side: "right", rangemode: "tozero" },
    legend: { orientation: "h", y: 1.12 }, plot_bgcolor: "white", height: 340,
  };
  window.Plotly.react(el, data, layout, PLOT_CONFIG);
  const last = rows[rows.length - 1];
  const best = rows.filter((r) => r.best).pop();
  $("#curves-summary").textContent = `epoch ${last.epoch}, step ${last.step}: train ${fmt(last.train_loss, 4)}, test ${fmt(last.test_loss, 4)}` +
    (best ? ` · best epoch ${best.epoch}: ${fmt(best.test_action_err_mm, 1)} mm, ${fmt(best.test_action_err_deg, 1)}°` : "") +
    (last.samples_per_s ? ` · ${fmt(last.samples_per_s, 0)} samples/s` : "");
}
$("#log-y").addEventListener("change", () => { lastMetricsKey = ""; background(loadMetrics()); });

// --- start ---------------------------------------------------------------------------------
$("#train-form").addEventListener("submit", guard(async (ev) => {
  ev.preventDefault();
  const sensors = $$("#sensor-checks input:checked").map((i) => i.value);
  if (!sensors.length) { notify("sensors: pick at least one sensor"); return; }
  const body = { dataset: $("#train-dataset").value, sensors, preset: $("#preset").value, seed: Number($("#train-seed").value || 0) };
  if ($("#epochs").value !== "") body.epochs = Number($("#epochs").value);
  if ($("#max-steps").value !== "") body.max_steps = Number($("#max-steps").value);
  const raw = $("#overrides").value.trim();
  if (raw) {
    try { body.preset_overrides = JSON.parse(raw); } catch (exc) { notify(`preset_overrides: not valid JSON (${exc.message})`); return; }
  }
  const btn = $("#train-btn");
  btn.disabled = true;
  try {
    const job = await post("/api/jobs", body);
    info(`job ${job.id} started: ${job.combo} on ${job.dataset}`);
    selectedJob = job.id;
    lastMetricsKey = "";
    await loadJobs();
    await loadMetrics();
  } finally { btn.disabled = false; }
}));
$("#reload-datasets").addEventListener("click", guard(loadDatasets));

guard(async () => { await Promise.all([loadDatasets(), loadPolicies(), loadJobs()]); await loadMetrics(); })();
every(3000, async () => {
  const job = jobs.find((j) => j.id === selectedJob);
  if (job && ACTIVE.includes(job.status.state)) await loadMetrics();
});
every(15000, async () => { await Promise.all([loadPolicies(), loadDatasets()]); });
