// The registration step (contract §9): the bone model (a file, or the simulated patient's CT
// plan), the planned fiducials, targets and check points (point files or the plan), digitising
// them with the tracked pointer (in simulation the simulated pointer is first put on the planned
// point), the fit with its per-fiducial residuals (exclude one, re-fit), the predicted TRE, the
// check-point errors, and the explicit accept / reject. Each registration made or accepted is
// shown in the 3D scene (PUT /viewer/registration). Fiducials are marked from files or the plan,
// not by clicking in the 3D scene.
import { api, ApiError } from "./api.js";
import { $, $$, fmtMm, guarded, notify, setText } from "./dom.js";
import { S, may, whoMay } from "./state.js";
import { loadViewerFrame } from "./viewer.js";

// The step's own state (model, plan, what is digitised, the last fit); the page's shared S keeps
// only what other modules read.
const R = {
  simAvailable: false, // the service simulates (GET /sim/patient answers): the pointer is placed for us
  sim: null, // the simulated patient's plan, once loaded
  model: null, // the stored bone model (POST /models answer)
  mesh: null, // its {vertices, faces}, fetched for sampling surface points in simulation
  fiducials: [], // [{name, model: [x,y,z], measured: [x,y,z] | null, cov: 3×3 | null}]
  targets: {}, // name -> [x,y,z], model frame
  checks: [], // [{name, model, measured | null}]
  surface: [], // [[x,y,z]] camera frame
  result: null, // the registration shown in the tables
  excluded: new Set(), // fiducial indices ticked for the next fit
  inForce: null, // GET /registration, or null
  pointer: null, // GET /pointer
  busy: null, // what runs now (a label), or null
};
export const registrationState = R;

// ------------------------------------------------------------------------------ point files
// A point file (contract §9): {"points": [[x, y, z], ...], "names": [...]} (names optional), mm.
export function parsePointFile(text, where) {
  let obj;
  try {
    obj = JSON.parse(text);
  } catch (e) {
    throw new Error(`${where}: not JSON (${e.message})`);
  }
  if (!obj || typeof obj !== "object" || !Array.isArray(obj.points) || obj.points.length === 0) {
    throw new Error(`${where}: expected {"points": [[x, y, z], ...]} with at least one point`);
  }
  const points = obj.points.map((p, i) => {
    if (!Array.isArray(p) || p.length !== 3 || !p.every((v) => typeof v === "number" && Number.isFinite(v))) {
      throw new Error(`${where}: points[${i}] must be three finite numbers (mm)`);
    }
    return p;
  });
  let names = obj.names;
  if (names !== undefined && names !== null) {
    if (!Array.isArray(names) || names.length !== points.length || !names.every((s) => typeof s === "string")) {
      throw new Error(`${where}: names must be ${points.length} strings, one per point`);
    }
    if (new Set(names).size !== names.length) throw new Error(`${where}: names must be distinct`);
  } else names = null;
  return { points, names };
}

const xyz = (p, digits = 1) => (p ? p.map((v) => v.toFixed(digits)).join(", ") : "—");
const sigma = (cov) => (cov ? Math.sqrt((cov[0][0] + cov[1][1] + cov[2][2]) / 3).toFixed(3) : "—");
const apiPath = (url) => url.replace(/^\/api\/v1/, ""); // the service's URLs carry the prefix api() adds

function setPlan(fiducials, targets, checks) {
  if (fiducials) R.fiducials = fiducials.points.map((p, i) =>
    ({ name: fiducials.names ? fiducials.names[i] : `F${i + 1}`, model: p, measured: null, cov: null }));
  if (targets) R.targets = Object.fromEntries(targets.points.map((p, i) =>
    [targets.names ? targets.names[i] : `target_${i + 1}`, p]));
  if (checks) R.checks = checks.points.map((p, i) =>
    ({ name: checks.names ? checks.names[i] : `C${i + 1}`, model: p, measured: null }));
  if (fiducials) { R.result = null; R.excluded = new Set(); }
}

// ------------------------------------------------------------------------------- the model
async function uploadModel(filename, bytes) {
  const model = await api(`/models?filename=${encodeURIComponent(filename)}`, { method: "POST", bytes });
  R.model = model;
  R.mesh = null;
  R.surface = [];
  return model;
}

async function onModelFile(e) {
  const file = e.target.files[0];
  if (!file) return;
  await run("model", async () => {
    await uploadModel(file.name, await file.arrayBuffer());
    notify(`Model ${R.model.id} (${R.model.name}) stored: ${R.model.n_faces} faces.`, "info");
  });
  e.target.value = "";
}

