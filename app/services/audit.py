"""The supervisor's audit log, stored: every entry committed before its event returns, read back
on start and for ``GET /audit`` with the verification of the whole stored chain."""

from __future__ import annotations

from sqlalchemy import select

from app.db import AuditEntry, Database
from app.supervisor.audit import verify


class AuditStore:
    """The stored audit entries of one robot, oldest first."""

    def __init__(self, db: Database, *, robot_id: str):
        self.db, self.robot_id = db, robot_id

    def entries(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.scalars(
                select(AuditEntry.entry).where(AuditEntry.robot_id == self.robot_id).order_by(AuditEntry.seq)
            )
            return list(rows)

    def append(self, entry: dict) -> None:
        """Store one chained entry; durable when this returns."""
        with self.db.session() as s:
            s.add(AuditEntry(robot_id=self.robot_id, seq=entry["seq"], hash=entry["hash"], entry=entry))

    def page(self, *, offset: int, limit: int) -> dict:
        """``GET /audit``: entries ``offset`` … ``offset + limit`` and the whole chain's verification."""
        stored = self.entries()
        v = verify(stored)
        return {
            "total": len(stored),
            "entries": stored[offset : offset + limit],
            "verification": {"ok": v.ok, "entries": v.entries, "first_bad": v.first_bad, "reason": v.reason},
        }
