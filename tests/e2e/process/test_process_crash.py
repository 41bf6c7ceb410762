"""A crash of the real server (SIGKILL mid-stream) and its restart on the same data folder.

One scenario (module fixture), then one test per promise:

1. ``hybridcal serve --sim`` on free loopback ports; technician and surgeon tokens from
   ``hybridcal token create``.
2. A session gets 30 simulated poses (``calib_core.simulate`` with the simulator's own truth,
   ``SimulationConfig()``), is solved and activated; the surgeon requests standby, then active
   (the simulator's tracked pose agrees with the kinematics at the solved ``T_a``, ``T_b``).
3. Four client threads post more simulated poses one by one; after 30 acknowledgements the
   server gets SIGKILL while requests are in flight.
4. The server is started again on the same data folder — first on the same ports (as an operator
   would), and if that is refused, on new ones — and everything is read back.
"""

from __future__ import annotations

import itertools
import json
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from app.api.schemas import PoseIn
from calib_core.formats import default_robot, default_robot_description, parse_measurements
from calib_core.simulate import SimulationConfig, simulate

from .process_support import audit_entries, auth, create_token, free_port, run_cli, wait_until

N_CAL = 30  # poses of the calibration that is put in force
N_STREAM = 170  # poses offered to the stream (far more than are sent before the kill)
THREADS = 4
KILL_AFTER_ACKS = 30
POSE_KEYS = ("q_serial", "q_parallel", "points_camera")


def _key(pose: dict) -> str:
    return json.dumps({k: pose[k] for k in POSE_KEYS}, sort_keys=True)


def _request_active(c: httpx.Client, surgeon: dict, timeout: float = 10.0) -> httpx.Response:
    """POST /mode active until taken (tracking may be stale for a moment right after a solve)."""
    deadline = time.monotonic() + timeout
    while True:
        r = c.post("/api/v1/mode", json={"target": "active", "reason": "crash test"}, headers=surgeon)
        if r.status_code == 200 or time.monotonic() > deadline:
            return r
        time.sleep(0.1)


def _stream(url: str, headers: dict, sid: str, todo, lock: threading.Lock, rec: dict) -> None:
    """One client thread: post the next pose until the server goes away."""
    with httpx.Client(base_url=url, timeout=30.0) as c:
        while True:
            with lock:
                item = next(todo, None)
            if item is None:
                return
            try:
                r = c.post(f"/api/v1/calibrations/{sid}/poses", json=item, headers=headers)
            except httpx.TransportError as exc:
                with lock:
                    rec["unacknowledged"].append(item)  # sent (maybe in part), never acknowledged
                    rec["transport_errors"].append(type(exc).__name__)
                return
            with lock:
                if r.status_code == 201:
                    rec["acknowledged"].append((r.json(), item))
                else:
                    rec["other"].append((r.status_code, r.text[:300]))


