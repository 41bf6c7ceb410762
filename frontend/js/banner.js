// Always on top: the mode banner (mode, reason, since when, the live-data watchdog), the alarms,
// the handles, tracking and tool chips, the e-stop and the mode controls (mode requests, takeover,
// release, reset, acknowledge), which all answer the mode.
import { api } from "./api.js";
import { updateControls } from "./controls.js";
import { $, $$, debounce, guarded, setClass, setText } from "./dom.js";
import { S } from "./state.js";

const MODE_LABEL = {
  standby: "Standby", calibrating: "Calibrating", active: "Active", tele_surgical: "Tele-surgical", fault: "Fault",
};
const LIVE_TIMEOUT_MS = 1500; // tool events come at 10 Hz: after this long without one, the banner may be stale

export function showMode(m) {
  S.mode = m;
  renderBanner();
  const alarms = m.alarms || [];
  $("#alarms").classList.toggle("hidden", alarms.length === 0);
  $("#alarm-list").replaceChildren(
    ...alarms.map((a) => {
      const li = document.createElement("li");
      li.className = a.priority;
      li.textContent = `${a.priority.toUpperCase()} · ${new Date(a.time).toLocaleTimeString()} · ${a.name}: ${a.reason}`;
      return li;
    }),
  );
  updateControls();
}

function renderBanner() {
  const m = S.mode;
  if (!m) return;
  const stale = S.me && Date.now() - S.lastEvent > LIVE_TIMEOUT_MS;
  setClass($("#banner"), stale ? "stale" : m.mode);
  setText($("#mode"), (stale ? "? " : "") + (MODE_LABEL[m.mode] || m.mode));
  setText($("#why"), stale ? `NO LIVE DATA — last known mode ${m.mode}: ${m.reason}` : m.reason);
  const since = new Date(m.since);
  const secs = Math.max(0, Math.round((Date.now() - since.getTime()) / 1000));
  const ago = secs < 120 ? `${secs} s` : secs < 7200 ? `${Math.floor(secs / 60)} min` : `${Math.floor(secs / 3600)} h`;
  setText($("#since"), `since ${since.toLocaleTimeString()} (${ago})`);
  setClass($("#handles"), "chip" + (m.handles_engaged ? "" : " hidden"));
  setText($("#live"), stale ? "NO LIVE DATA" : "live");
  setClass($("#live"), "chip " + (stale ? "bad" : "good"));
}

export function showTool(ev) {
  const tr = $("#tracking");
  const age = ev.pose_age_s;
  setText(tr, ev.tracking_fresh ? "tracking ok" : `TRACKING STALE${age != null ? ` (${age.toFixed(1)} s)` : ""}`);
  tr.title = `camera tracking of the platform; last pose ${age == null ? "never" : (1000 * age).toFixed(0) + " ms"} ago`;
  setClass(tr, "chip " + (ev.tracking_fresh ? "good" : "bad"));
  const tool = $("#tool");
  if (ev.distance_mm == null) {
    setText(tool, ev.nearest_region ? "tool —" : "no forbidden regions");
    setClass(tool, "chip");
  } else {
    // To the millimetre in the banner (a tenth would repaint it ten times a second while moving).
    setText(tool, `tool ${ev.distance_mm.toFixed(0)} mm from ${ev.nearest_region} · risk ${ev.risk}`);
    setClass(tool, "chip " + (ev.risk || ""));
  }
}

export async function refreshMode() {
  const m = await guarded("mode", () => api("/mode"));
  if (m) showMode(m);
}
export const refreshModeSoon = debounce(refreshMode, 100);

async function post(path, body, what) {
  const out = await guarded(what, () => api(path, { method: "POST", body }));
  if (out && out.mode) showMode(out);
  return out;
}

export function wireBanner() {
  // The e-stop is always accepted: no confirmation dialog, no waiting for anything else.
  $("#estop").onclick = () => post("/mode/estop", { reason: "e-stop on the dashboard" }, "E-STOP");
  $("#ack").onclick = () => post("/alarms/acknowledge", undefined, "acknowledge");
  for (const b of $$(".mode-req")) b.onclick = () => post("/mode", { target: b.dataset.target }, `request ${b.dataset.target}`);
  $("#takeover").onclick = () => post("/mode/takeover", {}, "takeover");
  $("#release").onclick = () => post("/mode/release", undefined, "release");
  $("#reset").onclick = () => post("/mode/reset", {}, "reset");
  setInterval(renderBanner, 250);
}
