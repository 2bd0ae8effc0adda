// Trials: run a trial or a campaign, watch it live, log the operator's outcome, perturb, recent trials.

import {
  $, background, FAILURE_MODES, PERTURBATIONS, actionButton, activityText, badge, every, fmt, get, guard, h, info, live, mountChrome,
  notify, on, poseSelects, post, timeOf,
} from "./common.js";
import { StateView, sensorGrid } from "./streams.js";

mountChrome();

const { cov, ang } = poseSelects("trial");
$("#cov-slot").append(cov);
$("#ang-slot").append(ang);
sensorGrid($("#sensors"));
new StateView($("#state"), { compact: true });
$("#state .state-view").classList.add("compact");

let currentTrial = null; // id
let trialData = null;
const params = new URLSearchParams(location.search);

// --- policies ------------------------------------------------------------------------------
async function loadPolicies() {
  const sel = $("#policy");
  const keep = sel.value || params.get("policy");
  const list = await get("/api/policies");
  sel.replaceChildren(...(list.length ? list.map((p) => h("option", { value: p.id }, `#${p.id} ${p.name} (${p.combo})`))
    : [h("option", { value: "" }, "no policies — export a training job first")]));
  if (keep && list.some((p) => String(p.id) === String(keep))) sel.value = String(keep);
}

// --- run -----------------------------------------------------------------------------------
$("#trial-form").addEventListener("submit", guard(async (ev) => {
  ev.preventDefault();
  const body = { policy_id: Number($("#policy").value), coverage_mm: Number(cov.value), angle_deg: Number(ang.value) };
  if ($("#trial-seed").value !== "") body.seed = Number($("#trial-seed").value);
  const btn = $("#run-btn");
  btn.disabled = true;
  try {
    const res = await post("/api/trials", body);
    info(`trial ${res.id} started`);
    await selectTrial(res.id);
    await loadRecent();
  } finally { btn.disabled = false; }
}));
$("#stop-trial-btn").addEventListener("click", guard(async () => { await post("/api/trials/stop"); info("stop requested"); }));

$("#campaign-form").addEventListener("submit", guard(async (ev) => {
  ev.preventDefault();
  const body = {
    policy_id: Number($("#policy").value), trials_per_pose: Number($("#per-pose").value), workers: Number($("#workers").value),
    seed: Number($("#campaign-seed").value || 0), name: $("#campaign-name").value,
  };
  const kind = $("#campaign-perturbation").value;
  if (kind) body.perturbation = kind;
  const res = await post("/api/campaigns", body);
  info(`campaign ${res.id} started: ${18 * body.trials_per_pose} trials${kind ? `, ${kind} perturbation` : ""}`);
}));
$("#cancel-campaign-btn").addEventListener("click", guard(async () => { await post("/api/campaigns/cancel"); info("campaign cancel requested"); }));

// Campaigns that did not finish (interrupted by a crash, cancelled, e-stopped): resume runs only their missing trials.
async function loadUnfinished() {
  const rows = (await get("/api/campaigns")).filter((c) => c.resumable);
  const box = $("#unfinished-campaigns");
  box.replaceChildren(...(rows.length ? [h("h3", {}, "Campaigns that did not finish")] : []), ...rows.map((c) => h("div", {
    class: "row unfinished-campaign", dataset: { campaignId: c.id, state: c.state } },
  badge(c.state), h("span", {}, `campaign ${c.id}${c.name ? ` “${c.name}”` : ""}: ${c.trials_complete}/${c.trials_planned} trials complete`),
  actionButton("Resume", async () => {
    const res = await post(`/api/campaigns/${c.id}/resume`);
    info(`campaign ${c.id} resumed: ${res.missing} missing trials`);
    await loadUnfinished();
  }, { class: "needs-robot resume-campaign-btn" }))));
}

