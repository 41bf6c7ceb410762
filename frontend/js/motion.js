// The task panel (contract §10, active mode): a tool-tip path from a file (JSON {"frame", "points"}
// or CSV rows x,y,z, mm) or on the model (a line ending at one of the simulated patient's targets),
// planned by the service (POST /tasks: the placement's segments and length, or the reason it
// cannot be placed), started, paused and aborted; its state, phase, progress and tracking error
// from the "task" events, and a live plot of the tracking error (the trace on opening, the events
// after). Every refusal goes to the notice line or the panel, with the service's reason.
import { api, ApiError } from "./api.js";
import { lineChart } from "./charts.js";
import { $, fmtMm, notify, setClass, setText } from "./dom.js";
import { S, may } from "./state.js";

const FINAL = new Set(["done", "aborted"]);
const MAX_POINTS = 5000; // POST /tasks takes 2..5000 points
const PLOT_POINTS = 400; // the plot keeps at most this many (a long trace is thinned, not cut)
const PLOT_INTERVAL_MS = 500; // redrawn at most twice a second: the events come at ~10 Hz

// The panel's own state; the page's shared S keeps nothing of it.
const M = {
  path: null, // {frame, points: [[x,y,z]...], source}: what Plan sends
  task: null, // the TaskOut shown (GET /tasks/{id}, POST answers, "task" events)
  samples: [], // [[t s, error mm]] of the task shown
  tClock: null, // for events without "t": page seconds minus task seconds, set by the first sample
  lastEvent: null, // the last "task" event of the task shown: latest error and tool position
  targets: {}, // the simulated patient's targets (model frame), if any
  busy: false,
  plotTimer: null,
};
export const motionState = M;

// -------------------------------------------------------------------------------- path files
function checkPoints(points, where) {
  if (!Array.isArray(points) || points.length < 2 || points.length > MAX_POINTS) {
    throw new Error(`${where}: a path needs 2 to ${MAX_POINTS} points, got ${Array.isArray(points) ? points.length : "none"}`);
  }
  points.forEach((p, i) => {
    if (!Array.isArray(p) || p.length !== 3 || !p.every((v) => typeof v === "number" && Number.isFinite(v))) {
      throw new Error(`${where}: point ${i} must be three finite numbers (mm)`);
    }
  });
  return points;
}

// A path file: JSON {"frame": "model"|"camera", "points": [[x, y, z], ...]} (mm), or CSV/text rows
// "x,y,z" (commas, semicolons or spaces; a header line and # comments skipped) in ``csvFrame``.
export function parsePathFile(text, where, csvFrame = "camera") {
  const trimmed = text.trim();
  if (trimmed.startsWith("{")) {
    let obj;
    try {
      obj = JSON.parse(trimmed);
    } catch (e) {
      throw new Error(`${where}: not JSON (${e.message})`);
    }
    const frame = obj.frame ?? "camera";
    if (frame !== "model" && frame !== "camera") throw new Error(`${where}: frame must be "model" or "camera", not ${JSON.stringify(frame)}`);
    return { frame, points: checkPoints(obj.points, where) };
  }
  const points = [];
  trimmed.split(/\r?\n/).forEach((line, k) => {
    const s = line.trim();
    if (!s || s.startsWith("#")) return;
    const cells = s.split(/[,;\s]+/).filter(Boolean);
    const values = cells.map(Number);
    if (cells.length !== 3 || !values.every(Number.isFinite)) {
      if (points.length === 0 && k === 0 && values.some((v) => !Number.isFinite(v))) return; // a header
      throw new Error(`${where}: line ${k + 1} is not three numbers x,y,z (mm): ${JSON.stringify(s.slice(0, 60))}`);
    }
    points.push(values);
  });
  return { frame: csvFrame, points: checkPoints(points, where) };
}

const sub = (a, b) => a.map((v, i) => v - b[i]);
const norm = (a) => Math.hypot(...a);
export function pathLength(points) {
  let L = 0;
  for (let i = 1; i < points.length; i++) L += norm(sub(points[i], points[i - 1]));
  return L;
}

// A drilling line on the model: from the entry, ``length`` mm out from the target along
// ``direction`` (model frame), to the target.
export function lineToTarget(target, direction, length) {
  const n = norm(direction);
  if (!(n > 0)) throw new Error("the direction must be three numbers, not all zero");
  if (!(length > 0)) throw new Error("the length must be positive (mm)");
  const u = direction.map((v) => v / n);
  return [target.map((v, i) => v + length * u[i]), target.slice()];
}

