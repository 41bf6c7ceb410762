"""Mode requests and e-stops from many HTTP clients at once, against the real server.

A calibration is put in force first (30 simulated poses, solved, activated), so ``active`` can
be entered and left. Eight threads, each with its own ``httpx.Client`` (keep-alive), send rounds
of ``POST /mode`` with random targets (the contract's modes, ``fault`` and an unknown one) mixed with e-stops
(from an observer: any role may stop the robot). A barrier starts every round in all threads at
once; between rounds the main thread resets (technician) and acknowledges the alarms. Then the
audit log is read back whole and held against what was sent.
"""

from __future__ import annotations

import itertools
import random
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from app.supervisor import Supervisor, SupervisorConfig
from app.supervisor.table import Mode
from calib_core.formats import default_robot, default_robot_description
from calib_core.simulate import SimulationConfig, simulate

from .process_support import audit_entries, auth, create_token

THREADS = 8
ROUNDS = 8
PER_ROUND = 8  # requests per thread and round: 512 in all
ESTOP_SHARE = 0.05  # ~3 a round: most requests are judged outside fault
TARGETS = ("standby", "calibrating", "active", "tele_surgical", "fault", "surgery")
MODES = {"standby", "calibrating", "active", "tele_surgical", "fault"}


def _client_thread(url, i, surgeon, observer, start, end, out, lock) -> None:
    rng = random.Random(1000 + i)
    with httpx.Client(base_url=url, timeout=60.0) as c:
        for _ in range(ROUNDS):
            start.wait()
            for _ in range(PER_ROUND):
                if rng.random() < ESTOP_SHARE:
                    r = c.post("/api/v1/mode/estop", json={"reason": f"client {i}"}, headers=observer)
                    rec = ("estop", None, r.status_code, r.json())
                else:
                    target = rng.choice(TARGETS)
                    r = c.post("/api/v1/mode", json={"target": target, "reason": f"client {i}"}, headers=surgeon)
                    rec = ("mode", target, r.status_code, r.json())
                with lock:
                    out.append(rec)
            end.wait()


@pytest.fixture(scope="module")
def storm(servers, database_url, tmp_path_factory) -> Iterator[dict]:
    """The storm, on each backend (``database_url``: SQLite, then PostgreSQL)."""
    data = tmp_path_factory.mktemp("storm-data")
    srv = servers(data, database_url=database_url).wait_ready()
    roles = ("technician", "surgeon", "observer")
    with ThreadPoolExecutor(len(roles)) as pool:
        tokens = pool.map(lambda role: create_token(data, role, database_url), roles)
        tech, surgeon, observer = (auth(t) for t in tokens)
    with httpx.Client(base_url=srv.url, timeout=60.0) as c:
        sid = c.post("/api/v1/calibrations", headers=tech).json()["id"]
        sim = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=30))
        for p in sim.measurements["poses"]:
            assert c.post(f"/api/v1/calibrations/{sid}/poses", json=p, headers=tech).status_code == 201
        assert c.post(f"/api/v1/calibrations/{sid}/solve", headers=tech).status_code == 200
        r = c.post(f"/api/v1/calibrations/{sid}/activate", headers=tech)
        assert r.status_code == 200, r.text
    start, end = threading.Barrier(THREADS + 1, timeout=120), threading.Barrier(THREADS + 1, timeout=120)
    out: list[tuple] = []
    lock = threading.Lock()
    threads = [
        threading.Thread(
            target=_client_thread, args=(srv.url, i, surgeon, observer, start, end, out, lock), daemon=True
        )
        for i in range(THREADS)
    ]
    for t in threads:
        t.start()
    resets, acks = [], []
    with httpx.Client(base_url=srv.url, timeout=60.0) as c:
        for _ in range(ROUNDS):
            start.wait()
            end.wait()
            resets.append(c.post("/api/v1/mode/reset", json={"reason": "between rounds"}, headers=tech))
            acks.append(c.post("/api/v1/alarms/acknowledge", headers=tech))
        for t in threads:
            t.join(60)
        # The tick thread may log an event between two reads: read until audit and mode agree in time.
        for _ in range(20):
            entries, verification = audit_entries(c, tech)
            mode = c.get("/api/v1/mode", headers=tech).json()
            again, _ = audit_entries(c, tech)
            if len(again) == len(entries):
                break
    yield {
        "out": out,
        "resets": resets,
        "acks": acks,
        "entries": entries,
        "verification": verification,
        "mode": mode,
        "threads_done": not any(t.is_alive() for t in threads),
    }
    srv.kill_group()  # not running on while the next backend's storm does


