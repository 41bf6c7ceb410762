// The REST API (/api/v1) with the signed-in token: api() answers the JSON (or the raw response)
// and throws an ApiError carrying the HTTP status and the service's detail as its message.
import { S } from "./state.js";

export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

function detailOf(data, status) {
  if (!data) return `HTTP ${status}`;
  const d = data.detail;
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).slice(1).join(".")}: ${e.msg}`).join("; ");
  return d || JSON.stringify(data);
}

export async function api(path, { method = "GET", body, raw = false } = {}) {
  const headers = { Authorization: "Bearer " + S.token };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const r = await fetch("/api/v1" + path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  if (raw) {
    if (!r.ok) throw new ApiError(r.status, detailOf(await r.json().catch(() => null), r.status));
    return r;
  }
  const text = await r.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = { detail: text }; }
  if (!r.ok) throw new ApiError(r.status, detailOf(data, r.status));
  return data;
}
