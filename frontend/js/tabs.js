// The tabs (calibration, registration, inspection, motion, 3D scene, audit): which body shows, the viewer's iframes
// loaded on first show, and what each tab refreshes when it is opened.
import { loadAudit } from "./audit.js";
import { refreshPoses } from "./capture.js";
import { $, $$ } from "./dom.js";
import { refreshMotion } from "./motion.js";
import { refreshRegistration } from "./registration.js";
import { S } from "./state.js";
import { refreshTeleop } from "./teleop.js";

export function showTab(name) {
  S.tab = name;
  for (const t of $$(".tab")) t.classList.toggle("active", t.dataset.tab === name);
  for (const b of $$(".tab-body")) b.classList.toggle("hidden", b.id !== `tab-${name}`);
  const url = S.viewerPort != null ? `${location.protocol}//${location.hostname}:${S.viewerPort}/` : null;
  // The viewer's WebGL page loads when its tab is first shown, not with the dashboard.
  if (name === "inspection" && url && !$("#viewer-inspect").src) $("#viewer-inspect").src = url;
  if (name === "scene" && url && !$("#viewer-full").src) $("#viewer-full").src = url;
  if (url) $("#viewer-link").href = url;
  if (name === "inspection") refreshPoses();
  if (name === "audit") loadAudit();
  if (name === "registration") refreshRegistration();
  if (name === "motion") { refreshMotion(); refreshTeleop(); }
}

export function wireTabs() {
  for (const t of $$(".tab")) t.onclick = () => showTab(t.dataset.tab);
}
