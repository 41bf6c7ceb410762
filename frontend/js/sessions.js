// Calibration sessions: the list (newest first), opening one (its poses, result and next pose),
// a new one, and exporting its measurement and result files.
import { api } from "./api.js";
import { refreshNextPose, refreshPoses } from "./capture.js";
import { updateControls } from "./controls.js";
import { $, download, guarded } from "./dom.js";
import { loadResult } from "./solve.js";
import { S } from "./state.js";

export async function loadSessions(select = null) {
  S.sessions = (await guarded("sessions", () => api("/calibrations"))) || [];
  const sel = $("#session-select");
  const sorted = [...S.sessions].reverse(); // newest first
  sel.replaceChildren(
    ...sorted.map((s) => {
      const o = document.createElement("option");
      o.value = s.id;
      o.textContent = `${new Date(s.created_at).toLocaleString()} · ${s.pose_count} poses · ${s.created_by} · ${s.id.slice(0, 8)}`;
      return o;
    }),
  );
  if (!sorted.length) {
    const o = document.createElement("option");
    o.textContent = "no sessions yet: start one";
    o.value = "";
    sel.replaceChildren(o);
  }
  const want = select || (S.session && S.sessions.some((s) => s.id === S.session) ? S.session : sorted[0]?.id);
  if (want) {
    sel.value = want;
    await openSession(want);
  } else {
    S.session = null;
    updateControls();
  }
}

async function openSession(sid) {
  S.session = sid;
  S.sessionInfo = null;
  S.result = null;
  S.review = null;
  S.convergence = [];
  S.selectedPose = null;
  const info = await guarded("session", () => api(`/calibrations/${sid}`));
  // Another session opened meanwhile (the page opens the newest, the user picks another): a late
  // answer for this one must not overwrite that one's info, poses or result.
  if (sid !== S.session) return;
  S.sessionInfo = info;
  await refreshPoses();
  if (sid !== S.session) return;
  await loadResult();
  if (sid !== S.session) return;
  refreshNextPose();
}

async function newSession() {
  const s = await guarded("new session", () => api("/calibrations", { method: "POST" }));
  if (s) await loadSessions(s.id);
}

export function wireSessions() {
  $("#session-select").onchange = (e) => e.target.value && openSession(e.target.value);
  $("#new-session").onclick = newSession;
  $("#export-measurements").onclick = async () => {
    const m = await guarded("export", () => api(`/calibrations/${S.session}/measurements`));
    if (m) download(`measurements-${S.session.slice(0, 8)}.json`, m);
  };
  $("#export-result").onclick = () => S.result && download(`result-${S.result.result_id}.json`, S.result);
}
