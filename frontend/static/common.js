// Shared by every page: header (nav, activity, e-stop), message area, API calls, live events.
//
// The operator token comes from <meta name="tactilab-token"> (the server adds it when this
// machine's browser opened the page at a loopback address, see docs/security.md); without it
// the operator can paste one (kept in this browser's localStorage).

export const PAGES = [
  ["live", "Live"], ["demos", "Demos"], ["training", "Training"],
  ["trials", "Trials"], ["results", "Results"], ["analysis", "Analysis"], ["study", "Study"],
];
export const SENSORS = ["realsense", "gelsight", "evetac"];
export const SENSOR_LABELS = { realsense: "RealSense", gelsight: "GelSight", evetac: "Evetac" };
export const COVERAGES_MM = [7, 14, 21];
export const COVERAGE_LABELS = { 7: "Short", 14: "Middle", 21: "Long" };
export const ANGLES_DEG = [-20, -10, 0, 10, 20, 30];
export const FAILURE_MODES = ["broken", "missed_strip", "no_contact", "weak_strike", "timeout", "safety_stop"];
export const PERTURBATIONS = ["force", "visual", "tactile"];

const TOKEN_KEY = "tactilab-operator-token";

function meta(name) {
  const m = document.querySelector(`meta[name="${name}"]`);
  return m ? m.getAttribute("content") : null;
}

