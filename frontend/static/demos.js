// Demos: record at a labelled pose, the per-pose count grid, the list, replay and discard.

import {
  $, background, ANGLES_DEG, COVERAGES_MM, COVERAGE_LABELS, SENSORS, SENSOR_LABELS, actionButton, badge, every, fmt, get,
  guard, h, info, mountChrome, notify, on, poseSelects, post, timeOf,
} from "./common.js";

mountChrome();

const TYPICAL_DEMO_S = 11; // the demonstrations take 7–11 s of simulated time
const { cov, ang } = poseSelects("rec");
$("#cov-slot").append(cov);
$("#ang-slot").append(ang);

const datasetInput = $("#dataset");
const params = new URLSearchParams(location.search);
if (params.get("dataset")) datasetInput.value = params.get("dataset");

let lastGrid = null;
let recording = null; // {id, dataset}
let replayId = null; // the demo in the replay panel
let timeline = null;
let playing = null;

const dataset = () => datasetInput.value.trim();

// --- dataset list, grid, demo list -----------------------------------------------------------
let knownDatasets = new Set();

async function loadDatasets() {
  const list = await get("/api/datasets");
  knownDatasets = new Set(list.map((d) => d.dataset));
  $("#dataset-list").replaceChildren(...list.map((d) => h("option", { value: d.dataset }, `${d.complete} complete`)));
  return list;
}

function renderGrid(stats) {
  const counts = stats ? stats.counts_grid : null;
  const chosen = [Number(cov.value), Number(ang.value)];
  const table = h("table", { class: "pose-grid", id: "pose-grid" });
  table.append(h("thead", {}, h("tr", {}, h("th", {}, "coverage \\ angle"),
    ANGLES_DEG.map((a) => h("th", {}, `${a > 0 ? "+" : ""}${a}°`)), h("th", { class: "total" }, "Σ"))));
  const body = h("tbody");
  const colTotals = ANGLES_DEG.map(() => 0);
  let max = 1;
  if (counts) for (const c of COVERAGES_MM) for (const a of ANGLES_DEG) max = Math.max(max, counts[String(c)][String(a)]);
  for (const c of COVERAGES_MM) {
    const tr = h("tr", {}, h("th", { class: "rowhead" }, `${COVERAGE_LABELS[c]} (${c} mm)`));
    let rowTotal = 0;
    ANGLES_DEG.forEach((a, j) => {
      const n = counts ? counts[String(c)][String(a)] : 0;
      rowTotal += n;
      colTotals[j] += n;
      const prev = lastGrid && lastGrid.counts_grid ? lastGrid.counts_grid[String(c)][String(a)] : n;
      const shade = n ? `rgba(47, 95, 179, ${0.12 + 0.5 * (n / max)})` : "";
      const td = h("td", {
        class: `cell${chosen[0] === c && chosen[1] === a ? " chosen" : ""}${n !== prev ? " changed" : ""}`,
        dataset: { coverage: c, angle: a, count: n }, style: { background: shade }, title: `${n} complete demo(s) at ${c} mm, ${a}°`,
      }, String(n));
      td.addEventListener("click", () => { cov.value = String(c); ang.value = String(a); renderGrid(lastGrid); });
      tr.append(td);
    });
    tr.append(h("td", { class: "total" }, String(rowTotal)));
    body.append(tr);
  }
  body.append(h("tr", {}, h("th", { class: "rowhead total" }, "Σ"), colTotals.map((n) => h("td", { class: "total" }, String(n))),
    h("td", { class: "total", id: "grid-total" }, String(colTotals.reduce((x, y) => x + y, 0)))));
  table.append(body);
  $("#grid").replaceChildren(table);
  const s = $("#dataset-summary");
  if (!stats) { s.textContent = `no dataset “${dataset()}” yet — the first demo creates it`; return; }
  // the complete ones are counted first; the other statuses only when there are any
  const others = Object.entries(stats.by_status || {}).filter(([k, v]) => k !== "complete" && v > 0).map(([k, v]) => `${v} ${k}`);
  const d = stats.duration_s || {};
  s.textContent = `${stats.complete} complete ${stats.complete === 1 ? "demo" : "demos"}${others.length ? ` (also ${others.join(", ")})` : ""} · demonstrator success ${stats.success_rate === null ? "—" : Math.round(100 * stats.success_rate) + "%"}` +
    ` · duration mean ${fmt(d.mean, 1)} s (${fmt(d.min, 1)}–${fmt(d.max, 1)}), total ${fmt(d.total, 0)} s`;
}

