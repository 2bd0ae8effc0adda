// Live sensor images and robot state over WebSocket (used by the Live and Trials pages).

import { SENSORS, SENSOR_LABELS, fmt, h, activityText } from "./common.js";

export function wsUrl(path) {
  return `${location.protocol === "https:" ? "wss" : "ws"}://${location.host}${path}`;
}

/** One sensor stream: binary JPEG messages → blob URL in an <img>; measured fps. */
export class SensorView {
  constructor(sensor) {
    this.sensor = sensor;
    this.count = 0;
    this.times = [];
    this.url = null;
    this.lastFrameAt = 0;
    this.img = h("img", { alt: `${SENSOR_LABELS[sensor]} (no frame yet)`, class: "sensor-img" });
    this.fpsEl = h("span", { class: "fps", title: "frames per second received" }, "— fps");
    this.statusEl = h("span", { class: "sensor-status" }, "connecting");
    this.el = h("figure", { class: "sensor", dataset: { sensor, frames: 0 } },
      h("figcaption", {}, h("span", { class: "sensor-name" }, SENSOR_LABELS[sensor]), this.statusEl, this.fpsEl),
      h("div", { class: "sensor-frame" }, this.img));
    this.shown = 0;
    this.img.addEventListener("load", () => {  // a frame decoded and on screen
      this.shown += 1;
      this.el.dataset.shown = this.shown;
      this.el.dataset.size = `${this.img.naturalWidth}x${this.img.naturalHeight}`;
    });
    this.connect();
    setInterval(() => this.updateFps(), 500);
  }

  connect() {
    const ws = new WebSocket(wsUrl(`/api/stream/sensors/${this.sensor}`));
    ws.binaryType = "blob";
    ws.onopen = () => this.setStatus("live", "waiting");
    ws.onmessage = (ev) => this.frame(ev.data);
    ws.onclose = () => { this.setStatus("disconnected", "down"); setTimeout(() => this.connect(), 1500); };
    this.ws = ws;
  }

  setStatus(text, kind) { this.statusEl.textContent = text; this.el.dataset.status = kind; }

  frame(data) {
    const blob = data instanceof Blob && data.type ? data : new Blob([data], { type: "image/jpeg" });
    const url = URL.createObjectURL(blob);
    const old = this.url;
    this.url = url;
    this.img.src = url;
    if (old) this.img.addEventListener("load", () => URL.revokeObjectURL(old), { once: true });
    this.count += 1;
    const now = performance.now();
    this.lastFrameAt = now;
    if (this.firstFrameAt === undefined) this.firstFrameAt = now;
    this.times.push(now);
    this.el.dataset.frames = this.count;
    if (this.el.dataset.status !== "live") this.setStatus("live", "live");
  }

  updateFps() {
    const now = performance.now();
    while (this.times.length && now - this.times[0] > 2000) this.times.shift();
    // frames received in the last 2 s over the 2 s (or over the time since the first frame):
    // a burst of late-delivered frames does not read as a high rate
    const n = this.times.length;
    const span = Math.min(2000, now - (this.firstFrameAt ?? now));
    const fps = n >= 2 && span > 250 ? n / (span / 1000) : 0;
    const stale = this.count > 0 && now - this.lastFrameAt > 2000;
    this.fpsEl.textContent = `${fps.toFixed(1)} fps`;
    this.el.dataset.fps = fps.toFixed(1);
    this.el.classList.toggle("stale", stale);
    if (stale && this.el.dataset.status === "live") this.statusEl.textContent = "no new frames";
  }
}

export function sensorGrid(container) {
  const views = SENSORS.map((s) => new SensorView(s));
  container.append(...views.map((v) => v.el));
  return views;
}

const RAD2DEG = 180 / Math.PI;

