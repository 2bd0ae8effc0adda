// Live: the 3D view, the three sensor streams, robot state, the current activity.

import { $, actionButton, activityText, h, info, mountChrome, on, post, viserPort } from "./common.js";
import { StateView, sensorGrid } from "./streams.js";

mountChrome();

const port = viserPort();
const view = $("#view3d");
if (port) {
  const src = `${location.protocol}//${location.hostname}:${port}/`;
  view.append(h("iframe", { src, title: "viser 3D view of the work cell", id: "viser-frame", allow: "fullscreen" }));
  $("#view3d-hint").append(h("a", { href: src, target: "_blank", rel: "noopener" }, "open in its own tab"));
} else {
  view.append(h("div", { class: "empty", id: "viser-off" },
    "3D view off: the server was started without the viser view (tactilab serve starts it unless told not to)."));
}

sensorGrid($("#sensors"));
new StateView($("#state"));

const STOPS = {
  recording: ["Stop recording", "/api/demos/stop"],
  trial: ["Stop trial", "/api/trials/stop"],
  campaign: ["Cancel campaign", "/api/campaigns/cancel"],
};
let shownKind = null;
on("activity", (state) => {
  const a = state.activity;
  $("#activity-big").textContent = a ? a.kind : "idle";
  $("#activity-big").dataset.kind = a ? a.kind : "idle";
  $("#activity-progress").textContent = a ? activityText(a) : state.estop.latched ? "e-stop latched — reset it in the header" : "the robot is free";
  const kind = a ? a.kind : null;
  if (kind !== shownKind) {
    shownKind = kind;
    const actions = $("#activity-actions");
    actions.replaceChildren();
    if (kind && STOPS[kind]) {
      const [label, path] = STOPS[kind];
      actions.append(actionButton(label, async () => { await post(path); info(`${label}: requested`); }, { class: "warn" }));
    }
  }
});