function setPath(path) {
  M.path = path;
  renderPath();
  updateMotionControls();
}

async function onPathFile(e) {
  const file = e.target.files[0];
  if (!file) return;
  try {
    const parsed = parsePathFile(await file.text(), file.name, $("#task-csv-frame").value);
    setPath({ ...parsed, source: file.name });
  } catch (err) {
    setPath(null);
    notify(`path: ${err.message}`);
  }
  e.target.value = "";
}

function onFromModel() {
  const name = $("#task-target").value;
  try {
    if (!name || !M.targets[name]) throw new Error("no target chosen (the simulated patient's targets)");
    const dir = $("#task-dir").value.split(/[,;\s]+/).filter(Boolean).map(Number);
    if (dir.length !== 3 || !dir.every(Number.isFinite)) throw new Error("the direction must be three numbers x, y, z");
    const points = lineToTarget(M.targets[name], dir, Number($("#task-length").value));
    setPath({ frame: "model", points, source: `line to ${name}` });
    if (!$("#task-name").value) $("#task-name").value = `drill ${name}`;
  } catch (err) {
    notify(`path on the model: ${err.message}`);
  }
}

// ----------------------------------------------------------------------------------- actions
async function act(what, fn) {
  if (M.busy) return undefined;
  M.busy = true;
  updateMotionControls();
  try {
    return await fn();
  } catch (e) {
    const reason = e instanceof ApiError ? `${e.message} (HTTP ${e.status})` : e.message;
    setText($("#task-run-status"), `${what} refused: ${reason}`);
    $("#task-run-status").className = "error";
    notify(`${what}: ${reason}`);
    return undefined;
  } finally {
    M.busy = false;
    updateMotionControls();
  }
}

async function plan() {
  const p = M.path;
  if (!p) return;
  const status = $("#task-plan-status");
  setText(status, "planning…");
  status.className = "muted";
  const body = {
    frame: p.frame, points: p.points, speed_mm_s: Number($("#task-speed").value),
    closed_loop: $("#task-closed").checked, name: $("#task-name").value.trim(),
  };
  M.busy = true;
  updateMotionControls();
  try {
    const task = await api("/tasks", { method: "POST", body });
    showTask(task, { fresh: true });
  } catch (e) {
    // 422 (cannot be placed: out of reach, off the arm's plane, in a region's margin) or 409 (no
    // calibration or registration in force): the reason is the planning's answer, shown in place.
    setText(status, e instanceof ApiError ? `cannot be planned (HTTP ${e.status}): ${e.message}` : `cannot be planned: ${e.message}`);
    status.className = "error";
  } finally {
    M.busy = false;
    updateMotionControls();
  }
}

async function command(verb) {
  const t = M.task;
  if (!t) return;
  const out = await act(verb, () => api(`/tasks/${t.id}/${verb}`, { method: "POST" }));
  if (out) {
    setText($("#task-run-status"), "");
    showTask(out);
  }
}

// ----------------------------------------------------------------------------- the task shown
// Show ``task`` (a TaskOut). ``fresh``: just planned here (no trace yet).
export function showTask(task, { fresh = false } = {}) {
  const other = !M.task || M.task.id !== task.id;
  const ended = !other && !FINAL.has(M.task.state) && FINAL.has(task.state);
  M.task = { ...(other ? {} : M.task), ...task };
  if (ended) loadTrace(task.id, { replace: true }); // the whole record, not only the ~10 Hz events
  if (other) {
    M.samples = [];
    M.tClock = null;
    M.lastEvent = null;
    if (!fresh) loadTrace(task.id);
  }
  if (fresh) {
    const status = $("#task-plan-status");
    setText(status, `Task ${task.id} planned: ${task.segments} segment${task.segments === 1 ? "" : "s"}, ` +
      `${fmtMm(task.length_mm, 1)} mm at ${task.speed_mm_s} mm/s, ${task.frame} frame` +
      `${task.closed_loop ? ", closed loop" : ", open loop"}`);
    status.className = "";
  }
  renderTask();
  schedulePlot();
}

