// Step 4, review: the identified parameters as the seed's Table 1 (nominal, identified, one
// sigma), the per-pose errors before and after as its Fig. 6, and the checks before activation.
import { barChart } from "./charts.js";
import { $, $$ } from "./dom.js";
import { S } from "./state.js";

export function renderReview() {
  const r = S.result;
  const tbody = $("#param-table tbody");
  if (!r) {
    tbody.innerHTML = `<tr><td colspan="7" class="muted">solve to see the identified parameters</td></tr>`;
    barChart($("#position-plot"), [], []);
    barChart($("#orientation-plot"), [], []);
    $("#checks tbody").replaceChildren();
    return;
  }
  const nominal = S.review && S.review.nominal_xi;
  const row = (label, values, cls = "") =>
    `<tr class="${cls}"><td>${label}</td>${values.map((v, i) =>
      `<td class="${cls}">${cls === "sigma" ? "± " : ""}${fmtParam(v, i)}</td>`).join("")}</tr>`;
  let html = "";
  for (const [name, key] of [["ξ₁ (T_a)", "xi_a"], ["ξ₂ (T_b)", "xi_b"]]) {
    if (nominal) html += row(`${name} nominal`, nominal[key]);
    html += row(`${name} identified`, r[key]);
    html += row("± one sigma", r.std[key], "sigma");
  }
  tbody.innerHTML = html;
  drawFig6();
  const checks = (S.review && S.review.checks) || [];
  $("#checks tbody").replaceChildren(
    ...checks.map((c) => {
      const tr = document.createElement("tr");
      const state = c.passed ? "pass" : c.blocking ? "fail" : "advice";
      const word = c.passed ? "PASS" : c.blocking ? "FAIL" : "ADVICE";
      const val = Array.isArray(c.value) ? (c.value.length ? c.value.join(", ") : "none")
        : typeof c.value === "number" ? c.value.toPrecision(4) : String(c.value);
      const lim = Array.isArray(c.limit) ? "none" : typeof c.limit === "number" ? `≤ ${c.limit}` : String(c.limit);
      tr.innerHTML = `<td>${c.check}${c.blocking ? "" : " (advice)"}</td><td>${val}</td><td>${lim}</td><td class="${state}">${word}</td>`;
      return tr;
    }),
  );
}

// Table 1's numbers: mm to the micrometre, rad to 1e-4; a one-sigma below that in two digits.
function fmtParam(v, i) {
  if (v == null || !Number.isFinite(v)) return "—";
  const digits = i < 3 ? 3 : 4;
  if (v !== 0 && Math.abs(v) < 0.5 * 10 ** -digits) return v.toExponential(1);
  return v.toFixed(digits);
}

function drawFig6() {
  const r = S.result;
  if (!r) return;
  const key = $("input[name=poserr]:checked").value;
  const idx = r.pose_indices || r.residuals.after.map((_, i) => i);
  const before = r.residuals.before.map((e) => e[key]);
  const after = r.residuals.after.map((e) => e[key]);
  const src = r.residuals.before_source;
  const label = key === "position_mm" ? "position error, Eq. (11) (mm, log)" : "distance |t_c − t_m| (mm, log)";
  barChart($("#position-plot"), idx, [
    { name: `before (${src})`, color: "#b9bec7", values: before },
    { name: "after", color: "#2f5d9a", values: after },
  ], { logY: true, xLabel: "pose", yLabel: label });
  barChart($("#orientation-plot"), idx, [
    { name: `before (${src})`, color: "#b9bec7", values: r.residuals.before.map((e) => e.orientation_rad) },
    { name: "after", color: "#6b4aa0", values: r.residuals.after.map((e) => e.orientation_rad) },
  ], { logY: true, xLabel: "pose", yLabel: "orientation error, Eq. (12) (rad, log)" });
}

export function wireReview() {
  for (const r of $$("input[name=poserr]")) r.onchange = drawFig6;
}