export function pageName() { return meta("tactilab-page") || location.pathname.replace(/^\//, "") || "live"; }
export function viserPort() { return meta("tactilab-viser-port"); }
export function token() { return meta("tactilab-token") || localStorage.getItem(TOKEN_KEY) || ""; }

// --- small DOM helpers ---------------------------------------------------------------------
export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

/** h("td", {class: "num", dataset: {id: 3}, onclick}, "text", child, ...) */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (k === "style" && typeof v === "object") Object.assign(el.style, v);
    else if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  for (const c of children.flat()) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function fmt(v, digits = 2, unit = "") {
  if (v === null || v === undefined || Number.isNaN(v)) return "—";
  return (typeof v === "number" ? v.toFixed(digits) : String(v)) + (unit ? " " + unit : "");
}
export function pct(rate) { return rate === null || rate === undefined ? "—" : `${Math.round(100 * rate)}%`; }
// A success rate with its Wilson 95 % interval and trial count: "62% [57–67%] n=360".
export function pctInterval(rate, ci, n) {
  if (rate === null || rate === undefined) return "—";
  const band = ci ? ` [${Math.round(100 * ci[0])}–${Math.round(100 * ci[1])}%]` : "";
  return `${pct(rate)}${band} n=${n}`;
}
export function timeOf(iso) {
  if (!iso) return "—";
  const d = new Date(/[zZ]|[+-]\d\d:\d\d$/.test(iso) ? iso : iso + "Z");
  if (Number.isNaN(d.getTime())) return iso;
  const time = d.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit", second: "2-digit", hourCycle: "h23" });
  if (d.toDateString() === new Date().toDateString()) return time;
  return `${d.toLocaleDateString([], { month: "short", day: "2-digit" })} ${time.slice(0, 5)}`;
}
export function poseText(c, a) { return `${COVERAGE_LABELS[c] ?? c} ${fmt(c, 0)} mm, ${a > 0 ? "+" : ""}${fmt(a, 0)}°`; }
export function badge(text, kind) { return h("span", { class: `badge badge-${kind || String(text || "none").replace(/[^a-z_]/gi, "")}` }, text ?? "—"); }

export function poseSelects(prefix) {
  const cov = h("select", { id: `${prefix}-coverage`, name: "coverage_mm" },
    COVERAGES_MM.map((c) => h("option", { value: c, selected: c === 14 }, `${c} mm (${COVERAGE_LABELS[c]})`)));
  const ang = h("select", { id: `${prefix}-angle`, name: "angle_deg" },
    ANGLES_DEG.map((a) => h("option", { value: a, selected: a === 10 }, `${a > 0 ? "+" : ""}${a}°`)));
  return { cov, ang };
}

// --- messages ------------------------------------------------------------------------------
let messagesEl = null;

function messageArea() {
  if (!messagesEl) {
    messagesEl = $("#messages") || document.body.insertBefore(h("div", { id: "messages" }), document.body.firstChild);
    messagesEl.classList.add("messages");
    messagesEl.setAttribute("aria-live", "polite");
  }
  return messagesEl;
}

/** Show a message; identical open messages are counted rather than repeated. Errors stay until closed. */
export function notify(text, kind = "error", { status, timeoutMs } = {}) {
  const area = messageArea();
  const existing = $$(".msg", area).find((m) => m.dataset.text === text);
  if (existing) {
    const n = Number(existing.dataset.count || 1) + 1;
    existing.dataset.count = n;
    $(".msg-count", existing).textContent = `×${n}`;
    $(".msg-time", existing).textContent = new Date().toLocaleTimeString();
    return existing;
  }
  const close = h("button", { class: "msg-close", title: "dismiss", "aria-label": "dismiss" }, "×");
  const msg = h("div", { class: `msg msg-${kind}`, role: kind === "error" ? "alert" : "status", dataset: { text, status: status ?? "" } },
    h("span", { class: "msg-time" }, new Date().toLocaleTimeString()), h("span", { class: "msg-text" }, text),
    h("span", { class: "msg-count" }), close);
  close.addEventListener("click", () => msg.remove());
  area.prepend(msg);
  while ($$(".msg", area).length > 8) area.lastElementChild.remove();
  const ttl = timeoutMs ?? (kind === "error" ? 0 : 5000);
  if (ttl > 0) setTimeout(() => msg.remove(), ttl);
  return msg;
}
export const info = (text) => notify(text, "info");

// --- API -----------------------------------------------------------------------------------
export class ApiError extends Error {
  constructor(status, message, data) { super(message); this.status = status; this.data = data; }
}

function fieldOf(loc) {
  const parts = (loc || []).filter((p) => p !== "body" && p !== "query" && p !== "path");
  return parts.length ? parts.join(".") : "request";
}

export function describeError(status, data) {
  const detail = data && typeof data === "object" ? data.detail : data;
  if (status === 422 && Array.isArray(detail)) {
    return "invalid input — " + detail.map((d) => `${fieldOf(d.loc)}: ${d.msg}`).join("; ");
  }
  let text = typeof detail === "string" ? detail : detail ? JSON.stringify(detail) : `HTTP ${status}`;
  if (status === 409 && data && data.running) {
    const r = data.running;
    const what = r.ref || r.kind;
    if (!text.includes(what)) text += ` (running: ${r.kind}${r.ref ? " " + r.ref : ""})`;
  }
  if (status === 401) {
    text += meta("tactilab-token") ? "" : " — this page got no operator token (open it at http://127.0.0.1 on the server's machine, or use “token” in the header)";
  }
  return text;
}

/** fetch JSON; on failure shows the error in the message area (unless quiet) and throws ApiError. */
export async function api(method, path, body, { quiet = false } = {}) {
  const headers = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (method !== "GET" && token()) headers.Authorization = `Bearer ${token()}`;
  let res;
  try {
    res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body), cache: "no-store" });
  } catch (exc) {
    const err = new ApiError(0, `server unreachable (${exc.message})`, null);
    if (!quiet) notify(`${method} ${path}: ${err.message}`, "error", { status: 0 });
    throw err;
  }
  const text = await res.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = text; }
  if (!res.ok) {
    const err = new ApiError(res.status, describeError(res.status, data), data);
    if (!quiet) notify(`${method} ${path} → ${res.status}: ${err.message}`, "error", { status: res.status });
    throw err;
  }
  return data;
}
export const get = (path, opts) => api("GET", path, undefined, opts);
export const post = (path, body, opts) => api("POST", path, body, opts);

// The e-stop goes to the stop channel first: a thread of the server on a loopback port of its
// own (app/stop_channel.py) that no flood of API requests can delay. When the page has no
// stop port, or the channel cannot be reached or refuses (another machine's browser, a missing
// token), the API route answers instead and shows its error as any call does.
const STOP_CHANNEL_TIMEOUT_MS = 1500;

