// Registration inspection: residual statistics of the used poses, the predicted tool-tip error
// (refreshed every 2 s while its tab shows), and the pose selection the 3D scene shows.
import { api } from "./api.js";
import { $, $$, fmtMm, guarded, notify, setHTML, setText } from "./dom.js";
import { S } from "./state.js";

// Rendered on every 2 s poll: each table is written only when its markup changes (rows replaced
// under the pointer every 2 s would also swallow clicks on a slow machine).
export function renderInspection() {
  const insp = S.inspection;
  setText($("#inspect-source"), insp && insp.source
    ? `Corner residuals against ${insp.source}.` : "No poses in this session.");
  const kv = (rows) => rows.map(([k, v]) => `<tr><td>${k}</td><td>${v}</td></tr>`).join("");
  const st = insp && insp.statistics;
  setHTML($("#inspect-stats tbody"), st
    ? kv([
      ["poses used / corners", `${st.poses} / ${st.corners}`],
      ["corner residual RMS", `${fmtMm(st.rms_mm)} mm`],
      ["median · 95th percentile", `${fmtMm(st.median_mm)} · ${fmtMm(st.p95_mm)} mm`],
      ["largest", `${fmtMm(st.max_mm)} mm`],
      ["worst pose", `#${st.worst_pose}`],
    ])
    : kv([["statistics", "—"]]));
  const tip = insp && insp.tool_tip;
  setHTML($("#tool-error tbody"), tip
    ? kv([
      ["one sigma x, y, z", `${tip.sigma_mm.map((v) => v.toFixed(3)).join(", ")} mm`],
      ["RMS", `${tip.rms_mm.toFixed(3)} mm`],
      ["95 % bound", `${tip.bound95_mm.toFixed(3)} mm`],
      ["from", `result ${tip.result_id}, at the current joints`],
    ])
    : kv([["tool tip", "solve the session to predict it"]]));
  const worst = st ? st.worst_pose : null;
  setHTML($("#inspect-poses tbody"), ((insp && insp.poses) || []).map((p) => {
    const cls = [p.excluded && "excluded", p.index === worst && "worst", p.index === S.selectedPose && "selected"];
    return `<tr data-index="${p.index}" class="${cls.filter(Boolean).join(" ")}">` +
      `<td>${p.index}${p.excluded ? " (excluded)" : ""}</td><td class="rms">${fmtMm(p.rms_mm)}</td><td>${fmtMm(p.max_mm)}</td>
        <td>${p.index === S.selectedPose ? "shown in 3D" : ""}</td></tr>`;
  }).join(""));
}

export async function selectPose(index) {
  if (S.viewerPort == null) {
    notify("The service runs without a 3D viewer (--viewer-port 0).");
    return;
  }
  const out = await guarded(`pose ${index}`, () =>
    api("/viewer/selection", { method: "PUT", body: { session: S.session, index } }));
  if (!out) return;
  S.selectedPose = index;
  notify(`3D scene: ${out.selection} · corner residual RMS ${out.rms_mm.toFixed(3)} mm, max ${out.max_mm.toFixed(3)} mm`, "info");
  for (const tr of $$("#pose-table tbody tr, #inspect-poses tbody tr")) tr.classList.toggle("selected", Number(tr.dataset.index) === index);
  if (S.tab === "inspection") renderInspection();
}

// The tool-tip error depends on the joints: refreshed every 2 s while the tab is shown.
let toolErrorInFlight = false;
async function refreshToolError() {
  if (S.tab !== "inspection" || !S.session || toolErrorInFlight) return;
  const sid = S.session;
  toolErrorInFlight = true;
  try {
    const insp = await guarded("inspection", () => api(`/calibrations/${sid}/inspection`));
    if (insp && sid === S.session) {
      S.inspection = insp;
      renderInspection();
    }
  } finally {
    toolErrorInFlight = false;
  }
}

export function wireInspection() {
  $("#inspect-poses tbody").onclick = (e) => {
    const tr = e.target.closest("tr[data-index]");
    if (tr) selectPose(Number(tr.dataset.index));
  };
  setInterval(refreshToolError, 2000);
}
