// Page utilities with no state of their own: element lookup, DOM writes that happen only when
// the shown value changes, the notice line, guarded calls, timing helpers, a JSON download, and
// the millimetre format several views share.

export const $ = (sel) => document.querySelector(sel);
export const $$ = (sel) => [...document.querySelectorAll(sel)];
// Live values change many times a second; the DOM is written only when what it shows changes
// (every repaint costs the machine's CPU: no GPU here, and the robot's tracking shares it).
export function setText(el, text) {
  if (el.textContent !== text) el.textContent = text;
}
export function setClass(el, cls) {
  if (el.className !== cls) el.className = cls;
}
// innerHTML, written only when the markup differs from what setHTML last wrote into el.
const lastHTML = new WeakMap();
export function setHTML(el, html) {
  if (lastHTML.get(el) === html) return;
  lastHTML.set(el, html);
  el.innerHTML = html;
}

export function notify(message, kind = "error") {
  const n = $("#notice");
  n.textContent = message;
  n.className = "notice" + (kind === "info" ? " info" : "");
  clearTimeout(notify.timer);
  notify.timer = setTimeout(() => n.classList.add("hidden"), kind === "info" ? 4000 : 12000);
}

export async function guarded(what, fn) {
  try {
    return await fn();
  } catch (e) {
    notify(`${what}: ${e.message}`);
    return undefined;
  }
}

export function sleep(ms) {
  return new Promise((r) => setTimeout(r, ms));
}

export function debounce(fn, ms) {
  let timer = null;
  return (...args) => {
    clearTimeout(timer);
    timer = setTimeout(() => fn(...args), ms);
  };
}

export function download(name, data) {
  const a = document.createElement("a");
  a.href = URL.createObjectURL(new Blob([JSON.stringify(data, null, 1)], { type: "application/json" }));
  a.download = name;
  document.body.appendChild(a);
  a.click();
  a.remove();
}

export function fmtMm(v, digits = 3) {
  return v == null || !Number.isFinite(v) ? "—" : v.toFixed(digits);
}