// ``replace``: the trace alone (the task is over: every sample is in it, on the service's times).
async function loadTrace(id, { replace = false } = {}) {
  let trace;
  try {
    trace = await api(`/tasks/${id}/trace`);
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 404)) notify(`task ${id} trace: ${e.message}`);
    return;
  }
  if (!M.task || M.task.id !== id) return; // another task is shown by now
  const t0 = trace.t && trace.t.length ? trace.t[0] : 0; // seconds from the first sample
  const fromTrace = (trace.t || []).map((t, i) => [t - t0, trace.error_mm[i]]).filter((p) => Number.isFinite(p[1]));
  const last = fromTrace.length ? fromTrace[fromTrace.length - 1][0] : -Infinity;
  M.samples = replace ? fromTrace : [...fromTrace, ...M.samples.filter((p) => p[0] > last)]; // events that came meanwhile
  if (fromTrace.length && M.tClock === null) M.tClock = performance.now() / 1000 - last;
  schedulePlot();
}

// Whether task ``t`` (another client's, 3D Slicer's proposal, a restart) takes the place of the
// one ``shown``: if none is, or ``t`` is not over and the one shown is over, or ``t`` runs now, or
// ``t`` is newer and the one shown does not run. An older paused task (its event, or the tab's
// own refresh answering late) must not push a new proposal out of view.
function displaces(shown, t) {
  if (!shown) return true;
  if (shown.id === t.id || FINAL.has(t.state)) return false;
  return FINAL.has(shown.state) || t.state === "running" || (t.id > shown.id && shown.state !== "running");
}

// A "task" event: TaskOut without the path, with the latest error and the measured tool.
export function onTaskEvent(ev) {
  if (displaces(M.task, ev)) showTask(ev);
  if (!M.task || M.task.id !== ev.id) return;
  if (!FINAL.has(M.task.state) && FINAL.has(ev.state)) loadTrace(ev.id, { replace: true });
  M.task = { ...M.task, ...ev };
  M.lastEvent = ev;
  if (ev.error_mm != null && Number.isFinite(ev.error_mm)) {
    let t = ev.t;
    if (!Number.isFinite(t)) { // the page's clock, aligned to the trace's times
      const now = performance.now() / 1000;
      if (M.tClock === null) M.tClock = now - (M.samples.length ? M.samples[M.samples.length - 1][0] : 0);
      t = now - M.tClock;
    }
    M.samples.push([t, ev.error_mm]);
  }
  renderTask();
  schedulePlot();
}

function renderPath() {
  const p = M.path;
  setText($("#task-path-info"), p
    ? `${p.source}: ${p.points.length} points, ${pathLength(p.points).toFixed(1)} mm, ${p.frame} frame ` +
      `(from ${p.points[0].map((v) => v.toFixed(1)).join(", ")} to ${p.points[p.points.length - 1].map((v) => v.toFixed(1)).join(", ")})`
    : "no path loaded");
}

function renderTask() {
  const t = M.task;
  if (!t) return;
  setText($("#task-id"), `${t.id}${t.name ? ` · ${t.name}` : ""} · ${t.segments ?? "?"} segment(s), ${fmtMm(t.length_mm, 1)} mm` +
    `${t.created_by ? ` · by ${t.created_by}` : ""}`);
  // A proposal from 3D Slicer (OpenIGTLink POINT list, docs/slicer.md): planned only, it runs when a surgeon starts it here.
  const fromSlicer = t.origin === "igtl";
  $("#task-origin-row").hidden = !fromSlicer;
  setText($("#task-origin"), fromSlicer ? `proposed from 3D Slicer${t.state === "planned" ? ": check the path, then Start" : ""}` : "");
  const state = $("#task-state");
  setText(state, `${t.state}${t.phase ? ` · ${t.phase}` : ""}${t.segments > 1 ? ` (segment ${(t.segment ?? 0) + 1} of ${t.segments})` : ""}` +
    `${t.reason ? ` — ${t.reason}` : ""}`);
  setClass(state, t.state === "aborted" ? "bad" : "");
  const pct = Math.max(0, Math.min(1, t.progress || 0)) * 100;
  $("#task-bar").style.width = `${pct.toFixed(1)}%`;
  setText($("#task-progress"), `${pct.toFixed(0)} %`);
  const e = t.tracking_error_mm || {};
  setText($("#task-error"), e.samples
    ? `${fmtMm(e.rms)} · ${fmtMm(e.max)} mm (${e.samples} samples)`
    : "— (no samples yet)");
  const ev = M.lastEvent;
  setText($("#task-latest"), ev
    ? `${ev.error_mm == null ? "—" : fmtMm(ev.error_mm) + " mm"} · ${ev.tool_mm ? ev.tool_mm.map((v) => v.toFixed(1)).join(", ") : "—"}`
    : "—");
  updateMotionControls();
}

