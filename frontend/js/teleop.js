// The teleoperation panel (contract §10, tele-surgical mode): an on-screen hold-to-move deadman pad
// (pointer down on it = operator present; released, left, the window blurred or the page hidden =
// not), a clutch, the scale (PUT /teleop/scale, only while clutched), the keyboard (Space is the
// deadman; W/S, D/A, E/Q move ±x, ±y, ±z) and the browser's Gamepad API (its first button the
// deadman, its sticks the velocity). While the deadman is held (or the clutch is in) the hand's
// motion since the last message goes out at ≥ 50 Hz as {"type": "teleop", seq, delta_mm, deadman,
// clutch} on the event stream's WebSocket (POST /teleop when it is not open). The status (engaged,
// hold reason, commanded position, nearest region, the constraint when it acts) comes from the
// "teleop" events and the answers; every refusal is shown.
import { api, ApiError } from "./api.js";
import { $, fmtMm, setClass, setText } from "./dom.js";
import { S, may } from "./state.js";

const SEND_INTERVAL_MS = 12; // ~80 Hz idle: still ≥ 50 Hz when a loaded machine makes the timer late (15 ms gave 47 Hz)
const MAX_DELTA_MM = 50; // per message and axis (the service refuses more)
const PAD_MM_PER_PX = 0.05; // hand mm per pixel dragged on the pad
const STICK_DEAD_ZONE = 0.15; // a gamepad stick at rest reads a few per cent
// Keys as hand velocity directions (camera frame: x right, y down, z away from the camera).
const KEY_AXES = { KeyW: [1, 0, 0], KeyS: [-1, 0, 0], KeyD: [0, 1, 0], KeyA: [0, -1, 0], KeyE: [0, 0, 1], KeyQ: [0, 0, -1] };

const T = {
  pointerHeld: false, // the on-screen pad is pressed
  spaceHeld: false,
  keys: new Set(), // movement keys down
  padLast: null, // the pointer's last position on the pad [x, y] px
  pending: [0, 0, 0], // hand motion not yet sent, mm
  clutch: false,
  seq: 0,
  sent: [], // performance.now() of the messages sent in the last second
  lastSent: { deadman: false, clutch: false }, // what the service last heard
  lastTick: 0,
  gamepad: null, // the id of the gamepad in use, or null
  inFlight: false, // a POST /teleop (the fallback) is waiting for its answer
  status: null, // GET /teleop body, latest
  scaleEdited: false, // the scale field holds the operator's value, not yet set
};
export const teleopState = T;

// The deadman as the operator holds it now. Never true while the page is hidden or the motion tab
// is not shown (a pad out of sight cannot be held on purpose).
function deadmanHeld(gamepadDeadman) {
  if (document.visibilityState !== "visible" || S.tab !== "motion" || !may("takeover")) return false;
  return T.pointerHeld || T.spaceHeld || gamepadDeadman;
}

function releaseAll() {
  T.pointerHeld = false;
  T.spaceHeld = false;
  T.keys.clear();
  T.padLast = null;
  T.pending = [0, 0, 0];
  setClass($("#deadman"), "deadman");
}

function readGamepad() {
  const pads = navigator.getGamepads ? [...navigator.getGamepads()].filter((g) => g && g.connected) : [];
  const gp = pads[0] || null;
  const id = gp ? gp.id : null;
  if (id !== T.gamepad) {
    T.gamepad = id;
    setText($("#teleop-gamepad"), id ? `gamepad: ${id.slice(0, 40)} (button 0 = deadman)` : "no gamepad");
  }
  if (!gp) return { deadman: false, v: [0, 0, 0] };
  const axis = (k) => {
    const a = gp.axes[k] ?? 0;
    return Math.abs(a) < STICK_DEAD_ZONE ? 0 : a;
  };
  // Left stick x/y -> x/y, right stick y -> z (the standard mapping's axes 0, 1, 3).
  return { deadman: !!(gp.buttons[0] && gp.buttons[0].pressed), v: [axis(0), axis(1), axis(3)] };
}

