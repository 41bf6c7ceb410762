// The 3D viewer's iframes: served by this service under /viewer/ (GET /api/v1/viewer's path), behind
// its tokens. Each load carries a fresh single-use ticket (POST /api/v1/tickets) in its URL, which
// the service exchanges for a cookie on /viewer (the viser page's WebSocket carries no ticket): no
// token ever sits in a URL.
import { api } from "./api.js";
import { $, notify } from "./dom.js";
import { S } from "./state.js";

export async function ticket(purpose) {
  return (await api("/tickets", { method: "POST", body: { purpose } })).ticket;
}

// The viewer's URL for one load (null without a viewer).
export async function viewerUrl() {
  if (S.viewerPath == null) return null;
  return `${S.viewerPath}?ticket=${encodeURIComponent(await ticket("viewer"))}`;
}

// Load the viewer into ``frame`` (once; ``again``: reload it with a new ticket).
export async function loadViewerFrame(frame, { again = false } = {}) {
  if (S.viewerPath == null || (frame.dataset.loaded && !again)) return;
  frame.dataset.loaded = "1";
  try {
    frame.src = await viewerUrl();
  } catch (e) {
    delete frame.dataset.loaded;
    notify(`The 3D viewer could not be opened: ${e.message}`);
  }
}

// After the event stream came back (the service restarted or the network dropped), the viewers'
// sessions may be gone with it: reload the frames that were open.
export function reloadViewerFrames() {
  for (const id of ["viewer-inspect", "viewer-full", "viewer-registration"]) {
    const frame = $(`#${id}`);
    if (frame && frame.dataset.loaded) loadViewerFrame(frame, { again: true });
  }
}

// "Open in its own window": a new ticket at the click (a window opened at once, so no popup blocker
// stops it, then sent to the viewer).
export function wireViewerLink() {
  const link = $("#viewer-link");
  if (!link) return;
  link.href = "#";
  link.onclick = async (e) => {
    e.preventDefault();
    const w = window.open("about:blank", "_blank");
    if (!w) return;
    w.opener = null;
    try {
      w.location = await viewerUrl();
    } catch (err) {
      w.close();
      notify(`The 3D viewer could not be opened: ${err.message}`);
    }
  };
}