@pytest.fixture(scope="module")
def crash(servers, database_url, tmp_path_factory) -> Iterator[dict]:
    """The scenario, on each backend (``database_url``: SQLite, then PostgreSQL)."""
    data = tmp_path_factory.mktemp("crash-data")
    poses = simulate(
        default_robot(), default_robot_description(), SimulationConfig(n_poses=N_CAL + N_STREAM)
    ).measurements["poses"]
    srv = servers(data, database_url=database_url).wait_ready()
    with ThreadPoolExecutor(2) as pool:
        tokens = pool.map(lambda role: create_token(data, role, database_url), ("technician", "surgeon"))
        tech_token, surgeon_token = tokens
    tech, surgeon = auth(tech_token), auth(surgeon_token)
    rec: dict = {"acknowledged": [], "unacknowledged": [], "transport_errors": [], "other": [], "server": srv}

    with httpx.Client(base_url=srv.url, timeout=60.0) as c:
        r = c.post("/api/v1/calibrations", headers=tech)
        assert r.status_code == 201, r.text
        sid = rec["sid"] = r.json()["id"]
        for p in poses[:N_CAL]:
            r = c.post(f"/api/v1/calibrations/{sid}/poses", json=p, headers=tech)
            assert r.status_code == 201, r.text
            rec["acknowledged"].append((r.json(), p))
        r = c.post(f"/api/v1/calibrations/{sid}/solve", headers=tech)
        assert r.status_code == 200, r.text
        rec["result"] = r.json()
        r = c.post(f"/api/v1/calibrations/{sid}/activate", headers=tech)
        assert r.status_code == 200, r.text
        rec["activation"] = r.json()
        r = c.post("/api/v1/mode", json={"target": "standby"}, headers=surgeon)
        assert r.status_code == 200, r.text
        rec["active_response"] = _request_active(c, surgeon)

        todo, lock = iter(poses[N_CAL:]), threading.Lock()
        threads = [
            threading.Thread(target=_stream, args=(srv.url, tech, sid, todo, lock, rec), daemon=True)
            for _ in range(THREADS)
        ]
        for t in threads:
            t.start()
        enough = wait_until(lambda: len(rec["acknowledged"]) >= N_CAL + KILL_AFTER_ACKS, timeout=60.0)
        rec["mode_before_kill"] = c.get("/api/v1/mode", headers=tech).json()["mode"]  # keeps a connection open
        srv.sigkill()
        for t in threads:
            t.join(30)
        assert enough, f"only {len(rec['acknowledged'])} poses acknowledged before the kill"
        rec["threads_done"] = not any(t.is_alive() for t in threads)
        rec["group_gone"] = srv.wait_group_gone(15.0)

    # Restart on the same ports first, as an operator would; new ones if that is refused.
    again = servers(data, port=srv.port, viewer_port=srv.viewer_port, database_url=database_url)
    try:
        again.wait_ready()
        rec["same_port_restart"] = (True, "")
    except RuntimeError as exc:
        rec["same_port_restart"] = (False, str(exc).strip().splitlines()[-1])
        again.kill_group()
        again = servers(data, database_url=database_url).wait_ready()
    rec["restarted"] = again

    with httpx.Client(base_url=again.url, timeout=60.0) as c:
        rec["poses"] = c.get(f"/api/v1/calibrations/{sid}/poses", headers=tech).json()
        rec["session"] = c.get(f"/api/v1/calibrations/{sid}", headers=tech).json()
        rec["measurements"] = c.get(f"/api/v1/calibrations/{sid}/measurements", headers=tech).json()
        rec["audit"], rec["verification"] = audit_entries(c, tech)
        rec["mode_after"] = c.get("/api/v1/mode", headers=tech).json()
        rec["robot_after"] = c.get("/api/v1/robot", headers=tech).json()
        rec["active_again"] = _request_active(c, surgeon)
    # A second server for the same robot on the same database, while the restarted one runs.
    second = ["serve", "--sim", "--port", str(free_port()), "--viewer-port", str(free_port()), "--data-dir", str(data)]
    rec["second_server"] = run_cli([*second, *(["--database-url", database_url] if database_url else [])])
    yield rec
    again.kill_group()  # not running on while the next backend's scenario does


# --------------------------------------------------------------------------------- the crash itself
def test_the_kill_hit_a_stream_in_flight(crash):
    acked = len(crash["acknowledged"]) - N_CAL
    assert acked >= KILL_AFTER_ACKS
    assert crash["unacknowledged"], "no request was in flight at the kill: the test did not crash mid-stream"
    assert not crash["other"], crash["other"][:3]  # nothing but 201 before the kill
    assert crash["threads_done"]


def test_active_was_reached_before_the_kill(crash):
    r = crash["active_response"]
    assert r.status_code == 200, r.text
    assert r.json()["mode"] == "active"


def test_the_tracking_worker_does_not_outlive_the_killed_server(crash):
    assert crash["group_gone"], "a child of the killed server (tracking worker) was still running after 15 s"