async function loadGrid() {
  // only datasets that exist are asked for: a new name is not an error, just an empty grid
  const list = await loadDatasets();
  const stats = list.find((d) => d.dataset === dataset()) || null;
  renderGrid(stats);
  lastGrid = stats;
  $("#dataset-hint").textContent = stats ? "" : "new dataset";
}

async function loadDemos() {
  const name = dataset();
  $("#list-dataset").textContent = name || "—";
  const demos = name ? await get(`/api/demos?dataset=${encodeURIComponent(name)}`) : [];
  const showDiscarded = $("#show-discarded").checked;
  const rows = demos.filter((d) => showDiscarded || d.status !== "discarded").reverse();
  const tbody = $("#demo-table tbody");
  if (!rows.length) {
    tbody.replaceChildren(h("tr", {}, h("td", { colspan: 9, class: "muted" }, "no demos yet")));
    return;
  }
  tbody.replaceChildren(...rows.map((d) => {
    const fc = d.frame_counts || {};
    const playable = d.status === "complete" || d.status === "incomplete";
    return h("tr", { dataset: { demoId: d.id, status: d.status }, class: replayId === d.id ? "selected" : null },
      h("td", { class: "num" }, d.id),
      h("td", {}, `${fmt(d.coverage_class_mm, 0)} mm, ${fmt(d.angle_class_deg, 0)}°`,
        h("span", { class: "sub muted", title: "the true in-hand pose" },
          d.true_coverage_mm === null ? "true pose —" : `true ${fmt(d.true_coverage_mm, 1)} mm, ${fmt(d.true_angle_deg, 1)}°`)),
      h("td", {}, badge(d.status)),
      h("td", {}, d.outcome ? badge(d.outcome) : "—"),
      h("td", { class: "num" }, fmt(d.duration_s, 2, "s")),
      h("td", { class: "num" }, SENSORS.map((s) => fc[s] ?? "—").join(" / ")),
      h("td", { class: "num" }, d.seed ?? "—"),
      h("td", { class: "muted" }, timeOf(d.created_at)),
      h("td", { class: "actions" }, h("div", { class: "row" },
        playable ? actionButton("Replay", () => openReplay(d.id), { class: "small", dataset: { action: "replay" } }) : null,
        playable ? actionButton("3D", () => replay3d(d.id), { class: "small", title: "replay in the 3D view" }) : null,
        d.status !== "discarded" && d.status !== "recording"
          ? actionButton("Discard", () => discard(d.id), { class: "small danger", dataset: { action: "discard" } }) : null)));
  }));
}

const refreshAll = guard(async () => { await Promise.all([loadGrid(), loadDemos()]); });

async function discard(id) {
  if (!confirm(`Discard demo ${id}? Its recorded episode is deleted (the row stays, marked discarded).`)) return;
  await post(`/api/demos/${id}/discard`);
  info(`demo ${id} discarded`);
  if (replayId === id) closeReplay();
  await refreshAll();
}

// --- recording -----------------------------------------------------------------------------
function setRecording(active) {
  recording = active;
  $("#record-btn").disabled = !!active;
  $("#stop-btn").disabled = !active;
  $("#discard-active-btn").disabled = !active;
  if (!active) $("#rec-status").replaceChildren(h("span", { class: "muted" }, "not recording"));
}

let onHardware = false;
/** On a real cell the demonstration is kinesthetic: the operator guides the arm and labels the outcome. */
async function detectBackend() {
  const state = await get("/api/robot/state");
  onHardware = !!state.hardware;
  for (const el of document.querySelectorAll(".hw-only")) el.hidden = !onHardware;
  if (onHardware) {
    $("#record-hint").textContent = "teaching mode: guide the arm by hand, then Stop and label the outcome";
    $("#seed").disabled = true;
  }
}

function renderProgress(active) {
  const frac = Math.min(0.99, active.elapsed_s / TYPICAL_DEMO_S);
  const label = onHardware ? `${active.elapsed_s.toFixed(1)} s recorded (teaching mode)`
    : `${active.elapsed_s.toFixed(1)} s simulated (demos take 7–11 s)`;
  $("#rec-status").replaceChildren(
    badge("recording"), h("span", {}, `demo ${active.demo_id} → ${active.dataset}`),
    h("div", { class: "progress", style: { flex: "1" }, id: "rec-progress", dataset: { elapsed: active.elapsed_s.toFixed(2) } },
      h("div", { class: "bar", style: { width: `${100 * frac}%` } }),
      h("span", { class: "label" }, label)));
}

