// The REST API (/api/v1) with the signed-in token: api() answers the JSON (or the raw response)
// and throws an ApiError carrying the HTTP status and the service's detail as its message.
import { S } from "./state.js";

export class ApiError extends Error {
  constructor(status, detail, code = null) {
    super(detail);
    this.status = status;
    this.code = code; // the service's stable code (e.g. "pointer_not_visible"), when it gives one
  }
}

function detailOf(data, status) {
  if (!data) return `HTTP ${status}`;
  const d = data.detail;
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).slice(1).join(".")}: ${e.msg}`).join("; ");
  return d || JSON.stringify(data);
}

// ``bytes`` (an ArrayBuffer or Blob) is sent as the raw body (application/octet-stream), e.g. a mesh file.
export async function api(path, { method = "GET", body, bytes, raw = false } = {}) {
  const headers = { Authorization: "Bearer " + S.token };
  let payload;
  if (bytes !== undefined) {
    headers["Content-Type"] = "application/octet-stream";
    payload = bytes;
  } else if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  const r = await fetch("/api/v1" + path, { method, headers, body: payload });
  if (raw) {
    if (!r.ok) throw new ApiError(r.status, detailOf(await r.json().catch(() => null), r.status));
    return r;
  }
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = { detail: text }; }
  if (!r.ok) throw new ApiError(r.status, detailOf(data, r.status), data && data.code);
  return data;
}
