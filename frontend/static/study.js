// Study: start / resume the chapter-6 study in the background, follow its stages, read its report.

import { $, drawFigure, get, guard, h, mountChrome, notify, pct, pctInterval, post } from "./common.js";

mountChrome();

const THESIS = { "realsense+gelsight+evetac": 0.53, "realsense+gelsight": 0.46, "realsense+evetac": 0.34, "gelsight+evetac": 0.54, "realsense": 0.17 };
const LABELS = { realsense: "RS", gelsight: "GS", evetac: "ET" };
const label = (key) => "{" + key.split("+").map((s) => LABELS[s] || s).join(", ") + "}";

function figureGrid(box, figures, prefix) {
  box.replaceChildren();
  for (const [key, fig] of Object.entries(figures || {})) {
    const el = h("div", { class: "plot", id: `${prefix}-${key.replace(/[^a-z0-9]+/gi, "-")}` });
    box.append(el);
    drawFigure(el, fig, { height: 320 });
  }
}

async function loadStudies() {
  const studies = await get("/api/studies");
  const sel = $("#study-select");
  const current = sel.value;
  sel.replaceChildren(...studies.map((s) => h("option", { value: s.name }, `${s.name}${s.running ? " (running)" : ""}`)));
  if (current && studies.some((s) => s.name === current)) sel.value = current;
  return studies;
}

async function refresh() {
  const studies = await loadStudies();
  const name = $("#study-select").value;
  const study = studies.find((s) => s.name === name);
  const tbody = $("#stage-table tbody");
  if (!study) {
    tbody.replaceChildren(h("tr", {}, h("td", { colspan: 3, class: "muted" }, "no study yet — start one above")));
    return;
  }
  $("#study-state").textContent = study.running ? `running: ${study.current || "…"}${study.running_in ? ` (${study.running_in})` : ""}` : (study.current ? `stopped before ${study.current} (start to resume)` : "finished");
  tbody.replaceChildren(...Object.entries(study.stages).map(([k, v]) =>
    h("tr", {}, h("td", {}, k), h("td", {}, v.done ? "done" : (study.running && k === study.current ? "running" : "pending")),
      h("td", { class: "num" }, v.minutes == null ? "—" : v.minutes.toFixed(2)))));
  const r = await get(`/api/studies/${encodeURIComponent(name)}/report`);
  $("#report-table tbody").replaceChildren(...Object.keys(r.success_grid).map((k) => {
    const rob = ["force", "visual", "tactile"].map((t) => {
      const e = r.robustness[k] && r.robustness[k][t];
      return e && e.n ? pctInterval(e.success_rate, e.ci95, e.n) : "—";
    }).join(" / ");
    const pr = r.pose_recovery[k];
    const pooled = (r.success_pooled || {})[k];
    const seeds = ((r.success_by_seed || {})[k] || []).map(pct).join(" / ");
    const lat = (r.success_at_latency || {})[k];
    const late = lat ? `${pctInterval(lat.at_latency.rate, lat.at_latency.ci95, lat.at_latency.n)} at ${lat.latency_ms == null ? "?" : lat.latency_ms.toFixed(0)} ms` : "—";
    return h("tr", { dataset: { combo: k } }, h("td", {}, label(k)),
      h("td", { class: "num success" }, pooled ? pctInterval(pooled.rate, pooled.ci95, pooled.n) : pct(r.success_by_combo[k])),
      h("td", { class: "num seeds" }, seeds || "—"), h("td", { class: "num latency" }, late),
      h("td", { class: "num" }, pct(THESIS[k])), h("td", { class: "num" }, r.trials_by_combo[k]), h("td", {}, rob),
      h("td", {}, pr ? pr.mean_off_diagonal.toFixed(3) : "—"));
  }));
  const rank = r.ranking;
  $("#ranking").textContent = `ranking (sim): ${rank.measured.map(label).join(" > ") || "—"} · thesis: ${rank.thesis.map(label).join(" > ") || "—"}` +
    ` · trials per hour ${r.eval_trials_per_hour ?? "—"}`;
  $("#ranking-why").replaceChildren(...(rank.explanation || []).map((e) =>
    h("li", { class: e.agrees_with_thesis === false ? "reversed" : "" }, e.text)));
  const f = r.figures || {};
  if (f.mean_success) drawFigure($("#fig-mean"), f.mean_success, { height: 340 });
  figureGrid($("#fig-heatmaps"), f.heatmaps, "heatmap");
  if (f.marginals) drawFigure($("#fig-marginals"), f.marginals);
  if (f.outcomes) drawFigure($("#fig-outcomes"), f.outcomes, { height: 320 });
  if (f.robustness) drawFigure($("#fig-robustness"), f.robustness, { height: 280 });
  if (r.responsiveness && r.responsiveness.figure) drawFigure($("#fig-lambda"), r.responsiveness.figure);
  figureGrid($("#fig-pose"), f.pose_recovery, "pose");
}

$("#start-btn").addEventListener("click", guard(async () => {
  const body = { plan: $("#plan").value, workers: Number($("#workers").value) };
  if ($("#name").value.trim()) body.name = $("#name").value.trim();
  const s = await post("/api/studies", body);
  notify(`study ${s.name} started`, "info");
  await loadStudies();
  $("#study-select").value = s.name;
  await refresh();
}));
$("#study-select").addEventListener("change", guard(refresh));
guard(refresh)();
setInterval(guard(refresh), 5000);
