// Step 5, activate: the calibration in force (GET /robot) and putting the reviewed result in force.
import { api } from "./api.js";
import { updateControls } from "./controls.js";
import { $, guarded, notify } from "./dom.js";
import { S } from "./state.js";

export async function refreshInForce() {
  const robot = await guarded("robot", () => api("/robot"));
  S.inForce = robot ? robot.calibration_in_force : null;
  $("#in-force").textContent = S.inForce
    ? `In force: result ${S.inForce.result_id} (mean position error ${S.inForce.error_mm.toFixed(3)} mm).`
    : "No calibration in force: the robot cannot go active.";
  updateControls();
}

async function activate() {
  const out = await guarded("activate", () => api(`/calibrations/${S.session}/activate`, { method: "POST" }));
  if (out) notify(`Result ${out.result_id} is in force (mean position error ${out.error_mm.toFixed(3)} mm).`, "info");
  await refreshInForce();
}

export function wireActivate() {
  $("#activate").onclick = activate;
}
