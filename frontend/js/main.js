// The dashboard's entry point: sign-in (the token kept in this tab's sessionStorage), then the mode,
// the event stream, the sessions and the preview loop; each feature module wires its own controls.
import { refreshInForce, wireActivate } from "./activate.js";
import { api } from "./api.js";
import { showMode, wireBanner } from "./banner.js";
import { wireCapture } from "./capture.js";
import { $ } from "./dom.js";
import { connectEvents } from "./events.js";
import { wireInspection } from "./inspection.js";
import { wireMotion } from "./motion.js";
import { previewLoop } from "./preview.js";
import { wireRegistration } from "./registration.js";
import { wireReview } from "./review.js";
import { loadSessions, wireSessions } from "./sessions.js";
import { drawConvergence, wireSolve } from "./solve.js";
import { S } from "./state.js";
import { showTab, wireTabs } from "./tabs.js";
import { wireTeleop } from "./teleop.js";
import { wireViewerLink } from "./viewer.js";

async function signIn(token) {
  S.token = token.trim();
  $("#signin-error").textContent = "";
  try {
    S.me = await api("/me");
  } catch (e) {
    S.me = null;
    sessionStorage.removeItem("token");
    $("#signin-error").textContent =
      e.status === 401 ? "This token is not valid (unknown or revoked)." : `Sign-in failed: ${e.message}`;
    return;
  }
  sessionStorage.setItem("token", S.token);
  S.roles = await api("/roles");
  $("#signin-card").classList.add("hidden");
  $("#app").classList.remove("hidden");
  $("#who").textContent = `Signed in as ${S.me.role}${S.me.label ? " (" + S.me.label + ")" : ""}`;
  S.lastEvent = Date.now(); // live from now; the watchdog counts from here until the first event
  showMode(await api("/mode"));
  connectEvents();
  const v = await api("/viewer");
  S.viewerPort = v.port;
  S.viewerPath = v.port == null ? null : v.path || "/viewer/"; // the viewer, through this service
  await loadSessions();
  await refreshInForce();
  showTab(S.tab);
  previewLoop();
}

function signOut() {
  sessionStorage.removeItem("token");
  location.reload();
}

function wire() {
  $("#signin-form").onsubmit = (e) => { e.preventDefault(); signIn($("#token").value); };
  $("#signout").onclick = signOut;
  wireBanner();
  wireTabs();
  wireViewerLink();
  wireSessions();
  wireCapture();
  wireSolve();
  wireReview();
  wireActivate();
  wireInspection();
  wireRegistration();
  wireMotion();
  wireTeleop();
}

wire();
drawConvergence();
if (S.token) signIn(S.token);
