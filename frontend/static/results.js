// Results: Fig 6.1 (mean success), Fig 6.2 (heatmap per combination), Fig 6.3 (marginals), Table 6.1.

import { $, drawFigure, get, guard, h, mountChrome, pct, pctInterval } from "./common.js";

mountChrome();

const slug = (key) => key.replace(/[^a-z0-9]+/gi, "-");

function empty(el, text) {
  if (el.classList.contains("js-plotly-plot")) window.Plotly.purge(el);
  el.replaceChildren(h("div", { class: "empty" }, text));
}

function renderTable(combos) {
  const tbody = $("#combo-table tbody");
  const keys = Object.keys(combos);
  if (!keys.length) { tbody.replaceChildren(h("tr", {}, h("td", { colspan: 6, class: "muted" }, "no decided trials yet — run trials or a campaign, log outcomes"))); return; }
  tbody.replaceChildren(...keys.map((k) => {
    const c = combos[k];
    const rob = ["force", "visual", "tactile"].map((t) => {
      const r = c.robustness[t];
      return r ? pctInterval(r.rate, r.ci95, r.n) : "—";
    }).join(" / ");
    return h("tr", { dataset: { combo: k, n: c.n } }, h("td", {}, c.label), h("td", {}, c.policies.map((p) => `#${p}`).join(", ")),
      h("td", { class: "num" }, c.n), h("td", { class: "num mean" }, pct(c.mean)),
      h("td", { class: "num interval", title: "pooled successes with the Wilson 95 % interval" },
        pctInterval(c.n ? c.successes / c.n : null, c.ci95, c.n)), h("td", {}, rob));
  }));
}

function renderHeatmaps(heatmaps, combos) {
  const box = $("#fig-heatmaps");
  const keys = Object.keys(heatmaps);
  const wanted = new Set(keys.map((k) => `heatmap-${slug(k)}`));
  for (const el of Array.from(box.children)) if (!wanted.has(el.id)) { if (el.classList.contains("js-plotly-plot")) window.Plotly.purge(el); el.remove(); }
  if (!keys.length) { box.append(h("div", { class: "empty", id: "heatmaps-empty" }, "no unperturbed decided trials yet")); return; }
  for (const k of keys) {
    const id = `heatmap-${slug(k)}`;
    let el = document.getElementById(id);
    if (!el) { el = h("div", { id, class: "plot", dataset: { combo: k } }); box.append(el); }
    el.dataset.n = combos[k] ? combos[k].n : "";
    drawFigure(el, heatmaps[k], { height: 300, margin: { t: 40, l: 70, r: 20, b: 44 }, title: { ...(heatmaps[k].layout.title || {}), font: { size: 13 } } });
  }
}

let busy = false;
async function refresh() {
  if (busy) return;
  busy = true;
  try {
    const res = await get("/api/analysis/results");
    const f = res.figures;
    renderTable(res.combos);
    drawFigure($("#fig-mean"), f.mean_success, { height: 360 });
    renderHeatmaps(f.heatmaps || {}, res.combos);
    if (f.marginals) drawFigure($("#fig-marginals"), f.marginals);
    else empty($("#fig-marginals"), "no unperturbed decided trials yet");
    if (f.robustness) drawFigure($("#fig-robustness"), f.robustness, { height: 280, margin: { t: 40, l: 10, r: 10, b: 10 } });
    $("#updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
    $("#updated").dataset.ok = "1";
  } catch (exc) {
    $("#updated").textContent = `refresh failed: ${exc.message}`;
    $("#updated").dataset.ok = "0";
    throw exc;
  } finally { busy = false; }
}

let timer = null;
function schedule() {
  clearInterval(timer);
  if ($("#auto").checked) timer = setInterval(guard(refresh), 1000 * Number($("#auto-s").value));
}
$("#refresh-btn").addEventListener("click", guard(refresh));
$("#auto").addEventListener("change", schedule);
$("#auto-s").addEventListener("change", schedule);
document.addEventListener("visibilitychange", () => { if (!document.hidden) guard(refresh)(); });
guard(refresh)();
schedule();