function tick() {
  const now = performance.now();
  const dt = Math.min(0.1, (now - (T.lastTick || now)) / 1000); // s; a stalled page does not jump
  T.lastTick = now;
  const pad = readGamepad();
  const deadman = deadmanHeld(pad.deadman);
  if (!deadman) {
    T.pending = [0, 0, 0]; // motion without the deadman is not remembered for later
  } else {
    const speed = Math.max(0, Number($("#teleop-hand-speed").value) || 0); // hand mm/s at full key or stick
    const v = [0, 0, 0];
    for (const code of T.keys) KEY_AXES[code].forEach((a, i) => { v[i] += a; });
    pad.v.forEach((a, i) => { v[i] += a; });
    v.forEach((a, i) => { T.pending[i] += Math.max(-1, Math.min(1, a)) * speed * dt; });
  }
  const tele = S.mode && S.mode.mode === "tele_surgical";
  const changed = deadman !== T.lastSent.deadman || T.clutch !== T.lastSent.clutch;
  if (!tele) {
    if (deadman) showRefused(`not in tele-surgical mode (${S.mode ? S.mode.mode : "?"}): take over first`, { local: true });
    T.lastSent = { deadman: false, clutch: T.clutch }; // the service holds outside tele-surgical anyway
  } else if (deadman || T.clutch || changed) {
    send(deadman);
  }
  T.sent = T.sent.filter((t) => now - t < 1000);
  const rate = T.sent.length;
  setText($("#teleop-sent"), `${T.seq} messages · ${rate} Hz now${S.ws && S.ws.readyState === WebSocket.OPEN ? " (WebSocket)" : " (POST)"}`);
}

function send(deadman) {
  const delta = T.pending.map((v) => Math.max(-MAX_DELTA_MM, Math.min(MAX_DELTA_MM, v)));
  const msg = { seq: T.seq + 1, delta_mm: delta, deadman, clutch: T.clutch };
  const ws = S.ws;
  if (ws && ws.readyState === WebSocket.OPEN) {
    ws.send(JSON.stringify({ type: "teleop", ...msg }));
  } else {
    if (T.inFlight) return; // the motion waits in pending for the next message
    T.inFlight = true;
    api("/teleop", { method: "POST", body: msg })
      .then(showTeleop)
      .catch((e) => showRefused(e instanceof ApiError ? `${e.message} (HTTP ${e.status})` : e.message, { seq: msg.seq }))
      .finally(() => { T.inFlight = false; });
  }
  T.seq = msg.seq;
  T.pending = T.pending.map((v, i) => v - delta[i]); // a clamped remainder goes with the next
  T.lastSent = { deadman, clutch: T.clutch };
  T.sent.push(performance.now());
}

// A refusal: from the service ("teleop_refused" event, a 409 answer) or the page's own (not in
// tele-surgical mode). Shown until an accepted status engages again.
export function showRefused(reason, { seq = null, local = false } = {}) {
  const when = new Date().toLocaleTimeString();
  setText($("#teleop-refused"), `${local ? "" : "refused"}${seq != null ? ` (message ${seq})` : ""}${local ? "" : ": "}${reason} · ${when}`);
}

export function onTeleopRefused(ev) {
  showRefused(ev.reason, { seq: ev.seq });
}

// GET /teleop's body (a "teleop" event, or an answer).
export function showTeleop(st) {
  T.status = st;
  const engaged = $("#teleop-engaged");
  setText(engaged, `${st.engaged ? "ENGAGED" : "not engaged"} · deadman ${st.deadman ? "held" : "released"} · ` +
    `clutch ${st.clutch ? "in" : "out"} · scale ${st.scale} · mode ${st.mode}`);
  setClass(engaged, st.engaged ? "good" : "");
  const hold = $("#teleop-hold");
  setText(hold, st.hold_reason || "—");
  setClass(hold, st.hold_reason ? "held" : "");
  setText($("#teleop-commanded"), st.commanded_mm ? st.commanded_mm.map((v) => v.toFixed(2)).join(", ") : "—");
  setText($("#teleop-nearest"), st.nearest_region == null ? "no forbidden regions"
    : `${st.nearest_region}: ${st.distance_mm == null ? "distance unknown" : fmtMm(st.distance_mm, 1) + " mm"}`);
  const c = st.constraint;
  const cons = $("#teleop-constraint");
  const limited = st.limited && st.limited.length ? ` · limited: ${st.limited.join(", ")}` : "";
  setText(cons, !c ? "—" : `${c.status}${c.active && c.active.length ? ` by ${c.active.join(", ")}` : ""}${limited} · ` +
    `tool power ${c.power_enabled ? "on" : "OFF"}`);
  setClass(cons, !c ? "" : c.status === "held" || !c.power_enabled ? "held" : c.status === "constrained" ? "constrained" : "");
  if (st.engaged) setText($("#teleop-refused"), "");
  const scale = $("#teleop-scale");
  // The field follows the service's scale unless the operator has typed one not yet set.
  if (!T.scaleEdited && Number(scale.value) !== st.scale) scale.value = String(st.scale);
}