/** Robot state (20 Hz JSON) rendered as a dense key/value panel; ``onState`` gets every message. */
export class StateView {
  constructor(container, { compact = false, onState = null } = {}) {
    this.onState = onState;
    this.compact = compact;
    this.fields = {};
    const rows = [
      ["activity", "activity"], ["estop", "e-stop"], ["cell", "work cell"], ["t", "cell time"], ["mode", "mode"], ["contact", "contact"],
      ["lit", "match"], ["pose", "pose label"], ["pos", "EE position"], ["quat", "EE quaternion"],
      ["force", "force (N)"], ["torque", "torque (N·m)"], ["stop", "stop reason"],
    ].filter(([k]) => !compact || !["quat", "torque"].includes(k));
    const dl = h("dl", { class: "kv state" });
    for (const [key, label] of rows) {
      this.fields[key] = h("dd", { dataset: { field: key } }, "—");
      dl.append(h("dt", {}, label), this.fields[key]);
    }
    this.el = h("div", { class: "state-view", dataset: { connected: "no" } }, dl);
    container.append(this.el);
    this.pending = null;
    this.connect();
    setInterval(() => this.flush(), 100);
  }

  connect() {
    const ws = new WebSocket(wsUrl("/api/stream/state"));
    ws.onopen = () => { this.el.dataset.connected = "yes"; };
    ws.onmessage = (ev) => { this.pending = JSON.parse(ev.data); if (this.onState) this.onState(this.pending); };
    ws.onclose = () => { this.el.dataset.connected = "no"; setTimeout(() => this.connect(), 1500); };
  }

  set(key, text, cls) {
    const el = this.fields[key];
    if (!el) return;
    if (el.textContent !== text) el.textContent = text;
    el.className = cls || "";
  }

  flush() {
    const s = this.pending;
    if (!s) return;
    this.pending = null;
    this.set("activity", activityText(s.activity), s.activity ? "on" : "");
    this.set("estop", s.estop.latched ? `LATCHED${s.estop.reason ? " (" + s.estop.reason + ")" : ""}` : "released", s.estop.latched ? "bad" : "");
    const hw = s.hardware;
    if (hw) this.set("cell", hw.connected ? `${hw.backend}: connected` : `${hw.backend}: NOT CONNECTED — ${hw.error || "connecting"}`,
                     hw.connected ? "good" : "bad");
    else this.set("cell", "simulator");
    const r = s.robot;
    if (!r) {
      for (const k of ["t", "mode", "contact", "lit", "pose", "pos", "quat", "force", "torque", "stop"]) this.set(k, "—");
      this.set("mode", "no robot feed");
      return;
    }
    this.set("t", fmt(r.t_s, 2, "s"));
    this.set("mode", r.mode ?? "—", r.mode === "stopped" ? "bad" : "");
    // Hardware cannot see the match: contact and flame are null there and the operator logs the outcome.
    if (r.in_contact == null) this.set("contact", "—");
    else this.set("contact", r.in_contact ? "in contact" : "free", r.in_contact ? "on" : "");
    if (r.lit == null) this.set("lit", "— (operator logs the outcome)");
    else this.set("lit", r.broken ? "BROKEN" : r.lit ? "LIT" : "unlit", r.broken ? "bad" : r.lit ? "good" : "");
    if (r.pose_label) this.set("pose", `${fmt(r.pose_label.coverage_mm, 0)} mm, ${fmt(r.pose_label.angle_deg, 0)}°`);
    const p = r.ee_pose || [];
    if (p.length >= 7) {
      this.set("pos", `${(p[0] * 1000).toFixed(1)}, ${(p[1] * 1000).toFixed(1)}, ${(p[2] * 1000).toFixed(1)} mm`);
      this.set("quat", p.slice(3, 7).map((v) => v.toFixed(3)).join(", "));
    }
    const w = r.wrench || [];
    if (w.length >= 6) {
      const fn = Math.hypot(w[0], w[1], w[2]);
      this.set("force", `${w.slice(0, 3).map((v) => v.toFixed(2)).join(", ")}  |F| ${fn.toFixed(2)}`, fn > 10 ? "warn" : "");
      this.set("torque", w.slice(3, 6).map((v) => v.toFixed(3)).join(", "));
    }
    this.set("stop", r.stop_reason || "—", r.stop_reason ? "bad" : "");
  }
}

export { RAD2DEG };