function schedulePlot() {
  if (M.plotTimer !== null) return;
  M.plotTimer = setTimeout(() => {
    M.plotTimer = null;
    drawErrorPlot();
  }, PLOT_INTERVAL_MS);
}

// Every k-th sample and the largest of each stretch, at most ~PLOT_POINTS: the peaks stay in view.
function thinned(samples) {
  if (samples.length <= PLOT_POINTS) return samples;
  const k = Math.ceil(samples.length / PLOT_POINTS);
  const out = [];
  for (let i = 0; i < samples.length; i += k) {
    let best = samples[i];
    for (let j = i + 1; j < Math.min(i + k, samples.length); j++) if (samples[j][1] > best[1]) best = samples[j];
    out.push(best);
  }
  return out;
}

export function drawErrorPlot() {
  if (S.tab !== "motion") return; // drawn when the tab is shown (tabs.js)
  const svg = $("#task-error-plot");
  svg.dataset.samples = String(M.samples.length); // what the plot holds, for a reader (and the tests)
  svg.dataset.max = M.samples.length ? String(Math.max(...M.samples.map((p) => p[1]))) : "";
  lineChart(svg, M.samples.length ? [{ name: "tracking error", color: "#1f7a35", points: thinned(M.samples) }] : [], {
    xLabel: "time (s)", yLabel: "error (mm)", dots: false, empty: M.task ? "no tracking samples yet" : "no task",
  });
}

// --------------------------------------------------------------------------------- controls
export function updateMotionControls() {
  if (!may("tasks")) return; // the role's own title stays (controls.js)
  const t = M.task;
  const set = (sel, disabled, why = "") => {
    const b = $(sel);
    b.disabled = disabled;
    b.title = disabled ? why : "";
  };
  set("#task-plan", M.busy || !M.path, "load a path first");
  set("#task-from-model", M.busy || !Object.keys(M.targets).length, "no targets: the simulated patient's plan is not there");
  // Start stays pressable outside active: the service's refusal (409, with its reason) is shown.
  set("#task-start", M.busy || !t || !["planned", "paused"].includes(t.state), "plan a task first (or it is running or over)");
  set("#task-pause", M.busy || !t || t.state !== "running", "only a running task pauses");
  set("#task-abort", M.busy || !t || FINAL.has(t.state), "no task to abort");
  $("#task-start").textContent = t && t.state === "paused" ? "Resume" : "Start";
}

// ------------------------------------------------------------------------------------ wiring
// On opening the tab: the newest task (if one runs, or none is shown yet) and the simulated
// patient's targets (for a path on the model).
export async function refreshMotion() {
  drawErrorPlot();
  try {
    const { tasks } = await api("/tasks");
    const running = tasks.find((t) => t.state === "running" || t.state === "paused");
    const pick = running || (M.task ? tasks.find((t) => t.id === M.task.id) : tasks[0]);
    if (pick) {
      const task = await api(`/tasks/${pick.id}`);
      // An event may have shown another task while these answers were on their way.
      if (!M.task || M.task.id === task.id || displaces(M.task, task)) showTask(task);
    }
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 404)) notify(`tasks: ${e.message}`);
  }
  try {
    const plan = await api("/sim/patient");
    M.targets = plan.targets || {};
  } catch (e) {
    M.targets = {}; // 404: not a simulation
    if (!(e instanceof ApiError && e.status === 404)) notify(`simulation: ${e.message}`);
  }
  const sel = $("#task-target");
  const names = Object.keys(M.targets);
  if (sel.options.length !== names.length || names.some((n, i) => sel.options[i].value !== n)) {
    sel.replaceChildren(...(names.length ? names : [""]).map((n) => {
      const o = document.createElement("option");
      o.value = n;
      o.textContent = n || "— no targets —";
      return o;
    }));
  }
  drawErrorPlot();
  updateMotionControls();
}

export function wireMotion() {
  $("#task-file").onchange = onPathFile;
  $("#task-from-model").onclick = onFromModel;
  $("#task-plan").onclick = plan;
  $("#task-start").onclick = () => command("start");
  $("#task-pause").onclick = () => command("pause");
  $("#task-abort").onclick = () => command("abort");
  updateMotionControls();
}
