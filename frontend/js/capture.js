// Step 2, capture: the session's poses with their corner residuals (exclude, show in 3D), the
// observability meter, progress k of N and the capture's state from its events, the suggested next
// pose, and Capture next / Capture all / Stop (a run stays in the session it started in).
import { api } from "./api.js";
import { updateControls, updateStepper } from "./controls.js";
import { $, debounce, fmtMm, guarded, notify } from "./dom.js";
import { renderInspection, selectPose } from "./inspection.js";
import { S, may } from "./state.js";

export async function refreshPoses() {
  if (!S.session) return;
  const sid = S.session;
  // Two requests; the inspection's one estimate serves residuals, observability and the tool tip
  // (each estimate may be a quick solve: the service shares its CPU with the robot's tracking).
  const [poses, insp] = await Promise.all([
    guarded("poses", () => api(`/calibrations/${sid}/poses?full=false`)),
    guarded("inspection", () => api(`/calibrations/${sid}/inspection`)),
  ]);
  if (sid !== S.session) return;
  S.poses = poses || [];
  S.inspection = insp || null;
  renderPoses();
  renderObservability(insp ? insp.observability : null);
  renderCaptureProgress();
  if (S.tab === "inspection") renderInspection();
  updateControls();
}
export const refreshPosesSoon = debounce(refreshPoses, 200); // a burst of pose events: one refresh

function renderPoses() {
  const byIndex = new Map(((S.inspection && S.inspection.poses) || []).map((p) => [p.index, p]));
  const worst = S.inspection && S.inspection.statistics ? S.inspection.statistics.worst_pose : null;
  const tbody = $("#pose-table tbody");
  tbody.replaceChildren(
    ...S.poses.map((p) => {
      const r = byIndex.get(p.index) || {};
      const tr = document.createElement("tr");
      tr.dataset.index = p.index;
      tr.classList.toggle("excluded", p.excluded);
      tr.classList.toggle("worst", p.index === worst);
      tr.innerHTML = `<td>${p.index}</td><td>${p.source}</td><td class="rms">${fmtMm(r.rms_mm)}</td><td>${fmtMm(r.max_mm)}</td>
        <td><input type="checkbox" class="exclude" ${p.excluded ? "checked" : ""} ${may("calibrate") ? "" : "disabled"}
          aria-label="exclude pose ${p.index}"></td><td><button class="show3d">show</button></td>`;
      tr.querySelector(".exclude").onchange = (e) => setExcluded(p.index, e.target.checked);
      tr.querySelector(".show3d").onclick = () => selectPose(p.index);
      return tr;
    }),
  );
  $("#residual-source").textContent = S.inspection && S.inspection.source
    ? `Residuals of each pose's corners against ${S.inspection.source}.`
    : "";
  const info = S.sessionInfo;
  $("#session-info").textContent = info
    ? `Session ${info.id} · created ${new Date(info.created_at).toLocaleString()} by ${info.created_by} · ` +
      `${S.poses.length} poses (${S.poses.filter((p) => p.excluded).length} excluded)`
    : "";
}

async function setExcluded(index, excluded) {
  await guarded(`pose ${index}`, () =>
    api(`/calibrations/${S.session}/poses/${index}`, { method: "PATCH", body: { excluded } }));
  await refreshPoses();
}

function renderObservability(obs) {
  const bar = $("#obs-bar");
  const text = $("#obs-text");
  if (!obs || obs.poses === 0) {
    bar.style.left = "100%";
    text.textContent = "no poses yet";
    return;
  }
  const c = obs.condition_number;
  if (c == null) {
    bar.style.left = "100%";
    text.textContent = `${obs.poses} poses: the parameters are not determined yet (more varied poses needed)`;
    return;
  }
  const frac = Math.min(Math.max(Math.log10(c) / 3, 0), 1); // 1 … 1000 on a log scale
  bar.style.left = `calc(${(100 * frac).toFixed(1)}% - 2px)`;
  const word = c < 30 ? "well determined" : c < 100 ? "fair" : "poorly determined";
  text.textContent = `condition number ${c.toFixed(1)} with ${obs.poses} poses (${word})`;
}

function renderCaptureProgress() {
  const target = Number($("#target").value) || 30;
  const n = S.poses.length;
  $("#capture-count").textContent = `${n} of ${target}`;
  $("#capture-bar").style.width = `${Math.min(100, (100 * n) / target)}%`;
}

export function showCaptureState(ev) {
  const st = $("#capture-state");
  if (ev.state === "moving") {
    st.textContent = ev.resumed ? "tracking is fresh again: moving on to the pose…" : "moving to the suggested pose…";
    $("#next-pose").textContent = poseText(ev.q_serial, ev.q_parallel);
  } else if (ev.state === "held") st.textContent = `held: ${ev.reason} (the capture goes on by itself)`;
  else if (ev.state === "measuring") st.textContent = "measuring the stereo pair…";
  else if (ev.state === "stored") st.textContent = `pose ${ev.index} stored`;
}

function poseText(q, p, extra = "") {
  const deg = q.map((v) => ((v * 180) / Math.PI).toFixed(1));
  return `serial  q = [${deg.join(", ")}] deg\ntriglide p = [${p.map((v) => v.toFixed(1)).join(", ")}] mm${extra}`;
}

export async function refreshNextPose() {
  if (!S.session || S.autoRun) return;
  const sid = S.session;
  $("#next-pose").textContent = "planning…";
  try {
    const n = await api(`/calibrations/${sid}/next-pose`);
    if (sid !== S.session) return;
    const cond = (v) => (v == null ? "undetermined" : v.toFixed(1));
    $("#next-pose").textContent = poseText(n.q_serial, n.q_parallel,
      `\ninformation gain ${n.information_gain.toFixed(2)} · condition ${cond(n.condition_number)} → ` +
      `${cond(n.condition_number_after)}\n(best of ${n.candidates} reachable candidates)`);
  } catch (e) {
    $("#next-pose").textContent = `no suggestion: ${e.message}`;
  }
}

async function captureOne(sid = S.session) {
  S.capturing = true;
  updateControls();
  $("#capture-state").textContent = "planning the next pose…";
  try {
    const out = await api(`/calibrations/${sid}/capture`, { method: "POST" });
    const m = out.measurement || {};
    $("#capture-state").textContent =
      `pose ${out.index} stored · reprojection RMS ${fmtMm(m.reprojection_rms_px, 2)} px · ` +
      `epipolar RMS ${fmtMm(m.epipolar_rms_px, 2)} px`;
    await refreshPoses();
    return true;
  } catch (e) {
    $("#capture-state").textContent = `capture refused: ${e.message}`;
    notify(`Capture: ${e.message}`);
    return false;
  } finally {
    S.capturing = false;
    updateControls();
  }
}

async function captureAll() {
  S.autoRun = true;
  updateControls();
  const sid = S.session; // the run captures into this session only
  try {
    while (S.autoRun && S.session === sid && S.poses.length < (Number($("#target").value) || 30)) {
      if (!(await captureOne(sid))) break;
    }
  } finally {
    S.autoRun = false;
    updateControls();
    refreshNextPose();
  }
}

export function wireCapture() {
  $("#capture-one").onclick = async () => { await captureOne(); refreshNextPose(); };
  $("#capture-all").onclick = captureAll;
  $("#capture-stop").onclick = () => { S.autoRun = false; updateControls(); };
  $("#target").oninput = () => { renderCaptureProgress(); updateStepper(); };
}