export async function sendEstop() {
  const port = meta("tactilab-stop-port");
  if (port && token()) {
    const ctrl = new AbortController();
    const timer = setTimeout(() => ctrl.abort(), STOP_CHANNEL_TIMEOUT_MS);
    try {
      const res = await fetch(`${location.protocol}//${location.hostname}:${port}/api/robot/estop`,
        { method: "POST", headers: { Authorization: `Bearer ${token()}` }, cache: "no-store", signal: ctrl.signal });
      if (res.ok) return await res.json();
    } catch { /* unreachable: the API route below */ } finally { clearTimeout(timer); }
  }
  return post("/api/robot/estop");
}

/** Wrap an async handler: API errors are already shown; anything else is shown too. */
export function guard(fn) {
  return async (...args) => {
    try { return await fn(...args); } catch (exc) {
      if (!(exc instanceof ApiError)) notify(`${exc && exc.message ? exc.message : exc}`, "error");
      return undefined;
    }
  };
}

/** Let a promise run in the background: API errors are already shown, anything else is shown too. */
export function background(promise) {
  promise.catch((exc) => { if (!(exc instanceof ApiError)) notify(`${exc && exc.message ? exc.message : exc}`, "error"); });
}

/** A button that disables itself while its async handler runs. */
export function actionButton(label, handler, attrs = {}) {
  const btn = h("button", { type: "button", ...attrs }, label);
  btn.addEventListener("click", guard(async (ev) => {
    ev.preventDefault();
    btn.disabled = true;
    try { await handler(ev); } finally { btn.disabled = false; }
  }));
  return btn;
}

/** Run ``fn`` every ``ms`` (no overlap); errors are shown once per distinct text (dedup in notify). */
export function every(ms, fn) {
  let busy = false;
  const tick = async () => {
    if (busy) return;
    busy = true;
    try { await fn(); } catch (exc) { if (!(exc instanceof ApiError)) notify(String(exc && exc.message || exc)); } finally { busy = false; }
  };
  tick();
  return setInterval(tick, ms);
}

// --- live events (SSE) ---------------------------------------------------------------------
const listeners = { activity: [], jobs: [], connection: [] };
export const live = { activity: null, estop: { latched: false, reason: null, count: 0 }, jobs: null, connected: false };

export function on(name, fn) {
  listeners[name].push(fn);
  if (name === "activity" && live.connected) fn(live);
  if (name === "jobs" && live.jobs) fn(live.jobs);
}
function emit(name, payload) { for (const fn of listeners[name]) { try { fn(payload); } catch (exc) { notify(String(exc.message || exc)); } } }

function applyActivity(payload) {
  live.activity = payload.activity;
  live.estop = payload.estop;
  live.connected = true;
  emit("activity", live);
}

function startEvents() {
  const es = new EventSource("/api/stream/events");
  es.addEventListener("activity", (e) => applyActivity(JSON.parse(e.data)));
  es.addEventListener("jobs", (e) => { live.jobs = JSON.parse(e.data); emit("jobs", live.jobs); });
  es.onopen = () => { live.connected = true; emit("connection", true); };
  es.onerror = () => { live.connected = false; emit("connection", false); };
}

export function activityText(activity) {
  if (!activity) return "idle";
  const p = activity.progress || {};
  const ref = activity.ref || "";
  let text = ref.startsWith(activity.kind) ? ref : `${activity.kind}${ref ? " · " + ref : ""}`;
  if (activity.kind === "campaign" && p.total) text += ` · ${p.finished ?? 0}/${p.total} (${p.successes ?? 0} lit)`;
  else if (p.t_s !== undefined) text += ` · t=${p.t_s.toFixed(1)} s`;
  else if (activity.started_at) text += ` · ${Math.max(0, Date.now() / 1000 - activity.started_at).toFixed(0)} s`;
  return text;
}

