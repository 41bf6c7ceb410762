// The page's shared state: one object, S, that every feature module reads and writes (who is
// signed in, the mode, the open session and its poses, result and review, what runs now), and the
// role checks on it. No DOM, no requests.

export const S = {
  token: sessionStorage.getItem("token"),
  me: null, roles: {}, mode: null, ws: null, lastEvent: 0, wsBackoff: 500, helloSeen: false,
  sessions: [], session: null, sessionInfo: null, poses: [], inspection: null,
  result: null, review: null, inForce: null, convergence: [], solving: false,
  capturing: false, autoRun: false, board: null, viewerPort: null, viewerPath: null, selectedPose: null, tab: "calibration",
};

export const may = (action) => !!S.me && S.me.may.includes(action);
export const whoMay = (action) => (S.roles[action] || []).join(" or ");
