// Which controls are enabled, from the role (data-may), the mode and what runs now, and the
// stepper's done/current marks. Every feature calls updateControls() after it changes the state.
import { $, $$ } from "./dom.js";
import { updateMotionControls } from "./motion.js";
import { updateRegistrationControls } from "./registration.js";
import { S, may, whoMay } from "./state.js";

export function updateControls() {
  const m = S.mode ? S.mode.mode : null;
  const allowed = S.mode ? S.mode.allowed : [];
  for (const b of $$("[data-may]")) {
    const action = b.dataset.may;
    b.disabled = !may(action);
    b.title = may(action) ? "" : `needs the role ${whoMay(action)} (you are ${S.me ? S.me.role : "signed out"})`;
  }
  for (const b of $$(".mode-req")) {
    const t = b.dataset.target;
    if (may("mode")) {
      b.disabled = t === m || !allowed.includes(t);
      b.title = t === m ? "current mode" : allowed.includes(t) ? "" : "not allowed now (its guards fail)";
    }
    b.classList.toggle("primary", t === m);
  }
  const handles = S.mode && S.mode.handles_engaged;
  if (may("takeover")) {
    $("#takeover").disabled = m === "fault" || handles;
    $("#release").disabled = !handles;
  }
  if (may("reset")) $("#reset").disabled = m !== "fault";
  if (may("acknowledge")) $("#ack").disabled = !(S.mode && (S.mode.alarms || []).some((a) => !a.acknowledged));
  $("#estop").disabled = !S.me;
  const cal = may("calibrate");
  const hasSession = !!S.session;
  const poses = S.poses.length;
  const calibrating = m === "calibrating";
  const capTitle = !calibrating ? "capture moves the robot: switch to calibrating first" : "";
  for (const id of ["#capture-one", "#capture-all"]) {
    const b = $(id);
    if (cal) {
      b.disabled = !hasSession || !calibrating || S.capturing || S.autoRun;
      b.title = capTitle;
    }
  }
  $("#capture-stop").disabled = !S.autoRun;
  // The session may not change under a capture (it would store into the other one).
  $("#session-select").disabled = S.capturing || S.autoRun;
  if (cal) $("#new-session").disabled = S.capturing || S.autoRun;
  if (cal) {
    $("#solve").disabled = !hasSession || S.solving || S.poses.filter((p) => !p.excluded).length < 3;
    $("#activate").disabled = !(S.review && S.review.passed) || isInForce();
  }
  $("#export-measurements").disabled = !hasSession || poses === 0;
  $("#export-result").disabled = !S.result;
  updateStepper();
  updateRegistrationControls(); // the registration step's own conditions, after the role's
  updateMotionControls(); // the task panel's
}

function isInForce() {
  return !!(S.inForce && S.result && S.inForce.result_id === S.result.result_id);
}

export function updateStepper() {
  const target = Number($("#target").value) || 30;
  const done = {
    1: !!(S.board && S.board.left === "ok" && S.board.right === "ok"),
    2: S.poses.length >= target,
    3: !!S.result,
    4: !!(S.review && S.review.passed),
    5: isInForce(),
  };
  let current = null;
  for (const li of $$("#stepper li")) {
    const k = Number(li.dataset.step);
    li.classList.toggle("done", done[k]);
    const isCurrent = !done[k] && current === null;
    if (isCurrent) current = k;
    li.classList.toggle("current", isCurrent);
  }
}