async function loadSimPatient() {
  await run("simulated patient", async () => {
    R.sim = await api("/sim/patient");
    const stl = await api(apiPath(R.sim.mesh_stl_url), { raw: true });
    await uploadModel("patient.stl", await stl.arrayBuffer());
    const names = R.sim.fiducial_names || null;
    const checks = R.sim.check_points_model || [];
    setPlan(
      { points: R.sim.fiducials_model, names },
      { points: Object.values(R.sim.targets), names: Object.keys(R.sim.targets) },
      checks.length ? { points: checks, names: null } : { points: [], names: null },
    );
    notify(`The simulated patient: model ${R.model.id}, ${R.fiducials.length} fiducials, ` +
      `${Object.keys(R.targets).length} targets, ${R.checks.length} check points.`, "info");
  });
}

async function onPointFile(e, kind) {
  const file = e.target.files[0];
  if (!file) return;
  try {
    const parsed = parsePointFile(await file.text(), file.name);
    if (kind === "fiducials") setPlan(parsed, null, null);
    else if (kind === "targets") setPlan(null, parsed, null);
    else setPlan(null, null, parsed);
  } catch (err) {
    notify(`${kind}: ${err.message}`);
  }
  e.target.value = "";
  render();
}

// ----------------------------------------------------------------------------- the pointer
async function refreshPointer() {
  try {
    R.pointer = await api("/pointer");
  } catch (e) {
    R.pointer = null;
    const st = $("#pointer-status");
    setText(st, `pointer: ${e.message}`);
    st.className = "error";
    return;
  }
  renderPointer();
}

function renderPointer() {
  const p = R.pointer;
  const st = $("#pointer-status");
  if (!p) return;
  const parts = [p.tracked ? "pointer tracked" : "pointer NOT seen by the camera",
    p.calibrated ? `calibrated (pivot RMS ${fmtMm(p.pivot_rms_mm)} mm)` : "not calibrated: do a pivot calibration"];
  setText(st, parts.join(" · "));
  st.className = p.tracked && p.calibrated ? "" : "error";
}

async function pivot() {
  $("#pivot-spinner").classList.remove("hidden");
  await run("pivot calibration", async () => {
    const out = await api("/pointer/pivot", { method: "POST", body: {} });
    notify(`Pivot calibration: RMS ${fmtMm(out.rms_mm)} mm over ${out.n_poses} poses.`, "info");
  });
  $("#pivot-spinner").classList.add("hidden");
  await refreshPointer();
}

// One digitised point (camera frame): outside simulation, wherever the pointer's tip is now. In
// simulation the simulated pointer is first put on the model point (what a surgeon's hand does);
// its board, tilted at random, may then be out of the camera's view (409 pointer_not_visible):
// it is put there again at another tilt, as a surgeon turns the pointer to the camera.
const SIM_TOUCH_ATTEMPTS = 12;
async function digitisePoint(modelPoint) {
  const digitise = () => api("/pointer/digitise", { method: "POST", body: {} });
  if (!(R.simAvailable && modelPoint)) return digitise();
  let last = null;
  for (let attempt = 0; attempt < SIM_TOUCH_ATTEMPTS; attempt++) {
    await api("/sim/pointer", { method: "POST", body: { touch_model_mm: modelPoint } });
    try {
      return await digitise();
    } catch (e) {
      if (!(e instanceof ApiError && e.code === "pointer_not_visible")) throw e;
      last = e;
    }
  }
  throw new Error(`${last.message} (the simulated pointer placed ${SIM_TOUCH_ATTEMPTS} times)`);
}

async function digitiseFiducial(i) {
  const f = R.fiducials[i];
  setText($("#digitise-state"), `digitising ${f.name}…`);
  let out;
  try {
    out = await digitisePoint(f.model);
  } catch (e) {
    setText($("#digitise-state"), `${f.name} not digitised: ${e.message}`);
    throw e;
  }
  f.measured = out.point_camera_mm;
  f.cov = out.covariance_mm2;
  // The tip offset's error is shared by every point of one pivot calibration: kept apart for the fit.
  f.shared = { cameraCov: out.measurement_covariance_mm2, rotation: out.R_camera_pointer,
    offsetCov: out.tip_offset_covariance_mm2, pivot: out.pivot_calibrated_at };
  setText($("#digitise-state"), `${f.name} digitised (${out.n_frames} frames)`);
  render();
}