async function setScale() {
  const scale = Number($("#teleop-scale").value);
  try {
    const st = await api("/teleop/scale", { method: "PUT", body: { scale } });
    T.scaleEdited = false;
    showTeleop(st);
  } catch (e) {
    showRefused(e instanceof ApiError ? `scale ${scale}: ${e.message} (HTTP ${e.status})` : e.message);
  }
}

function setClutch(on) {
  T.clutch = on;
  $("#clutch").setAttribute("aria-pressed", on ? "true" : "false");
  $("#clutch").textContent = on ? "Clutch in (press to release)" : "Clutch";
}

export async function refreshTeleop() {
  try {
    showTeleop(await api("/teleop"));
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 404)) showRefused(`GET /teleop: ${e.message}`, { local: true });
  }
}

const typing = (e) => e.target instanceof HTMLElement && e.target.matches("input, select, textarea");

export function wireTeleop() {
  const pad = $("#deadman");
  pad.addEventListener("pointerdown", (e) => {
    if (e.button !== 0 || pad.disabled) return;
    e.preventDefault();
    pad.focus(); // the keys move while it is held: they must not go to a field typed in before
    T.pointerHeld = true;
    T.padLast = [e.clientX, e.clientY];
    setClass(pad, "deadman held");
  });
  pad.addEventListener("pointermove", (e) => { // dragging on the held pad moves x/y (screen right, down)
    if (!T.pointerHeld || !T.padLast) return;
    T.pending[0] += (e.clientX - T.padLast[0]) * PAD_MM_PER_PX;
    T.pending[1] += (e.clientY - T.padLast[1]) * PAD_MM_PER_PX;
    T.padLast = [e.clientX, e.clientY];
  });
  const up = () => {
    T.pointerHeld = false;
    T.padLast = null;
    if (!T.spaceHeld) setClass(pad, "deadman");
  };
  for (const ev of ["pointerup", "pointercancel", "pointerleave", "lostpointercapture"]) pad.addEventListener(ev, up);
  pad.addEventListener("contextmenu", (e) => e.preventDefault()); // a long touch is a hold, not a menu
  document.addEventListener("keydown", (e) => {
    if (S.tab !== "motion" || typing(e) || !may("takeover")) return;
    if (e.code === "Space") {
      e.preventDefault(); // not a click on the focused button, nor a page scroll
      T.spaceHeld = true;
      setClass(pad, "deadman held");
    } else if (KEY_AXES[e.code]) {
      T.keys.add(e.code);
    }
  });
  document.addEventListener("keyup", (e) => {
    if (e.code === "Space") {
      if (S.tab === "motion" && !typing(e)) e.preventDefault(); // a focused button is not clicked by it
      T.spaceHeld = false;
      if (!T.pointerHeld) setClass(pad, "deadman");
    }
    T.keys.delete(e.code);
  });
  window.addEventListener("blur", releaseAll);
  document.addEventListener("visibilitychange", () => { if (document.visibilityState !== "visible") releaseAll(); });
  $("#clutch").onclick = () => setClutch(!T.clutch);
  $("#teleop-set-scale").onclick = setScale;
  $("#teleop-scale").addEventListener("input", () => { T.scaleEdited = true; });
  setInterval(tick, SEND_INTERVAL_MS);
}