def test_every_request_was_answered(storm):
    assert storm["threads_done"]
    assert len(storm["out"]) == THREADS * ROUNDS * PER_ROUND
    statuses = Counter((kind, status) for kind, _, status, _ in storm["out"])
    assert set(statuses) <= {("estop", 200), ("mode", 200), ("mode", 409)}, statuses
    for kind, target, status, body in storm["out"]:
        if kind == "mode" and status == 200:
            assert body["mode"] in MODES
        if kind == "mode" and target in ("fault", "surgery"):
            assert status == 409, body


def test_every_estop_answer_is_fault(storm):
    estops = [body for kind, _, _, body in storm["out"] if kind == "estop"]
    assert len(estops) >= 10
    assert all(b["mode"] == "fault" for b in estops), [b for b in estops if b["mode"] != "fault"][:3]


def test_the_final_mode_is_the_last_audit_entry(storm):
    assert storm["mode"]["mode"] == storm["entries"][-1]["to"]


def test_the_audit_chain_verifies(storm):
    v = storm["verification"]
    assert v["ok"], v
    assert v["entries"] == len(storm["entries"])


def test_every_estop_is_logged_once(storm):
    sent = sum(kind == "estop" for kind, *_ in storm["out"])
    logged = [e for e in storm["entries"] if e["event"] == "estop"]
    assert len(logged) == sent
    assert all(e["accepted"] and e["to"] == "fault" for e in logged)


def test_every_request_reset_and_acknowledgement_is_logged_once(storm):
    events = Counter(e["event"] for e in storm["entries"])
    requests = sum(n for ev, n in events.items() if ev.startswith("request"))
    assert requests == sum(kind == "mode" for kind, *_ in storm["out"])
    assert events["reset"] == len(storm["resets"])
    assert events["alarm_acknowledged"] == len(storm["acks"])


def test_the_logged_modes_form_one_history(storm):
    """Each entry starts in the mode the one before it ended in, and fault is left by reset only."""
    for a, b in itertools.pairwise(storm["entries"]):
        assert b["from"] == a["to"], f"entry {b['seq']} starts from {b['from']}, entry {a['seq']} ended in {a['to']}"
        if b["from"] == "fault" and b["to"] != "fault":
            assert b["event"] == "reset", b
    answered_reset = [r.status_code for r in storm["resets"]]
    assert 200 in answered_reset  # at least one round ended in fault and was reset
    taken = {(e["from"], e["to"]) for e in storm["entries"] if e["from"] != e["to"]}
    assert {("standby", "active"), ("active", "standby"), ("standby", "calibrating")} <= taken, taken


def test_a_request_for_standby_is_not_refused_because_the_state_keeps_changing():
    """Seen in the storm above (about one run in four): ``request_standby`` from ``active`` logged
    as refused — "the state changed while the guards were evaluated; try again" — because other
    clients' requests changed the mode while its guards were computed, five times running.
    Standby has no guard (it only lowers the robot's capability), so there is nothing to judge
    again: it must be taken like an e-stop. Here in-process and deterministic: every guard
    evaluation is followed by a change through the supervisor's own public calls (a region
    update), as other threads' events do under load."""

    class Busy(Supervisor):
        busy = False

        def guard_values(self, *, entering: bool) -> dict:
            g = super().guard_values(entering=entering)
            if self.busy:
                self.set_regions([])  # another client changed something meanwhile
            return g

    sup = Busy(SupervisorConfig())
    sup.observe_pose(np.eye(4), time.monotonic())
    assert sup.request("calibrating").accepted
    sup.busy = True
    out = sup.request("standby")
    assert out.accepted, out.reason
    assert sup.mode is Mode.STANDBY