def test_restart_on_the_same_port_right_after_a_crash(crash):
    """The killed server's connections leave the port in TIME_WAIT for ~60 s; the service binds
    with SO_REUSEADDR (uvicorn does) and so must its own 'port in use' check."""
    ok, why = crash["same_port_restart"]
    assert ok, f"restart on the same port refused: {why}"


def test_a_second_server_for_the_same_robot_and_database_is_refused_in_one_line(crash):
    """One service per robot and database (the claim: an advisory lock on PostgreSQL, a file lock
    beside SQLite's file): a second one would chain the audit log from its own memory and every
    e-stop's entry would collide with the first one's. The killed server's claim did not outlive
    it (the restart above got it)."""
    proc = crash["second_server"]
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "is already served by another process" in lines[0], proc.stderr


# ----------------------------------------------------------------------------- what survived it
def test_every_acknowledged_pose_is_there_with_its_contents(crash):
    stored = {p["index"]: p for p in crash["poses"]}
    for answer, sent in crash["acknowledged"]:
        got = stored.get(answer["index"])
        assert got is not None, f"acknowledged pose {answer['index']} is lost"
        for k in POSE_KEYS:
            assert got[k] == sent[k], f"pose {answer['index']}: {k} differs from what was acknowledged"


def test_no_pose_is_half_written(crash):
    poses = crash["poses"]
    sent = {_key(p): p for _, p in crash["acknowledged"]} | {_key(p): p for p in crash["unacknowledged"]}
    acked = len(crash["acknowledged"])
    assert acked <= len(poses) <= acked + len(crash["unacknowledged"])
    assert [p["index"] for p in poses] == list(range(len(poses)))  # no gap, no duplicate
    assert len({_key(p) for p in poses}) == len(poses)  # each pose stored once
    for p in poses:
        PoseIn.model_validate({k: v for k, v in p.items() if k in PoseIn.model_fields})
        assert _key(p) in sent, f"pose {p['index']} is not one that was sent (torn or mixed write)"
    assert crash["session"]["pose_count"] == len(poses)
    ms = parse_measurements(crash["measurements"])  # the core's own validation of every pose
    assert len(ms.poses) == len(poses)


def test_the_audit_chain_verifies_across_the_crash(crash):
    v = crash["verification"]
    assert v["ok"], v
    assert v["entries"] == len(crash["audit"])
    restored = [e for e in crash["audit"] if e["actor"] == "system (restored on start)"]
    assert restored, "the restart did not log the restored calibration"


def test_the_restarted_server_is_in_standby_with_the_calibration_in_force(crash):
    assert crash["mode_after"]["mode"] == "standby"
    cal = crash["robot_after"]["calibration_in_force"]
    result = crash["result"]
    assert cal is not None, "the calibration in force was not restored"
    assert int(cal["result_id"]) == crash["activation"]["result_id"] == result["result_id"]
    np.testing.assert_allclose(cal["T_a"], result["T_a"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(cal["T_b"], result["T_b"], rtol=0, atol=1e-9)


def test_result_id_has_one_type_everywhere(crash):
    """``result_id`` is an integer in the answers of solve and activate; GET /robot's
    ``calibration_in_force.result_id`` names the same result and should be the same integer."""
    cal = crash["robot_after"]["calibration_in_force"]
    assert type(cal["result_id"]) is type(crash["activation"]["result_id"]), cal["result_id"]


def test_the_mode_at_the_kill_is_not_resumed(crash):
    """The modes before the crash are on disk (the audit), each entry starting where the one before
    ended; the new process did not take the last one over: its first entry starts from standby."""
    audit = crash["audit"]
    first_new = next(i for i, e in enumerate(audit) if e["actor"] == "system (restored on start)")
    assert audit[first_new]["from"] == "standby"
    for a, b in itertools.pairwise(audit):
        if b is audit[first_new]:
            continue
        assert b["from"] == a["to"], f"entry {b['seq']} starts from {b['from']}, the entry before ended in {a['to']}"


def test_active_can_be_entered_again_after_the_restart(crash):
    r = crash["active_again"]
    assert r.status_code == 200, r.text
    assert r.json()["mode"] == "active"