// Each point in turn; one that cannot be digitised does not stop the others (all are named after).
async function eachPoint(items, fn) {
  const failed = [];
  for (const item of items) {
    try {
      await fn(item);
    } catch (e) {
      failed.push(`${item.name}: ${e.message}`);
    }
  }
  if (failed.length) throw new Error(`${failed.length} of ${items.length} not digitised — ${failed.join("; ")}`);
}

async function digitiseAll() {
  await run("digitise", () => eachPoint(
    R.fiducials.map((f, i) => ({ name: f.name, i })).filter(({ i }) => !R.fiducials[i].measured),
    ({ i }) => digitiseFiducial(i)));
}

// A point on the mesh, uniformly by area (model frame).
function randomSurfacePoint(mesh) {
  const { vertices: V, faces: F } = mesh;
  if (!mesh.cum) {
    let total = 0;
    mesh.cum = F.map(([a, b, c]) => {
      const u = [0, 1, 2].map((k) => V[b][k] - V[a][k]);
      const v = [0, 1, 2].map((k) => V[c][k] - V[a][k]);
      const n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
      total += Math.hypot(...n) / 2;
      return total;
    });
  }
  const cum = mesh.cum;
  const r = Math.random() * cum[cum.length - 1];
  let lo = 0, hi = cum.length - 1;
  while (lo < hi) { const mid = (lo + hi) >> 1; if (cum[mid] < r) lo = mid + 1; else hi = mid; }
  let s = Math.random(), t = Math.random();
  if (s + t > 1) { s = 1 - s; t = 1 - t; }
  const [a, b, c] = F[lo].map((k) => V[k]);
  return [0, 1, 2].map((k) => a[k] + s * (b[k] - a[k]) + t * (c[k] - a[k]));
}

async function digitiseSurface() {
  await run("surface points", async () => {
    if (!R.simAvailable) { // the surgeon strokes the bone: one point per press, where the tip is
      R.surface.push((await digitisePoint(null)).point_camera_mm);
      render();
      return;
    }
    if (!R.model) throw new Error("load the bone model first");
    if (!R.mesh) R.mesh = await api(`/models/${R.model.id}/mesh`);
    const n = Math.max(1, Math.min(500, Number($("#surface-n").value) || 30));
    for (let k = 0; k < n; k++) {
      R.surface.push((await digitisePoint(randomSurfacePoint(R.mesh))).point_camera_mm);
      setText($("#surface-info"), `${R.surface.length} surface points`);
    }
  });
}

async function digitiseChecks() {
  await run("check points", async () => {
    const todo = R.checks.filter((c) => !c.measured);
    await eachPoint(R.simAvailable ? todo : todo.slice(0, 1), async (c) => { // outside simulation: the next, held by hand
      c.measured = (await digitisePoint(c.model)).point_camera_mm;
      renderPlan();
    });
  });
}

// ------------------------------------------------------------------------------ the fit
function registrationBody() {
  const F = R.fiducials.filter((f) => f.measured);
  if (F.length !== R.fiducials.length) {
    throw new Error(`digitise every fiducial first (${F.length} of ${R.fiducials.length})`);
  }
  const body = {
    model_fiducials: F.map((f) => f.model),
    measured_fiducials: F.map((f) => f.measured),
    fiducial_names: F.map((f) => f.name),
    measured_covariances: F.map((f) => f.cov),
    excluded: [...R.excluded].sort((a, b) => a - b),
  };
  // All digitised with one pivot calibration: the camera's part per point and the offset's once
  // (common_error), so the predicted TRE counts an error that does not average out. Otherwise each
  // point's whole covariance, as independent noise.
  const pivot = F[0].shared && F[0].shared.pivot;
  if (pivot && F.every((f) => f.shared && f.shared.pivot === pivot)) {
    body.measured_covariances = F.map((f) => f.shared.cameraCov);
    body.common_error = { rotations: F.map((f) => f.shared.rotation), covariance_mm2: F[0].shared.offsetCov };
  }
  if (R.model) body.model_id = R.model.id;
  if (R.model && R.surface.length) body.surface_points = R.surface;
  if (Object.keys(R.targets).length) body.targets = R.targets;
  const checks = R.checks.filter((c) => c.measured);
  if (checks.length) {
    body.check_points = { model: checks.map((c) => c.model), measured: checks.map((c) => c.measured),
      names: checks.map((c) => c.name) };
  }
  return body;
}