// --- the selected trial --------------------------------------------------------------------
function renderTrial() {
  const t = trialData;
  $("#trial-id").textContent = t ? `#${t.id}` : "—";
  const card = $("#trial-card");
  if (!t) { card.replaceChildren(h("span", { class: "muted" }, "no trial selected")); return; }
  card.dataset.trialId = t.id;
  card.dataset.status = t.status;
  const ev = t.events || {};
  const timing = t.timing || {};
  card.replaceChildren(
    h("div", { class: "row" }, h("span", { class: "title" }, `policy ${t.policy_id} · ${fmt(t.coverage_mm, 0)} mm, ${fmt(t.angle_deg, 0)}°`),
      badge(t.status), t.outcome ? badge(t.outcome) : null,
      t.operator_outcome ? h("span", {}, "operator: ", badge(t.operator_outcome)) : null),
    h("dl", { class: "kv", style: { marginTop: "4px" } },
      h("dt", {}, "true pose"), h("dd", {}, t.true_coverage_mm === null ? "—" : `${fmt(t.true_coverage_mm, 1)} mm, ${fmt(t.true_angle_deg, 1)}°`),
      h("dt", {}, "events"), h("dd", {}, `contact ${fmt(ev.first_contact_t_s, 2)} s · ignition ${fmt(ev.ignition_t_s, 2)} s · break ${fmt(ev.break_t_s, 2)} s · end ${fmt(ev.end_t_s, 2)} s`),
      h("dt", {}, "inference"), h("dd", {}, timing.median_ms ? `${timing.inferences} × median ${fmt(timing.median_ms.total, 1)} ms` : "—"),
      h("dt", {}, "seed"), h("dd", {}, t.seed ?? "—"),
      t.operator_note ? [h("dt", {}, "note"), h("dd", {}, t.operator_note)] : null));
  for (const b of document.querySelectorAll("#outcome-buttons button")) b.classList.toggle("logged", b.dataset.outcome === t.operator_outcome);
}

function renderPerturbationLog(rows) {
  const tbody = $("#perturb-log tbody");
  if (!rows.length) { tbody.replaceChildren(h("tr", {}, h("td", { colspan: 7, class: "muted" }, "none"))); return; }
  tbody.replaceChildren(...rows.map((p) => h("tr", { dataset: { kind: p.kind, applied: p.applied } },
    h("td", { class: "num" }, p.id), h("td", {}, p.kind), h("td", { class: "num" }, fmt(p.start_s, 2)),
    h("td", { class: "num" }, fmt(p.duration_s, 2)), h("td", { class: "num" }, fmt(p.magnitude, 2)),
    h("td", {}, p.source), h("td", {}, p.applied ? badge("applied", "success") : badge("logged", "stopped")))));
}

async function refreshTrial() {
  if (currentTrial === null) return;
  const id = currentTrial;
  const t = await get(`/api/trials/${id}`);
  if (id !== currentTrial) return;
  const wasRunning = trialData && trialData.id === id && trialData.status === "running";
  trialData = t;
  renderTrial();
  renderPerturbationLog(await get(`/api/trials/${id}/perturbations`));
  if (wasRunning && t.status !== "running") {
    notify(`trial ${id}: ${t.status}, outcome ${t.outcome ?? "—"}`, t.success ? "info" : "warn");
    background(loadRecent());
  }
}

async function selectTrial(id) {
  currentTrial = id;
  trialData = null;
  history.replaceState(null, "", `?trial=${id}`);
  await refreshTrial();
  highlightRecent();
}

const outcomeBox = $("#outcome-buttons");
for (const o of ["success", ...FAILURE_MODES]) {
  outcomeBox.append(actionButton(o.replace("_", " "), async () => {
    if (currentTrial === null) { notify("select a trial first"); return; }
    const id = currentTrial;
    await post(`/api/trials/${id}/outcome`, { outcome: o });
    info(`trial ${id}: operator outcome ${o}`);
    await Promise.all([refreshTrial(), loadRecent()]);
  }, { dataset: { outcome: o }, title: `log “${o}” as the operator's verdict` }));
}

const PERTURB_DEFAULTS = {
  force: { label: "Force push", duration: 0.4, magnitude: 10, unit: "N", title: "a push on the end effector" },
  visual: { label: "Visual block", duration: 2.0, magnitude: 0, unit: "—", title: "RealSense view blacked out" },
  tactile: { label: "Tactile touch", duration: 0.3, magnitude: 0.6, unit: "N", title: "a touch on the match tip" },
};
for (const kind of PERTURBATIONS) {
  const d = PERTURB_DEFAULTS[kind];
  const dur = h("input", { type: "number", min: "0.05", max: "30", step: "0.05", value: d.duration, "aria-label": `${kind} duration` });
  const mag = h("input", { type: "number", min: "0", max: "100", step: "0.1", value: d.magnitude, disabled: kind === "visual", "aria-label": `${kind} magnitude` });
  const btn = actionButton(d.label, async () => {
    if (currentTrial === null) { notify("select a trial first"); return; }
    const id = currentTrial;
    const p = await post(`/api/trials/${id}/perturbations`, { type: kind, duration: Number(dur.value), magnitude: Number(mag.value || 0) });
    if (p.applied) info(`trial ${id}: ${kind} perturbation applied at t=${p.start_s.toFixed(2)} s`);
    else notify(`trial ${id}: ${kind} perturbation logged, not applied (the trial is not running live)`, "warn");
    await refreshTrial();
  }, { class: "warn", dataset: { perturb: kind }, title: d.title });
  $("#perturb-table tbody").append(h("tr", {}, h("td", {}, btn), h("td", {}, dur), h("td", {}, mag, " ", h("span", { class: "hint" }, d.unit)), h("td", {})));
}