// --- header --------------------------------------------------------------------------------
function header() {
  const current = pageName();
  const nav = h("nav", { class: "nav" }, PAGES.map(([id, label]) =>
    h("a", { href: `/${id}`, class: id === current ? "active" : null, "aria-current": id === current ? "page" : null }, label)));
  const act = h("div", { class: "hdr-activity", id: "hdr-activity", title: "what the robot is doing" },
    h("span", { class: "dot" }), h("span", { class: "hdr-activity-text", id: "activity-text" }, "connecting…"));
  const jobs = h("a", { class: "hdr-jobs", id: "hdr-jobs", href: "/training", title: "training jobs" });
  const tokenBtn = token() ? null : h("button", { class: "hdr-token", type: "button", title: "set the operator token" }, "token");
  if (tokenBtn) tokenBtn.addEventListener("click", () => {
    const t = prompt("Operator token (see <data_dir>/operator_token on the server):", localStorage.getItem(TOKEN_KEY) || "");
    if (t !== null) { localStorage.setItem(TOKEN_KEY, t.trim()); location.reload(); }
  });
  const estopState = h("span", { class: "estop-state", id: "estop-state" });
  const reset = actionButton("Reset e-stop", async () => { applyActivityFromStatus(await post("/api/robot/reset")); info("e-stop reset"); },
    { id: "reset-btn", class: "reset", hidden: true });
  const estop = h("button", { type: "button", id: "estop-btn", class: "estop", title: "stop the robot now (latched)" }, "E-STOP");
  estop.addEventListener("click", guard(async () => {
    estop.classList.add("pressed");
    try { applyActivityFromStatus(await sendEstop()); } finally { estop.classList.remove("pressed"); }
  }));
  return h("header", { class: "topbar", id: "topbar" },
    h("a", { class: "brand", href: "/live" }, "tactilab"), nav, act, jobs, h("div", { class: "spacer" }), tokenBtn,
    h("div", { class: "estop-box" }, estopState, reset, estop));
}

function applyActivityFromStatus(status) {
  if (status && status.estop) applyActivity({ activity: status.activity, estop: status.estop });
}

function renderHeader(state) {
  const bar = $("#topbar");
  $("#activity-text").textContent = activityText(state.activity);
  $("#hdr-activity").dataset.kind = state.activity ? state.activity.kind : "idle";
  const latched = !!(state.estop && state.estop.latched);
  bar.classList.toggle("latched", latched);
  document.body.classList.toggle("estop-latched", latched);
  $("#estop-state").textContent = latched ? `E-STOP LATCHED${state.estop.reason ? " — " + state.estop.reason : ""}` : "";
  $("#reset-btn").hidden = !latched;
}

function renderJobs(jobs) {
  const running = jobs.filter((j) => ["starting", "running"].includes(j.status && j.status.state));
  const el = $("#hdr-jobs");
  el.textContent = running.length ? `training: ${running.map((j) => `#${j.id} ${Math.round(100 * (j.status.progress || 0))}%`).join(", ")}` : "";
}

// an activity shown with elapsed seconds needs a tick even when nothing changes on the server
setInterval(() => { if (live.connected && live.activity) $("#activity-text").textContent = activityText(live.activity); }, 1000);

export function mountChrome() {
  document.body.prepend(header());
  messageArea();
  document.body.insertBefore(messagesEl, $("#topbar").nextSibling);
  on("activity", renderHeader);
  on("jobs", renderJobs);
  on("connection", (ok) => { $("#topbar").classList.toggle("offline", !ok); if (!ok) $("#activity-text").textContent = "server unreachable — retrying…"; });
  window.addEventListener("unhandledrejection", (ev) => {
    if (ev.reason instanceof ApiError) { ev.preventDefault(); return; }
  });
  startEvents();
}

// --- plotly --------------------------------------------------------------------------------
export const PLOT_CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["lasso2d", "select2d"] };

/** Draw a server figure ({data, layout}); skipped when unchanged since the last draw. */
const drawn = new WeakMap();
export function drawFigure(el, fig, layoutExtra = {}) {
  const key = JSON.stringify([fig, layoutExtra]);
  if (drawn.get(el) === key && el.classList.contains("js-plotly-plot")) return false;
  drawn.set(el, key);
  const layout = { font: { family: "system-ui, sans-serif", size: 12 }, margin: { t: 48, l: 60, r: 20, b: 50 }, ...fig.layout, ...layoutExtra };
  window.Plotly.react(el, fig.data, layout, PLOT_CONFIG);
  return true;
}