async function register(refit) {
  $("#register-spinner").classList.remove("hidden");
  await run(refit ? "re-fit" : "register", async () => {
    if (!refit) R.excluded = new Set();
    R.result = await api("/registrations", { method: "POST", body: registrationBody() });
    R.excluded = new Set(R.result.excluded || []);
    await showInViewer(R.result.id);
  });
  $("#register-spinner").classList.add("hidden");
}

async function decide(verb) {
  if (!R.result) return;
  await run(verb, async () => {
    R.result = await api(`/registrations/${R.result.id}/${verb}`, { method: "POST" });
    notify(`Registration ${R.result.id} ${R.result.state}.`, "info");
    await refreshInForce();
    if (R.inForce) await showInViewer(R.inForce.id);
    else if (S.viewerPort != null) await api("/viewer/registration", { method: "DELETE" });
  });
}

async function showInViewer(id) {
  if (S.viewerPort == null) return; // no 3D scene in this service
  await api("/viewer/registration", { method: "PUT", body: { id } });
}

// The 3D scene beside the step loads when asked: without a GPU its WebGL start-up holds the page
// (the iframe shares its renderer) for seconds, which should not fall on a digitise or a fit.
function loadViewer() {
  if (S.viewerPort == null) {
    notify("The service runs without a 3D viewer (--viewer-port 0).");
    return;
  }
  loadViewerFrame($("#viewer-registration"));
  frame.classList.remove("hidden");
  $("#scene-placeholder").classList.add("hidden");
}

export async function refreshInForce() {
  try {
    R.inForce = await api("/registration");
  } catch (e) {
    if (!(e instanceof ApiError && e.status === 404)) notify(`registration in force: ${e.message}`);
    R.inForce = null; // 404: none is in force
  }
  renderInForce();
}

// ---------------------------------------------------------------------------- rendering
// Residual grades as the 3D scene's colours: below the FLE good, up to twice it amber, then bad
// (0.5 / 1 mm without an FLE).
function grade(mm, fle) {
  const [lo, hi] = fle > 0 ? [fle, 2 * fle] : [0.5, 1.0];
  return mm <= lo ? "good" : mm <= hi ? "amber" : "bad";
}

// Each fiducial's residual under the fit: the fitted ones in residuals_mm (in index order), the
// excluded ones in excluded_residuals_mm.
export function fiducialResiduals(result) {
  const excluded = new Set(result.excluded || []);
  const n = result.fiducials ? result.fiducials.model.length : result.residuals_mm.length + excluded.size;
  const out = [];
  let k = 0;
  for (let i = 0; i < n; i++) {
    if (excluded.has(i)) out.push((result.excluded_residuals_mm || {})[String(i)]);
    else out.push(result.residuals_mm[k++]);
  }
  return out;
}

function renderPlan() {
  const m = R.model;
  setText($("#model-info"), m
    ? `Model ${m.id}: ${m.name} · ${m.n_vertices} vertices, ${m.n_faces} faces · bounds ` +
      `[${xyz(m.bounds_mm[0], 0)}] to [${xyz(m.bounds_mm[1], 0)}] mm`
    : "no model loaded");
  const nt = Object.keys(R.targets).length;
  setText($("#plan-info"), R.fiducials.length || nt || R.checks.length
    ? `${R.fiducials.length} fiducials · ${nt} targets (${Object.keys(R.targets).join(", ") || "none"}) · ` +
      `${R.checks.length} check points`
    : "no plan loaded");
  const tbody = $("#fiducial-table tbody");
  tbody.replaceChildren(...R.fiducials.map((f, i) => {
    const tr = document.createElement("tr");
    tr.dataset.index = i;
    tr.classList.toggle("digitised", !!f.measured);
    tr.innerHTML = `<td></td><td>${xyz(f.model)}</td><td class="measured">${xyz(f.measured, 2)}</td>` +
      `<td>${sigma(f.cov)}</td><td><button class="digitise" data-may="pointer">Digitise</button></td>`;
    tr.firstChild.textContent = f.name; // names come from files: text, not markup
    tr.querySelector(".digitise").onclick = () => run("digitise", () => digitiseFiducial(i));
    return tr;
  }));
  setText($("#surface-info"), `${R.surface.length} surface points`);
  const nc = R.checks.filter((c) => c.measured).length;
  setText($("#checks-info"), `${nc} of ${R.checks.length} check points digitised`);
  $("#digitise-surface").textContent = R.simAvailable ? "Digitise surface points" : "Digitise a surface point (at the tip)";
  $("#surface-n").disabled = !R.simAvailable;
}