async function pollRecording() {
  const { active } = await get("/api/demos/active");
  if (active) {
    if (!recording) setRecording({ id: active.demo_id, dataset: active.dataset });
    renderProgress(active);
  } else if (recording) {
    const done = recording;
    setRecording(null);
    const demo = await get(`/api/demos/${done.id}`);
    notify(`demo ${demo.id}: ${demo.status}${demo.outcome ? ", " + demo.outcome : ""}${demo.duration_s ? ` (${demo.duration_s.toFixed(1)} s)` : ""}`,
      demo.status === "complete" ? "info" : "warn");
    if (done.dataset !== dataset()) datasetInput.value = done.dataset;
    await refreshAll();
  }
}

$("#record-form").addEventListener("submit", guard(async (ev) => {
  ev.preventDefault();
  const body = { dataset: dataset(), coverage_mm: Number(cov.value), angle_deg: Number(ang.value), note: $("#note").value };
  if ($("#seed").value !== "") body.seed = Number($("#seed").value);
  $("#record-btn").disabled = true;
  try {
    const res = await post("/api/demos", body);
    setRecording({ id: res.id, dataset: body.dataset });
    renderProgress({ demo_id: res.id, dataset: body.dataset, elapsed_s: 0 });
    background(loadDemos());
  } catch (exc) {
    $("#record-btn").disabled = false;
    throw exc;
  }
}));
$("#import-form").addEventListener("submit", guard(async (ev) => {
  ev.preventDefault();
  const bags = $("#import-bags").value.split("\n").map((b) => b.trim()).filter(Boolean);
  const name = dataset();
  $("#import-btn").disabled = true;
  $("#import-status").textContent = `checking ${bags.length} bag(s)…`;
  try {
    const res = await post(`/api/datasets/${encodeURIComponent(name)}/import-rosbag`, { bags, topics: $("#import-topics").value.trim() });
    $("#import-status").textContent = `imported demo ${res.imported.join(", ")}`;
    info(`${res.imported.length} bag(s) imported into ${res.dataset}`);
    await refreshAll();
  } catch (exc) {
    $("#import-status").textContent = "";
    throw exc;
  } finally { $("#import-btn").disabled = false; }
}));
$("#stop-btn").addEventListener("click", guard(async () => {
  await post("/api/demos/stop", onHardware ? { outcome: $("#demo-outcome").value } : undefined);
}));
$("#discard-active-btn").addEventListener("click", guard(async () => {
  if (recording && confirm(`Discard demo ${recording.id} while it records?`)) await post(`/api/demos/${recording.id}/discard`);
}));
let datasetTimer = null;
datasetInput.addEventListener("input", () => { clearTimeout(datasetTimer); datasetTimer = setTimeout(() => { lastGrid = null; refreshAll(); }, 300); });
cov.addEventListener("change", () => renderGrid(lastGrid));
ang.addEventListener("change", () => renderGrid(lastGrid));
$("#show-discarded").addEventListener("change", guard(loadDemos));

// a recording started or ended anywhere (another tab, the CLI through the API) refreshes the page
let lastKind = null;
on("activity", (state) => {
  const kind = state.activity ? state.activity.kind : null;
  if (kind !== lastKind) {
    if (lastKind === "recording" || kind === "recording") background(pollRecording());
    lastKind = kind;
  }
});

every(300, async () => { if (recording) await pollRecording(); });
every(10000, async () => { if (!recording) await Promise.all([loadGrid(), loadDemos()]); });
background(detectBackend());
refreshAll();
background(pollRecording());

// --- replay --------------------------------------------------------------------------------
const frameViews = {};

function bisectRight(arr, x) {
  let lo = 0, hi = arr.length;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (arr[mid] <= x) lo = mid + 1; else hi = mid; }
  return lo;
}

for (const s of SENSORS) {
  const img = h("img", { alt: `${SENSOR_LABELS[s]} replay frame`, dataset: { sensor: s } });
  const idx = h("span", { class: "mono" }, "—");
  const fig = h("figure", { dataset: { sensor: s } }, h("figcaption", {}, h("span", {}, SENSOR_LABELS[s]), idx), img);
  frameViews[s] = { img, idx, fig, want: null, shown: null, loading: false };
  img.addEventListener("load", () => { frameViews[s].loading = false; pump(s); });
  img.addEventListener("error", () => { frameViews[s].loading = false; });
  $("#replay-frames").append(fig);
}

