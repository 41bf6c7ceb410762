"""The database refusing the audit log's writes (here: another connection holding SQLite's write
lock, as a backup tool or a stuck migration would): the e-stop is still latched and answered, its
entry waits in order, and is stored, chain intact, once the database answers again."""

from __future__ import annotations

import sqlite3
import time

from .service_support import running_service, wait_for


def test_an_estop_while_the_database_refuses_is_answered_and_stored_once_it_answers(tmp_path):
    with running_service(tmp_path) as svc:
        stored_before = svc.get("/audit").json()["total"]
        lock = sqlite3.connect(svc.settings.url.removeprefix("sqlite:///"), isolation_level=None, timeout=30)
        lock.execute("BEGIN EXCLUSIVE")  # no other writer until it ends; readers go on (WAL)
        try:
            r = svc.post("/mode/estop", json={"reason": "database outage drill"}, role="observer")
            assert r.status_code == 200 and r.json()["mode"] == "fault", r.text  # latched and answered: no 500
            audit = svc.get("/audit").json()
            assert audit["unstored"] >= 1 and audit["total"] == stored_before, audit["unstored"]
            assert svc.mode() == "fault"
        finally:
            lock.execute("ROLLBACK")
            lock.close()
        audit = wait_for(
            lambda: (a := svc.get("/audit", params={"offset": stored_before}).json())["unstored"] == 0 and a,
            timeout_s=30,
            what="the waiting entries stored",
            clock=time.monotonic,
        )
        assert audit["verification"]["ok"], audit["verification"]
        events = [e["event"] for e in audit["entries"]]
        assert "estop" in events, events
        # What the database took is the chain the supervisor kept, entry for entry.
        kept = svc.app.state.runtime.supervisor.audit.entries()
        stored = svc.get("/audit", params={"offset": 0, "limit": 1000}).json()["entries"]
        assert [e["hash"] for e in stored] == [e["hash"] for e in kept[: len(stored)]]