function renderResult() {
  const r = R.result;
  const status = $("#register-status");
  const kv = (rows) => rows.map(([k, v, id]) => `<tr><td>${k}</td><td${id ? ` id="${id}"` : ""}>${v}</td></tr>`).join("");
  if (!r) {
    status.textContent = "not registered yet";
    $("#reg-summary tbody").replaceChildren();
    for (const t of ["#residual-table", "#tre-table", "#check-table"]) $(`${t} tbody`).replaceChildren();
    $("#reg-warnings").replaceChildren();
    return;
  }
  status.textContent = `Registration ${r.id} · ${r.state} · ${new Date(r.created_at).toLocaleString()} by ${r.operator}`;
  const fle = r.fle_mm;
  const rows = [
    ["method", `${r.method}${r.weighted ? " (weighted by the camera's covariances)" : ""}`],
    ["FRE (RMS over the fitted fiducials)", `${fmtMm(r.fre_mm)} mm`, "reg-fre"],
    ["FLE used", `${fmtMm(fle)} mm (${r.fle_source || "—"})`, "reg-fle"],
    ["fiducials fitted / excluded", `${r.n_fiducials} / ${(r.excluded || []).length}`],
  ];
  if (r.surface) rows.push(["surface RMS · max", `${fmtMm(r.surface.rms_mm)} · ${fmtMm(r.surface.max_mm)} mm (${r.surface.n_points} points)`, "reg-surface"]);
  if (r.check_rms_mm != null) rows.push(["check points RMS", `${fmtMm(r.check_rms_mm)} mm`, "reg-check-rms"]);
  $("#reg-summary tbody").innerHTML = kv(rows);

  const residuals = fiducialResiduals(r);
  const names = R.fiducials.map((f) => f.name);
  $("#residual-table tbody").replaceChildren(...residuals.map((res, i) => {
    const tr = document.createElement("tr");
    tr.dataset.index = i;
    const wasExcluded = (r.excluded || []).includes(i);
    tr.classList.toggle("excluded", wasExcluded);
    tr.innerHTML = `<td>${i}</td><td></td><td class="residual ${grade(res, fle)}">${fmtMm(res)}</td>` +
      `<td><input type="checkbox" class="exclude" ${R.excluded.has(i) ? "checked" : ""} ${may("register") ? "" : "disabled"}
        aria-label="exclude fiducial ${i}"></td>`;
    tr.children[1].textContent = names[i] || `F${i + 1}`;
    tr.querySelector(".exclude").onchange = (e) => {
      if (e.target.checked) R.excluded.add(i); else R.excluded.delete(i);
      updateRegistrationControls();
    };
    return tr;
  }));
  const targets = r.targets || {};
  $("#tre-table tbody").replaceChildren(...Object.entries(r.predicted_tre_mm || {}).map(([name, rms]) => {
    const tr = document.createElement("tr");
    const inside = targets[name] ? (targets[name].inside_fiducial_hull ? "yes" : "no (outside)") : "—";
    tr.innerHTML = `<td></td><td class="tre">${fmtMm(rms)}</td><td>${inside}</td>`;
    tr.firstChild.textContent = name;
    return tr;
  }));
  $("#check-table tbody").replaceChildren(...(r.check_points || []).map((c) => {
    const tr = document.createElement("tr");
    tr.innerHTML = `<td></td><td class="check ${grade(c.error_mm, fle)}">${fmtMm(c.error_mm)}</td>`;
    tr.firstChild.textContent = c.name;
    return tr;
  }));
  $("#reg-warnings").replaceChildren(...(r.warnings || []).map((w) => {
    const li = document.createElement("li");
    li.textContent = w;
    return li;
  }));
}

function renderInForce() {
  const f = R.inForce;
  setText($("#reg-in-force"), f
    ? `In force: registration ${f.id} (FRE ${fmtMm(f.fre_mm)} mm, ${f.method}), accepted by ${f.operator}.`
    : "No registration is in force: model-frame regions cannot be placed.");
  updateRegistrationControls();
}

function render() {
  renderPlan();
  renderResult();
  renderInForce();
}

