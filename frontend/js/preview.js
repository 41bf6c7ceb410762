// Step 1, attach and check the camera: the stereo thumbnail with the front end's detection drawn,
// polled while the calibration tab shows and nothing moves the robot, and whether the board is seen.
import { api } from "./api.js";
import { updateStepper } from "./controls.js";
import { $, sleep } from "./dom.js";
import { S } from "./state.js";

export async function previewLoop() {
  // The thumbnail is for checking the camera before capturing: it pauses while the robot moves
  // through captures (each capture grabs and measures its own pair) and slows once the board is seen.
  for (;;) {
    const visible = S.tab === "calibration" && document.visibilityState === "visible" && S.me;
    const busy = S.capturing || S.autoRun || S.solving;
    if (visible && !busy) await refreshPreview();
    const seen = S.board && S.board.left === "ok" && S.board.right === "ok";
    await sleep(visible && !busy && !seen ? 800 : 2000);
  }
}

async function refreshPreview() {
  $("#preview-spinner").classList.toggle("hidden", !!$("#preview").src);
  try {
    const r = await api("/camera/preview?width=480", { raw: true });
    const blob = await r.blob();
    const img = $("#preview");
    const old = img.src;
    img.src = URL.createObjectURL(blob);
    if (old) URL.revokeObjectURL(old);
    const parse = (h) => (h || "missing").split(";")[0];
    S.board = { left: parse(r.headers.get("X-Board-Left")), right: parse(r.headers.get("X-Board-Right")) };
    const ok = S.board.left === "ok" && S.board.right === "ok";
    // Which board the camera looks for (a chessboard, or a ChArUco board measured by corner ids).
    $("#board-type").textContent = r.headers.get("X-Board-Type") || "—";
    const st = $("#board-status");
    st.textContent = ok
      ? "The board is seen in both images: ready to capture."
      : `Board not seen — left: ${r.headers.get("X-Board-Left")}; right: ${r.headers.get("X-Board-Right")}`;
    st.className = ok ? "" : "error";
  } catch (e) {
    S.board = null;
    $("#board-status").textContent = `camera: ${e.message}`;
    $("#board-status").className = "error";
  }
  $("#preview-spinner").classList.add("hidden");
  updateStepper();
}
