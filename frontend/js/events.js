// The event stream (WS /api/v1/events): connects with the token, reconnects with back-off, feeds
// the live-data watchdog (S.lastEvent) and hands each event to the view it concerns.
import { loadAuditSoon } from "./audit.js";
import { refreshMode, refreshModeSoon, showMode, showTool } from "./banner.js";
import { refreshPoses, refreshPosesSoon, showCaptureState } from "./capture.js";
import { $, notify } from "./dom.js";
import { onTaskEvent } from "./motion.js";
import { refreshInForce as refreshRegistrationInForce } from "./registration.js";
import { drawConvergence, loadResult, startSolveView } from "./solve.js";
import { S } from "./state.js";
import { onTeleopRefused, showTeleop } from "./teleop.js";
import { reloadViewerFrames, ticket } from "./viewer.js";

// A single-use ticket per connection (POST /tickets): the token never sits in the URL, where any
// proxy's access log would keep it.
export async function connectEvents() {
  let t;
  try {
    t = await ticket("events");
  } catch (e) {
    if (e.status === 401) { notify("The service refused the token: sign in again."); return; }
    setTimeout(connectEvents, S.wsBackoff); // the service is unreachable: try again
    S.wsBackoff = Math.min(S.wsBackoff * 2, 5000);
    return;
  }
  const proto = location.protocol === "https:" ? "wss://" : "ws://";
  const ws = new WebSocket(`${proto}${location.host}/api/v1/events?ticket=${encodeURIComponent(t)}`);
  S.ws = ws;
  ws.onopen = () => { S.wsBackoff = 500; };
  ws.onmessage = (e) => {
    S.lastEvent = Date.now();
    onEvent(JSON.parse(e.data));
  };
  ws.onclose = (e) => {
    if (S.ws !== ws) return;
    // 4401 too: a refused ticket (late, or used); the next ticket's request tells a revoked token.
    setTimeout(connectEvents, S.wsBackoff); // reconnect: the banner shows NO LIVE DATA meanwhile
    S.wsBackoff = Math.min(S.wsBackoff * 2, 5000);
  };
}

function onEvent(ev) {
  switch (ev.type) {
    case "hello":
      showMode(ev.mode);
      if (S.helloSeen) { refreshPosesSoon(); loadResult(); reloadViewerFrames(); } // missed while disconnected
      S.helloSeen = true;
      break;
    case "mode":
      // The banner changes at once from the event itself; alarms and allowed targets follow.
      if (S.mode) showMode({ ...S.mode, mode: ev.mode, reason: ev.reason, since: new Date(ev.time * 1000).toISOString() });
      refreshModeSoon();
      break;
    case "audit":
      // Alarms and 'allowed' follow the supervisor's events; a transition has its own mode event.
      if (ev.entry.from === ev.entry.to) refreshModeSoon();
      if (S.tab === "audit") loadAuditSoon();
      break;
    case "tool": showTool(ev); break;
    case "registration": // accepted or rejected here or by another tool: the in-force line follows
      if (ev.change !== "created") refreshRegistrationInForce();
      break;
    case "capture":
      if (ev.session === S.session) showCaptureState(ev);
      break;
    case "pose": // our own captures refresh when their reply comes (captureAll counts on it)
      if (ev.session === S.session && !S.capturing) refreshPosesSoon();
      break;
    case "solve":
      if (ev.session !== S.session) break;
      if (ev.state === "started") startSolveView(ev.method);
      else if (ev.state === "iteration") { S.convergence.push(ev); drawConvergence(); }
      else if (ev.state === "finished" && !S.solving && ev.result_id !== S.result?.result_id) {
        loadResult({ known: true }).then(refreshPoses); // another client's solve
      }
      else if (ev.state === "failed") { $("#solve-status").textContent = `failed: ${ev.reason}`; }
      break;
    case "task": onTaskEvent(ev); break;
    case "teleop": showTeleop(ev); break;
    case "teleop_refused": onTeleopRefused(ev); break;
    case "dropped": refreshMode(); refreshPosesSoon(); break;
    default: break;
  }
}
