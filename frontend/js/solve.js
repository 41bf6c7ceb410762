// Step 3, solve: method and robust loss, the solve request, the convergence plot (filled from the
// solve's iteration events, redrawn from the result), and the session's result with its review.
import { ApiError, api } from "./api.js";
import { refreshPoses } from "./capture.js";
import { lineChart } from "./charts.js";
import { updateControls } from "./controls.js";
import { $, guarded, notify } from "./dom.js";
import { renderReview } from "./review.js";
import { S } from "./state.js";

export function startSolveView(method) {
  S.solving = true;
  S.review = null; // Activate waits for the new result's review
  S.convergence = [];
  $("#solve-spinner").classList.remove("hidden");
  $("#solve-status").textContent = `solving (${method})…`;
  drawConvergence();
  updateControls();
}

async function solve() {
  const body = { method: $("#method").value };
  if ($("#robust").value) body.robust = $("#robust").value;
  startSolveView(body.method);
  try {
    const result = await api(`/calibrations/${S.session}/solve`, { method: "POST", body });
    await showResult(result);
    await refreshPoses(); // the residuals are now against the new result
  } catch (e) {
    $("#solve-status").textContent = `solve refused: ${e.message}`;
    notify(`Solve: ${e.message}`);
  } finally {
    S.solving = false;
    $("#solve-spinner").classList.add("hidden");
    updateControls();
  }
}

export function drawConvergence() {
  const pts = S.convergence.map((s) => [s.iteration, s.cost]);
  lineChart($("#convergence-plot"), [{ name: "cost", color: "#2f5d9a", points: pts }], {
    logY: true, integerX: true, xLabel: "iteration", yLabel: "cost (log)", empty: "solve to see the convergence",
  });
}

export async function loadResult({ known = false } = {}) {
  if (!S.session) return;
  const sid = S.session;
  try {
    // The session says whether it has a result: no 404 to ask for one that does not exist.
    if (!known && !(S.sessionInfo && S.sessionInfo.latest_result_id != null)) throw new ApiError(404, "not solved");
    const result = await api(`/calibrations/${sid}/result`);
    if (sid === S.session) await showResult(result);
  } catch (e) {
    if (sid !== S.session) return; // another session is open now: this one's answer is stale
    if (e.status !== 404) notify(`result: ${e.message}`);
    S.result = null;
    S.review = null;
    drawConvergence();
    renderReview();
    $("#solve-status").textContent = "not solved yet";
    updateControls();
  }
}

async function showResult(result) {
  S.result = result;
  S.convergence = result.convergence || [];
  drawConvergence();
  $("#solve-status").textContent =
    `${result.method}: ${result.iterations} iterations, ${result.converged ? "converged" : "NOT converged"}, ` +
    `${(1000 * result.solve_seconds).toFixed(1)} ms · ${result.poses} poses, ${result.points} points · result ${result.result_id}`;
  S.review = await guarded("review", () => api(`/calibrations/${S.session}/review`));
  renderReview();
  updateControls();
}

export function wireSolve() {
  $("#solve").onclick = solve;
}