// Called by controls.js after it sets every [data-may] from the role: the step's own conditions.
export function updateRegistrationControls() {
  const busy = !!R.busy;
  const reg = may("pointer"); // the per-fiducial Digitise buttons
  const digitised = R.fiducials.filter((f) => f.measured).length;
  const r = R.result;
  const set = (sel, disabled, why = "") => {
    const b = $(sel);
    if (!b || !may(b.dataset.may || "read")) return; // the role's own title stays
    b.disabled = disabled;
    b.title = disabled ? why : "";
  };
  $("#sim-patient").classList.toggle("hidden", !R.simAvailable);
  set("#sim-patient", busy, "busy");
  set("#model-file", busy, "busy");
  set("#pivot", busy, "busy"); // a pointer out of view: the service says so (409), shown in the notice
  set("#digitise-all", busy || !R.simAvailable || digitised === R.fiducials.length || !R.fiducials.length,
    !R.simAvailable ? "in simulation only: hold the pointer on each fiducial and press its Digitise" : "nothing left to digitise");
  set("#digitise-surface", busy || !R.model, "load the bone model first");
  set("#clear-surface", busy || !R.surface.length);
  set("#digitise-checks", busy || !R.checks.some((c) => !c.measured), "no check point left to digitise");
  for (const b of $$("#fiducial-table button.digitise")) { // rows drawn after the role's pass
    b.disabled = !reg || busy;
    b.title = reg ? "" : `needs the role ${whoMay("pointer")}`;
  }
  set("#register", busy || R.fiducials.length < 3 || digitised < R.fiducials.length,
    `digitise every fiducial first (${digitised} of ${R.fiducials.length})`);
  const same = r && [...R.excluded].sort().join() === [...(r.excluded || [])].sort().join();
  set("#refit", busy || !r || same, "tick or untick a fiducial's exclude box first");
  set("#reg-accept", busy || !r || r.state !== "proposed", "only a proposed registration can be accepted");
  set("#reg-reject", busy || !r || !["proposed", "accepted"].includes(r.state), "nothing to reject");
  updateRegStepper();
}

function updateRegStepper() {
  const r = R.result;
  const done = {
    1: !!R.model,
    2: R.fiducials.length >= 3,
    3: R.fiducials.length >= 3 && R.fiducials.every((f) => f.measured),
    4: !!r,
    5: !!(r && R.inForce && R.inForce.id === r.id),
  };
  let current = null;
  for (const li of $$("#reg-stepper li")) {
    const k = Number(li.dataset.step);
    li.classList.toggle("done", done[k]);
    const isCurrent = !done[k] && current === null;
    if (isCurrent) current = k;
    li.classList.toggle("current", isCurrent);
  }
}

// One action at a time: the others wait disabled; its error goes to the notice line.
async function run(what, fn) {
  if (R.busy) return undefined;
  R.busy = what;
  updateRegistrationControls();
  try {
    return await guarded(what, fn);
  } finally {
    R.busy = null;
    render();
  }
}

// ------------------------------------------------------------------------------- wiring
// On opening the tab: is this a simulation (the simulated patient offered), the pointer, the
// registration in force.
export async function refreshRegistration() {
  try {
    await api("/sim/patient");
    R.simAvailable = true;
  } catch (e) {
    R.simAvailable = false; // 404: not a simulation
    if (!(e instanceof ApiError && e.status === 404)) notify(`simulation: ${e.message}`);
  }
  await Promise.all([refreshPointer(), refreshInForce()]);
  render();
}

let pointerInFlight = false;
async function pollPointer() {
  if (S.tab !== "registration" || !S.me || R.busy || pointerInFlight) return;
  pointerInFlight = true;
  try {
    await refreshPointer();
    updateRegistrationControls();
  } finally {
    pointerInFlight = false;
  }
}

export function wireRegistration() {
  $("#model-file").onchange = onModelFile;
  $("#sim-patient").onclick = loadSimPatient;
  $("#fiducials-file").onchange = (e) => onPointFile(e, "fiducials");
  $("#targets-file").onchange = (e) => onPointFile(e, "targets");
  $("#checks-file").onchange = (e) => onPointFile(e, "check points");
  $("#pivot").onclick = pivot;
  $("#digitise-all").onclick = digitiseAll;
  $("#digitise-surface").onclick = digitiseSurface;
  $("#clear-surface").onclick = () => { R.surface = []; render(); };
  $("#digitise-checks").onclick = digitiseChecks;
  $("#register").onclick = () => register(false);
  $("#refit").onclick = () => register(true);
  $("#reg-accept").onclick = () => decide("accept");
  $("#reg-reject").onclick = () => decide("reject");
  $("#show-scene").onclick = loadViewer;
  setInterval(pollPointer, 2000);
}
