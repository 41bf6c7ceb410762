// The audit log tab: the last 100 entries of the supervisor's hash-chained log, newest first, and
// whether the chain verifies; reloaded (debounced) on audit events while the tab shows.
import { api } from "./api.js";
import { $, debounce, guarded } from "./dom.js";

export async function loadAudit() {
  const head = await guarded("audit", () => api("/audit?limit=1"));
  if (!head) return;
  const offset = Math.max(head.total - 100, 0);
  const a = await guarded("audit", () => api(`/audit?offset=${offset}&limit=100`));
  if (!a) return;
  const v = a.verification;
  const p = $("#audit-verify");
  p.textContent = v.ok
    ? `Hash chain verified: ${v.entries} entries intact.`
    : `HASH CHAIN BROKEN at entry ${v.first_bad}: ${v.reason}`;
  p.className = v.ok ? "" : "error";
  $("#audit-table tbody").replaceChildren(
    ...a.entries.slice().reverse().map((e) => {
      const tr = document.createElement("tr");
      tr.classList.toggle("refused", !e.accepted);
      const cells = [e.seq, new Date(e.time).toLocaleTimeString(), e.event, `${e.from} → ${e.to}`,
        e.accepted ? "yes" : "refused", e.actor, e.reason];
      for (const c of cells) {
        const td = document.createElement("td");
        td.textContent = c;
        tr.appendChild(td);
      }
      return tr;
    }),
  );
}
export const loadAuditSoon = debounce(loadAudit, 500);