// --- recent trials -------------------------------------------------------------------------
function highlightRecent() {
  for (const tr of document.querySelectorAll("#trial-table tbody tr")) tr.classList.toggle("selected", Number(tr.dataset.trialId) === currentTrial);
}

let recentKey = "";
async function loadRecent() {
  const rows = await get("/api/trials?limit=50");
  const key = JSON.stringify(rows.map((r) => [r.id, r.status, r.outcome, r.operator_outcome, r.success]));
  if (key === recentKey) return;
  recentKey = key;
  const tbody = $("#trial-table tbody");
  if (!rows.length) { tbody.replaceChildren(h("tr", {}, h("td", { colspan: 10, class: "muted" }, "no trials yet"))); return; }
  tbody.replaceChildren(...rows.map((t) => {
    const tr = h("tr", { class: "clickable", dataset: { trialId: t.id, status: t.status, outcome: t.outcome ?? "", operatorOutcome: t.operator_outcome ?? "" } },
      h("td", { class: "num" }, t.id), h("td", { class: "num" }, t.policy_id),
      h("td", {}, `${fmt(t.coverage_mm, 0)} mm, ${fmt(t.angle_deg, 0)}°`), h("td", {}, badge(t.status)),
      h("td", { class: "outcome" }, t.outcome ? badge(t.outcome) : "—"),
      h("td", { class: "operator-outcome" }, t.operator_outcome ? badge(t.operator_outcome) : "—"),
      h("td", {}, t.success === null ? "—" : badge(t.success ? "yes" : "no", t.success ? "success" : "failed")),
      h("td", {}, t.perturbation_kind ?? "—"), h("td", { class: "num" }, t.campaign_id ?? "—"), h("td", { class: "muted" }, timeOf(t.created_at)));
    tr.addEventListener("click", () => background(selectTrial(t.id)));
    return tr;
  }));
  highlightRecent();
}

// --- live activity -------------------------------------------------------------------------
let lastRef = null;
function setLive(isLive) {
  const card = $("#trial-card");
  if (card.dataset.live === String(isLive)) return;
  card.dataset.live = String(isLive);
  $("#perturb-hint").textContent = isLive ? "trial is live: a perturbation is applied now" : "trial not live: a perturbation is only logged";
  $("#perturb-hint").classList.toggle("live", isLive);
}

on("activity", (state) => {
  const a = state.activity;
  $("#watch-hint").textContent = activityText(a);
  // live = the selected trial is being stepped (its cell exists and reports time)
  setLive(!!(a && a.kind === "trial" && a.progress && a.progress.trial_id === currentTrial && a.progress.t_s !== undefined));
  const ref = a ? `${a.kind} ${a.ref}` : null;
  if (a && a.kind === "campaign") {
    const p = a.progress || {};
    $("#campaign-status").textContent = `${a.ref}: ${p.finished ?? 0}/${p.total ?? "?"} trials done, ${p.successes ?? 0} lit`;
  }
  if (ref !== lastRef) {
    lastRef = ref;
    // a trial started elsewhere (another tab) becomes the selected one
    if (a && a.kind === "trial" && a.progress && a.progress.trial_id && a.progress.trial_id !== currentTrial) background(selectTrial(a.progress.trial_id));
    background(loadRecent());
    background(refreshTrial());
    background(loadUnfinished());
  }
});

$("#reload-policies").addEventListener("click", guard(loadPolicies));
guard(async () => {
  await Promise.all([loadPolicies(), loadRecent(), loadUnfinished()]);
  const fromUrl = Number(params.get("trial"));
  if (fromUrl) await selectTrial(fromUrl);
})();
every(1000, async () => { if (trialData && trialData.status === "running") await refreshTrial(); });
every(3000, async () => { if (live.activity) await loadRecent(); });
every(15000, loadRecent);
every(5000, loadUnfinished);
