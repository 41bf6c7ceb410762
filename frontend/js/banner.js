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
  renderAlarms(m.alarms || []);
  updateControls();
}

// The unacknowledged alarms, one line each. The service coalesces repeats of a kind into one
// alarm (count, first_time; reason and time are the latest); a service that does not sends each
// repeat as an alarm of its own, without count and first_time (read as 1 and time). High before
// medium, the latest first; the list scrolls within its few lines' height (app.css), so the
// banner keeps its size however many there are. showMode runs on every mode change and GET /mode:
// lines are reused and written only where what they show changed.
const PRIORITY_ORDER = { high: 0, medium: 1 };
const ALARM_LINES_SHOWN = 3; // the list's max-height in app.css; the rest scroll

function alarmView(a) {
  const count = a.count ?? 1;
  const last = new Date(a.time);
  const first = new Date(a.first_time ?? a.time);
  const clock = (d) => d.toLocaleTimeString();
  return {
    priority: a.priority,
    last: last.getTime(),
    parts: [
      a.priority.toUpperCase(),
      ` · ${a.name}`,
      count > 1 ? ` ×${count}` : "",
      `: ${a.reason}`,
      count > 1 && first.getTime() !== last.getTime()
        ? ` · first ${clock(first)} · last ${clock(last)}`
        : ` · ${clock(last)}`,
    ],
  };
}

const ALARM_PARTS = ["priority", "name", "count", "reason", "when"]; // one span each, in this order

function renderAlarms(alarms) {
  const views = alarms.filter((a) => !a.acknowledged).map(alarmView)
    .sort((x, y) => (PRIORITY_ORDER[x.priority] ?? 9) - (PRIORITY_ORDER[y.priority] ?? 9) || y.last - x.last);
  $("#alarms").classList.toggle("hidden", views.length === 0);
  const more = views.length - ALARM_LINES_SHOWN;
  setText($("#alarm-more"), more > 0 ? `${views.length} alarms · scroll for ${more} more` : "");
  setClass($("#alarm-more"), more > 0 ? "" : "hidden");
  const list = $("#alarm-list");
  while (list.children.length > views.length) list.lastElementChild.remove();
  views.forEach((v, i) => {
    let li = list.children[i];
    if (!li) {
      li = document.createElement("li");
      for (const part of ALARM_PARTS) li.appendChild(document.createElement("span")).className = part;
      list.appendChild(li);
    }
    setClass(li, v.priority);
    v.parts.forEach((text, k) => setText(li.children[k], text));
    const full = v.parts.join("");
    if (li.title !== full) li.title = full; // the whole line, when it is cut to the list's width
  });
}

function renderBanner() {
  const m = S.mode;
  if (!m) return;
  const stale = S.me && Date.now() - S.lastEvent > LIVE_TIMEOUT_MS;
  setClass($("#banner"), stale ? "stale" : m.mode);
  setText($("#mode"), (stale ? "? " : "") + (MODE_LABEL[m.mode] || m.mode));
  const why = m.held ? `HOLDING — ${m.hold_reason || m.reason}` : m.reason;
  setText($("#why"), stale ? `NO LIVE DATA — last known mode ${m.mode}: ${m.reason}` : why);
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
