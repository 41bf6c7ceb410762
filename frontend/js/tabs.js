// The tabs (calibration, registration, inspection, motion, 3D scene, audit): which body shows, the viewer's iframes
// loaded on first show, and what each tab refreshes when it is opened.
import { loadAudit } from "./audit.js";
import { refreshPoses } from "./capture.js";
import { $, $$ } from "./dom.js";
import { refreshMotion } from "./motion.js";
import { refreshRegistration } from "./registration.js";
import { S } from "./state.js";
import { refreshTeleop } from "./teleop.js";
import { loadViewerFrame } from "./viewer.js";

export function showTab(name) {
  S.tab = name;
  for (const t of $$(".tab")) t.classList.toggle("active", t.dataset.tab === name);
  for (const b of $$(".tab-body")) b.classList.toggle("hidden", b.id !== `tab-${name}`);
  // The viewer's WebGL page loads when its tab is first shown, not with the dashboard (viewer.js).
  if (name === "inspection") loadViewerFrame($("#viewer-inspect"));
  if (name === "scene") loadViewerFrame($("#viewer-full"));
  if (name === "inspection") refreshPoses();
  if (name === "audit") loadAudit();
  if (name === "registration") refreshRegistration();
  if (name === "motion") { refreshMotion(); refreshTeleop(); }
}

export function wireTabs() {
  for (const t of $$(".tab")) t.onclick = () => showTab(t.dataset.tab);
}