function pump(s) {
  const v = frameViews[s];
  if (v.loading || v.want === null || v.want === v.shown) return;
  v.loading = true;
  v.shown = v.want;
  v.img.src = `/api/demos/${replayId}/frames/${s}/${v.want}`;
  v.fig.dataset.index = v.want;
}

function showTime(t) {
  $("#scrub-time").textContent = `${t.toFixed(2)} s`;
  for (const s of SENSORS) {
    const v = frameViews[s];
    const times = timeline.streams[s];
    if (!times || !times.length) { v.idx.textContent = "no stream"; continue; }
    const i = Math.max(0, bisectRight(times, t) - 1);
    v.idx.textContent = `#${i} / ${times.length}`;
    v.want = i;
    pump(s);
  }
  const jp = timeline.joint_path;
  if (jp && jp.t_s.length) {
    const k = Math.min(jp.t_s.length - 1, Math.max(0, bisectRight(jp.t_s, t) - 1));
    $("#joint-readout").textContent = "q (deg): " + jp.q_rad[k].map((q) => (q * 180 / Math.PI).toFixed(1)).join("  ");
  }
}

function scrubTime() { return Number($("#scrub").value) / 1000; }

async function openReplay(id) {
  stopPlaying();
  const data = await get(`/api/demos/${id}/timeline`);
  replayId = id;
  timeline = data;
  const ends = Object.values(data.streams).filter((t) => t.length).map((t) => t[t.length - 1]);
  const starts = Object.values(data.streams).filter((t) => t.length).map((t) => t[0]);
  const t0 = starts.length ? Math.min(...starts) : 0;
  const t1 = ends.length ? Math.max(...ends) : 0;
  const scrub = $("#scrub");
  scrub.min = String(Math.floor(t0 * 1000));
  scrub.max = String(Math.ceil(t1 * 1000));
  scrub.value = scrub.min;
  for (const s of SENSORS) Object.assign(frameViews[s], { want: null, shown: null, loading: false });
  const d = data.demo;
  $("#replay-title").textContent = `demo ${d.id}`;
  $("#replay-info").textContent = `${fmt(d.coverage_class_mm, 0)} mm, ${fmt(d.angle_class_deg, 0)}° · ${d.outcome || d.status} · ${fmt(t1 - t0, 2)} s`;
  $("#replay-panel").hidden = false;
  $("#replay-panel").dataset.demoId = id;
  showTime(scrubTime());
  await loadDemos();
  $("#replay-panel").scrollIntoView({ block: "nearest" });
}

function closeReplay() { stopPlaying(); replayId = null; timeline = null; $("#replay-panel").hidden = true; background(loadDemos()); }

function stopPlaying() { if (playing) cancelAnimationFrame(playing.raf); playing = null; $("#play-btn").textContent = "▶ Play"; }

function play() {
  const scrub = $("#scrub");
  if (Number(scrub.value) >= Number(scrub.max)) scrub.value = scrub.min;
  const start = performance.now();
  const from = scrubTime();
  playing = { raf: 0 };
  $("#play-btn").textContent = "❚❚ Pause";
  const step = (now) => {
    if (!playing) return;
    const t = from + (now - start) / 1000;
    scrub.value = String(Math.round(t * 1000));
    showTime(scrubTime());
    if (t * 1000 >= Number(scrub.max)) { stopPlaying(); return; }
    playing.raf = requestAnimationFrame(step);
  };
  playing.raf = requestAnimationFrame(step);
}

async function replay3d(id) {
  const speed = Number($("#replay-speed").value);
  const res = await post(`/api/demos/${id}/replay?speed=${speed}`);
  if (res.replaying) info(`demo ${id}: replaying in the 3D view (${res.duration_s.toFixed(1)} s)`);
  else notify(`demo ${id}: not replayed in 3D — ${res.reason}`, "warn");
}

$("#scrub").addEventListener("input", () => { if (timeline) showTime(scrubTime()); });
$("#play-btn").addEventListener("click", () => { if (!timeline) return; if (playing) stopPlaying(); else play(); });
$("#replay3d-btn").addEventListener("click", guard(async () => { if (replayId) await replay3d(replayId); }));
$("#close-replay-btn").addEventListener("click", closeReplay);
