"""The supervisor's audit log, stored: every entry committed before its event returns, read back
on start and for ``GET /audit`` with the verification of the whole stored chain.

When the database cannot take an entry (a PostgreSQL restart, a locked SQLite file), the event
still stands (an e-stop has latched and stopped the robot before its entry is written): the entry
waits in memory, in order, and is written with every later one as soon as the database answers
(retried every second meanwhile). ``GET /audit`` reports how many wait (``unstored``). A process
that dies meanwhile loses only that tail: the stored chain stays a valid prefix."""

from __future__ import annotations

import logging
import threading
from collections import deque

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from app.db import AuditEntry, Database
from app.supervisor.audit import verify

log = logging.getLogger(__name__)

RETRY_S = 1.0  # while entries wait for the database


class AuditStore:
    """The stored audit entries of one robot, oldest first."""

    def __init__(self, db: Database, *, robot_id: str, retry_s: float = RETRY_S):
        self.db, self.robot_id, self.retry_s = db, robot_id, retry_s
        self._pending: deque[dict] = deque()  # entries the database has not taken yet, in order
        self._lock = threading.Lock()
        self._retry: threading.Timer | None = None
        self._closed = False

    @property
    def unstored(self) -> int:
        """Entries waiting for the database (0: everything appended is stored)."""
        return len(self._pending)

    def entries(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.scalars(
                select(AuditEntry.entry).where(AuditEntry.robot_id == self.robot_id).order_by(AuditEntry.seq)
            )
            return list(rows)

    def append(self, entry: dict) -> bool:
        """Store one chained entry: True when it is durable on return. False when the database
        refused it, or refuses still (entries wait): then it waits, in order, for the retry."""
        with self._lock:
            self._pending.append(entry)
            if self._retry is not None:  # an outage: the retry writes it in order; no event waits on it
                return False
            try:
                self._write(entry)  # nothing waits before it (no retry: nothing pending)
            except SQLAlchemyError as exc:
                log.error("audit entry %s not stored, kept until the database answers: %s", entry["seq"], exc)
                self._schedule_retry()
                return False
            self._pending.popleft()
            return True

    def _write(self, entry: dict) -> None:
        with self.db.session() as s:
            s.add(AuditEntry(robot_id=self.robot_id, seq=entry["seq"], hash=entry["hash"], entry=entry))

    def _schedule_retry(self) -> None:
        """(The lock held.) Retry in ``retry_s``; while one is set, appends only queue."""
        if self._closed:
            self._retry = None
            return
        timer = threading.Timer(self.retry_s, self._retry_now)
        timer.daemon = True
        self._retry = timer
        timer.start()

    def _retry_now(self) -> None:
        """The waiting entries, oldest first, written without the lock (only this thread writes
        while a retry is set), so an event meanwhile never waits for the database."""
        while True:
            with self._lock:
                if self._closed:
                    return
                if not self._pending:
                    self._retry = None
                    log.warning("audit log stored again: nothing waits")
                    return
                entry = self._pending[0]
            try:
                self._write(entry)
            except SQLAlchemyError:
                with self._lock:
                    self._schedule_retry()
                return
            with self._lock:
                self._pending.popleft()

    def close(self) -> None:
        """No more retries; say what the database never took (the stored chain stays a prefix)."""
        with self._lock:
            self._closed = True
            if self._retry is not None:
                self._retry.cancel()
            if self._pending:
                log.error("audit: %d entries were never stored (the database did not answer)", len(self._pending))

    def page(self, *, offset: int, limit: int) -> dict:
        """``GET /audit``: entries ``offset`` … ``offset + limit`` and the whole chain's verification."""
        stored = self.entries()
        v = verify(stored)
        return {
            "total": len(stored),
            "unstored": self.unstored,
            "entries": stored[offset : offset + limit],
            "verification": {"ok": v.ok, "entries": v.entries, "first_bad": v.first_bad, "reason": v.reason},
        }
