// Analysis: temporal responsiveness of a trial (Fig 6.4) and match-pose recovery of a policy (Fig 6.5).

import { $, drawFigure, fmt, get, guard, h, mountChrome, notify, post, SENSOR_LABELS } from "./common.js";

mountChrome();
const params = new URLSearchParams(location.search);

function placeholder(el, text, cls = "empty") {
  if (el.classList.contains("js-plotly-plot")) window.Plotly.purge(el);
  el.replaceChildren(h("div", { class: cls }, text));
}

// --- responsiveness ------------------------------------------------------------------------
async function loadTrials() {
  const sel = $("#resp-trial");
  const keep = sel.value || params.get("trial");
  const rows = (await get("/api/trials?limit=200")).filter((t) => t.has_artifact);
  sel.replaceChildren(...(rows.length
    ? rows.map((t) => h("option", { value: t.id },
      `#${t.id} · policy ${t.policy_id} · ${fmt(t.coverage_mm, 0)} mm, ${fmt(t.angle_deg, 0)}° · ${t.operator_outcome || t.outcome || t.status}`))
    : [h("option", { value: "" }, "no finished trials yet")]));
  if (keep && rows.some((t) => String(t.id) === String(keep))) sel.value = String(keep);
  return rows;
}

async function showResponsiveness() {
  const id = $("#resp-trial").value;
  const el = $("#fig-resp");
  if (!id) { placeholder(el, "no finished trial to analyse — run a trial first"); return; }
  $("#resp-info").textContent = "computing λ…";
  try {
    const res = await get(`/api/analysis/responsiveness/${id}`);
    if (!el.classList.contains("js-plotly-plot")) el.replaceChildren();
    drawFigure(el, res.figure);
    el.dataset.trialId = id;
    const ev = res.trial.events || {};
    const peaks = Object.entries(res.lambda).map(([s, v]) => {
      const vals = v.filter((x) => x !== null && Number.isFinite(x));
      return `${SENSOR_LABELS[s] || s} max ${vals.length ? Math.max(...vals).toFixed(3) : "—"}`;
    });
    $("#resp-info").textContent = `trial ${id}: ${res.t_s.length} steps · ${peaks.join(" · ")} · contact ${fmt(ev.first_contact_t_s, 2)} s, ignition ${fmt(ev.ignition_t_s, 2)} s`;
  } catch (exc) {
    $("#resp-info").textContent = "";
    placeholder(el, `no figure: ${exc.message}`);
    throw exc;
  }
}

// --- pose recovery -------------------------------------------------------------------------
async function loadPolicies() {
  const sel = $("#pose-policy");
  const keep = sel.value || params.get("policy");
  const list = await get("/api/policies");
  sel.replaceChildren(...(list.length ? list.map((p) => h("option", { value: p.id }, `#${p.id} ${p.name} (${p.combo})`))
    : [h("option", { value: "" }, "no policies yet")]));
  if (keep && list.some((p) => String(p.id) === String(keep))) sel.value = String(keep);
  return list;
}

function poseQuery() { return `seed=${Number($("#pose-seed").value || 0)}&n_pca=${Number($("#pose-npca").value || 1)}`; }

function showPose(res) {
  const el = $("#fig-pose");
  if (!el.classList.contains("js-plotly-plot")) el.replaceChildren();
  drawFigure(el, res.figure, { height: 650 });
  el.dataset.policyId = res.policy.id;
  const evr = res.explained_variance_ratio || {};
  $("#pose-scores").replaceChildren(h("div", { class: "hint" },
    `${res.labels.length} poses · sensors ${res.sensors.map((s) => SENSOR_LABELS[s] || s).join(", ")} · settle ${fmt(res.settle_s, 2)} s · ` +
    "explained variance of the first PCA component: " +
    (Object.entries(evr).map(([s, v]) => `${SENSOR_LABELS[s] || s} ${v.length ? (100 * v[0]).toFixed(0) + "%" : "—"}`).join(", ") || "—")));
}

async function loadPose() {
  const id = $("#pose-policy").value;
  const el = $("#fig-pose");
  $("#pose-scores").replaceChildren();
  if (!id) { placeholder(el, "no policy — export a training job first"); return; }
  try {
    // ask first: fetching a result that is not there would be a 404 in the console
    const status = await get(`/api/analysis/pose-recovery/${id}/status?${poseQuery()}`, { quiet: true });
    if (!status.computed) {
      placeholder(el, `not computed yet for policy ${id} with these settings — press Compute`);
      $("#pose-info").textContent = "";
      return;
    }
    const res = await get(`/api/analysis/pose-recovery/${id}?${poseQuery()}`, { quiet: true });
    showPose(res);
    $("#pose-info").textContent = `policy ${id}: stored result`;
  } catch (exc) {
    notify(`pose recovery of policy ${id}: ${exc.message}`);
  }
}

async function computePose() {
  const id = $("#pose-policy").value;
  if (!id) { notify("policy: pick a policy first"); return; }
  const btn = $("#pose-compute");
  btn.disabled = true;
  $("#pose-info").textContent = `computing: holding the robot at each of the 18 poses… (policy ${id})`;
  placeholder($("#fig-pose"), "computing…");
  const started = performance.now();
  try {
    const res = await post(`/api/analysis/pose-recovery/${id}`,
      { seed: Number($("#pose-seed").value || 0), n_pca: Number($("#pose-npca").value || 1) });
    showPose(res);
    $("#pose-info").textContent = `policy ${id}: computed in ${((performance.now() - started) / 1000).toFixed(1)} s`;
  } catch (exc) {
    $("#pose-info").textContent = "";
    placeholder($("#fig-pose"), `failed: ${exc.message}`);
    throw exc;
  } finally { btn.disabled = false; }
}

$("#resp-btn").addEventListener("click", guard(showResponsiveness));
$("#resp-trial").addEventListener("change", guard(showResponsiveness));
$("#resp-reload").addEventListener("click", guard(loadTrials));
$("#pose-policy").addEventListener("change", guard(loadPose));
$("#pose-seed").addEventListener("change", guard(loadPose));
$("#pose-npca").addEventListener("change", guard(loadPose));
$("#pose-load").addEventListener("click", guard(loadPose));
$("#pose-compute").addEventListener("click", guard(computePose));

guard(async () => {
  const [trials] = await Promise.all([loadTrials(), loadPolicies()]);
  if (trials.length) await showResponsiveness();
  await loadPose();
})();
