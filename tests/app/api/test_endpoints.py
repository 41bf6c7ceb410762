"""Every endpoint's success path, with assertions on what it answers (contract §6, docs/service.md).

One service for the module; each test leaves it in ``standby`` without regions. Expected values
come from the code's own tables (PERMISSIONS, the state table), the shipped robot, or the
simulator's truth.
"""

from __future__ import annotations

import itertools
import math
from datetime import UTC, datetime

import numpy as np
import pytest

from app.auth import PERMISSIONS, ROLES
from app.supervisor import TABLE, Event, Mode
from app.supervisor.regions import Mesh, icosphere
from app.supervisor.supervisor import SupervisorConfig
from app.supervisor.table import REQUESTS
from calib_core.formats import default_robot, default_robot_description, mean_position_error_mm, parse_measurements
from calib_core.simulate import SimulationConfig

from .service_support import simulated_poses

pytestmark = pytest.mark.usefixtures("restore")

TRUTH = SimulationConfig()
ROBOT = default_robot()


def _iso(s: str) -> datetime:
    t = datetime.fromisoformat(s)
    assert t.tzinfo is not None, f"{s} has no time zone"
    return t


# ------------------------------------------------------------------------------------ basics
def test_health_needs_no_token(service):
    r = service.client.get("/api/v1/health")
    assert r.status_code == 200 and r.json() == {"status": "ok"}


def test_roles_serves_the_permissions_table(service):
    r = service.get("/roles")
    assert r.status_code == 200
    assert r.json() == {action: sorted(roles) for action, roles in PERMISSIONS.items()}


@pytest.mark.parametrize("role", ROLES)
def test_me_names_the_role_and_its_actions(service, role):
    r = service.get("/me", role=role)
    assert r.status_code == 200
    body = r.json()
    assert body["role"] == role and body["label"] == f"test-{role}"
    assert body["may"] == sorted(a for a, roles in PERMISSIONS.items() if role in roles)


def test_robot_reports_the_simulated_robot_within_its_limits(service):
    body = service.get("/robot").json()
    assert body["simulated"] is True
    assert body["robot_id"] == service.settings.robot_id
    assert body["description"] == default_robot_description()
    q, p = np.array(body["q_serial"]), np.array(body["q_parallel"])
    assert q.shape == (ROBOT.serial.dof,) and p.shape == (3,)
    lim = ROBOT.serial.limits
    assert np.all(q >= lim[:, 0]) and np.all(q <= lim[:, 1])
    lo, hi = ROBOT.parallel.stroke
    assert np.all(p >= lo) and np.all(p <= hi)
    assert body["moving"] is False
    assert body["calibration_in_force"] is None  # a new database: nothing activated yet


def test_tool_is_tracked_where_the_simulator_puts_it(service):
    """The tracked tool point agrees with the simulator's truth within the supervisor's own
    camera-vs-kinematics tolerance (the robot stands still)."""
    body = service.get("/robot").json()
    q, p = np.array(body["q_serial"]), np.array(body["q_parallel"])
    T = ROBOT.forward(q, p, TRUTH.T_a, TRUTH.T_b)
    truth = T[:3, :3] @ ROBOT.tool_point + T[:3, 3]
    tool = service.get("/tool").json()
    assert tool["tracking_fresh"] is True
    assert 0 <= tool["pose_age_s"] <= SupervisorConfig().max_pose_age_s
    err = np.linalg.norm(np.array(tool["position_mm"]) - truth)
    assert err < SupervisorConfig().consistency_tolerance_mm, f"tracked tool {err:.3f} mm from the truth"
    # No regions: nothing near, low risk, full speed.
    assert tool["nearest_region"] is None and tool["distance_mm"] is None
    assert tool["risk"] == "low"
    assert tool["speed_limit_mm_s"] == SupervisorConfig().margins.max_speed_mm_s


# -------------------------------------------------------------------------------------- mode
def _open(service, target: str) -> dict:
    """GET /mode once ``target`` is allowed (its guards hold: e.g. a fresh tracked pose)."""

    def mode():
        m = service.get("/mode").json()
        return m if target in m["allowed"] else None

    return service.wait_for(mode, what=f"{target} to be allowed")


def test_get_mode_has_mode_since_reason_allowed(service):
    before = datetime.now(UTC)
    body = _open(service, "calibrating")
    assert {"mode", "since", "reason", "allowed"} <= set(body)
    assert body["mode"] == Mode.STANDBY.value
    assert _iso(body["since"]) <= before  # entered before this request
    assert isinstance(body["reason"], str) and body["reason"]
    # Standby: calibrating is open (tracking fresh, hands off, no alarm); active needs a calibration
    # (none in force), tele-surgical the handles (not engaged).
    assert set(body["allowed"]) <= {m.value for m in REQUESTS}
    assert "calibrating" in body["allowed"]
    assert "active" not in body["allowed"] and "tele_surgical" not in body["allowed"]
    assert body["alarms"] == [] and body["handles_engaged"] is False


def test_post_mode_takes_a_request_and_reports_the_table_reason(service):
    r = service.post("/mode", role="surgeon", json={"target": "standby"})
    assert r.status_code == 200
    assert r.json()["mode"] == "standby"
    assert r.json()["reason"] == TABLE[Mode.STANDBY, Event.REQUEST_STANDBY].reason

    _open(service, "calibrating")
    r = service.post("/mode", role="surgeon", json={"target": "calibrating", "reason": "test run"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["mode"] == "calibrating"
    assert body["reason"] == f"{TABLE[Mode.STANDBY, Event.REQUEST_CALIBRATING].reason} (test run)"
    assert service.get("/mode").json()["mode"] == "calibrating"
    since_calibrating = _iso(service.get("/mode").json()["since"])

    r = service.post("/mode", role="surgeon", json={"target": "standby"})
    assert r.status_code == 200
    assert r.json()["mode"] == "standby"
    assert r.json()["reason"] == TABLE[Mode.CALIBRATING, Event.REQUEST_STANDBY].reason
    assert _iso(service.get("/mode").json()["since"]) >= since_calibrating


def test_estop_latches_fault_reset_returns_to_standby_and_acknowledge_clears_alarms(service):
    r = service.post("/mode/estop", role="observer", json={"reason": "test"})
    assert r.status_code == 200
    body = r.json()
    assert body["mode"] == "fault"
    assert body["reason"] == f"{TABLE[Mode.STANDBY, Event.ESTOP].reason} (test)"
    assert [a["name"] for a in body["alarms"]] == ["estop"] and body["alarms"][0]["priority"] == "high"
    assert service.get("/mode").json()["allowed"] == []  # every request is refused in fault

    r = service.post("/mode/estop", role="observer")  # latched again: accepted, stays
    assert r.status_code == 200 and r.json()["mode"] == "fault"

    r = service.post("/mode/reset", role="technician")
    assert r.status_code == 200
    assert r.json()["mode"] == "standby"
    assert r.json()["reason"] == TABLE[Mode.FAULT, Event.RESET].reason
    # The unacknowledged high-priority alarm still blocks calibrating (no_unacknowledged_alarm).
    mode = service.get("/mode").json()
    assert [a["name"] for a in mode["alarms"]] == ["estop"]
    assert "calibrating" not in mode["allowed"]

    r = service.post("/alarms/acknowledge", role="technician")
    assert r.status_code == 200
    assert r.json()["alarms"] == [] and r.json()["reason"] == TABLE[Mode.STANDBY, Event.ALARM_ACKNOWLEDGED].reason
    _open(service, "calibrating")


def test_takeover_and_release(service):
    r = service.post("/mode/takeover", role="surgeon")
    assert r.status_code == 200
    body = r.json()
    assert body["mode"] == "tele_surgical" and body["handles_engaged"] is True
    assert body["reason"] == TABLE[Mode.STANDBY, Event.TAKEOVER].reason
    # The handles' heartbeat keeps it there (the tick loop beats every 20 ms).
    service.wait_for(lambda: service.get("/tool").json()["tracking_fresh"], what="ticks")
    assert service.mode() == "tele_surgical"

    r = service.post("/mode/release", role="surgeon")
    assert r.status_code == 200
    body = r.json()
    assert body["mode"] == "standby" and body["handles_engaged"] is False
    assert body["reason"] == TABLE[Mode.TELE_SURGICAL, Event.HANDLES_RELEASED].reason
    assert "handles_released" in [a["name"] for a in body["alarms"]]
    service.to_standby()


class _HandlesTickedOnLetGo:
    """The simulated handles, with the supervisor ticking the moment they are let go: the worst
    interleaving of the tick thread with a ``POST /mode/release`` (it happened on a busy CI machine)."""

    def __init__(self, handles, supervisor) -> None:
        self._handles, self._supervisor = handles, supervisor

    def heartbeat(self):
        return self._handles.heartbeat()

    @property
    def engaged(self) -> bool:
        return self._handles.engaged

    @engaged.setter
    def engaged(self, value: bool) -> None:
        self._handles.engaged = value
        if not value:  # what the tick loop does: read the heartbeat, then tick
            self._supervisor.observe_handles(*self.heartbeat())
            self._supervisor.tick()


def test_a_release_is_the_surgeons_even_when_a_tick_runs_in_between(service, restore):
    rt = service.app.state.runtime
    before = service.get("/audit").json()["total"]
    assert service.post("/mode/takeover", role="surgeon").json()["mode"] == "tele_surgical"
    real = rt.hardware.handles
    rt.hardware.handles = _HandlesTickedOnLetGo(real, rt.supervisor)
    try:
        r = service.post("/mode/release", role="surgeon")
    finally:
        rt.hardware.handles = real
    assert r.status_code == 200 and r.json()["mode"] == "standby"
    entries = service.get("/audit", params={"offset": before}).json()["entries"]
    released = [e for e in entries if e["event"] == "handles_released" and e["from"] == "tele_surgical"]
    assert [e["actor"] for e in released] == [service.actor("surgeon")], entries


def test_mode_graph_is_the_complete_state_table(service):
    body = service.get("/mode/graph").json()
    table = body["table"]
    assert table["modes"] == [m.value for m in Mode]
    assert table["events"] == [e.value for e in Event]
    rules = table["rules"]
    assert len(rules) == len(Mode) * len(Event)
    pairs = {(r["mode"], r["event"]) for r in rules}
    assert pairs == {(m.value, e.value) for m in Mode for e in Event}
    for r in rules:
        rule = TABLE[Mode(r["mode"]), Event(r["event"])]
        assert r["kind"] == rule.kind
        assert r["target"] == (rule.target.value if rule.target else None)
        assert r["guards"] == list(rule.guards)
    dot = body["dot"]
    assert dot.startswith("digraph") and dot.rstrip().endswith("}")
    for (m, _), rule in TABLE.items():
        if rule.kind == "transition":
            assert f"  {m.value} -> {rule.target.value} [" in dot


def test_audit_verifies_pages_and_records_the_actor(service):
    r = service.post("/mode", role="surgeon", json={"target": "standby", "reason": "audit test"})
    assert r.status_code == 200
    body = service.get("/audit", params={"limit": 1000}).json()
    assert body["verification"] == {"ok": True, "entries": body["total"], "first_bad": None, "reason": ""}
    entries = body["entries"]
    assert len(entries) == body["total"] <= 1000
    assert [e["seq"] for e in entries] == list(range(len(entries)))
    assert entries[0]["event"] and entries[0]["prev_hash"] == "0" * 64
    for a, b in itertools.pairwise(entries):
        assert b["prev_hash"] == a["hash"]
    mine = [e for e in entries if e["event"] == "request_standby" and "audit test" in e["reason"]]
    assert mine and mine[-1]["actor"] == service.actor("surgeon") and mine[-1]["accepted"] is True
    # Paging: the same entries, oldest first.
    page = service.get("/audit", params={"offset": 1, "limit": 2}).json()
    assert page["entries"] == entries[1:3] and page["total"] >= body["total"]


# ------------------------------------------------------------------------------ calibrations
def test_calibration_session_lifecycle(service, measurements_validator, result_validator):
    r = service.post("/calibrations", role="technician")
    assert r.status_code == 201
    session = r.json()
    sid = session["id"]
    assert session["pose_count"] == 0 and session["excluded_count"] == 0
    assert session["created_by"] == service.actor("technician")
    assert session["robot"] == default_robot_description()
    assert session["nominal"] == {"T_a": TRUTH.nominal[0].tolist(), "T_b": TRUTH.nominal[1].tolist()}
    assert sid in [s["id"] for s in service.get("/calibrations").json()]
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == 0
    assert service.get(f"/calibrations/{sid}/observability").json() == {"poses": 0, "condition_number": None}

    poses = simulated_poses(14)
    for i, pose in enumerate(poses):
        r = service.post(f"/calibrations/{sid}/poses", role="technician", json=pose)
        assert r.status_code == 201, r.text
        assert r.json()["index"] == i and r.json()["source"] == "api"
        assert service.get(f"/calibrations/{sid}").json()["pose_count"] == i + 1

    listed = service.get(f"/calibrations/{sid}/poses").json()
    assert [p["index"] for p in listed] == list(range(len(poses)))
    assert listed[3]["q_serial"] == poses[3]["q_serial"] and listed[3]["points_camera"] == poses[3]["points_camera"]
    brief = service.get(f"/calibrations/{sid}/poses", params={"full": False}).json()
    assert "points_camera" not in brief[0] and brief[0]["q_serial"] == poses[0]["q_serial"]
    one = service.get(f"/calibrations/{sid}/poses/5").json()
    assert one["index"] == 5 and one["q_parallel"] == poses[5]["q_parallel"] and one["excluded"] is False

    # Excluding a pose keeps it stored but leaves it out of the export.
    r = service.patch(f"/calibrations/{sid}/poses/2", role="technician", json={"excluded": True})
    assert r.status_code == 200 and r.json()["excluded"] is True
    assert service.get(f"/calibrations/{sid}").json()["excluded_count"] == 1
    meas = service.get(f"/calibrations/{sid}/measurements").json()
    assert len(meas["poses"]) == len(poses) - 1
    assert poses[2]["q_serial"] not in [p["q_serial"] for p in meas["poses"]]
    assert service.patch(f"/calibrations/{sid}/poses/2", role="technician", json={"excluded": False}).status_code == 200

    # Deleting one removes it.
    assert service.delete(f"/calibrations/{sid}/poses/13", role="technician").status_code == 204
    assert service.get(f"/calibrations/{sid}/poses/13").status_code == 404
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == 13
    kept = poses[:13]

    # The export is a valid measurement file that the core reads back.
    meas = service.get(f"/calibrations/{sid}/measurements").json()
    errors = sorted(measurements_validator.iter_errors(meas), key=str)
    assert not errors, errors[0].message
    ms = parse_measurements(meas)
    assert len(ms.poses) == len(kept)
    np.testing.assert_array_equal([p.q_serial for p in ms.poses], [p["q_serial"] for p in kept])
    np.testing.assert_array_equal([p.points_camera for p in ms.poses], [p["points_camera"] for p in kept])
    np.testing.assert_array_equal(ms.nominal[0], TRUTH.nominal[0])

    obs = service.get(f"/calibrations/{sid}/observability").json()
    assert obs["poses"] == len(kept)
    assert obs["condition_number"] is not None and math.isfinite(obs["condition_number"])
    assert obs["condition_number"] >= 1

    nxt = service.get(f"/calibrations/{sid}/next-pose").json()
    q, p = np.array(nxt["q_serial"]), np.array(nxt["q_parallel"])
    ROBOT.serial.check_limits(q)
    ROBOT.parallel.check_stroke(p)
    assert nxt["poses"] == len(kept) and nxt["candidates"] > 0 and nxt["information_gain"] > 0

    # Solve: a result file (contract §3) near the simulator's truth.
    r = service.post(f"/calibrations/{sid}/solve", role="technician", json={"method": "points-ml"})
    assert r.status_code == 200, r.text
    result = r.json()
    errors = sorted(result_validator.iter_errors(result), key=str)
    assert not errors, errors[0].message
    assert result["converged"] is True and result["pose_indices"] == list(range(13))
    for got, truth in ((result["T_a"], TRUTH.T_a), (result["T_b"], TRUTH.T_b)):
        dt = np.linalg.norm(np.array(got)[:3, 3] - truth[:3, 3])
        assert dt < 0.5, f"translation {dt:.3f} mm from the truth (13 poses, 0.1/0.3 mm noise)"
    stored = service.get(f"/calibrations/{sid}/result").json()
    assert stored["T_a"] == result["T_a"] and stored["pose_indices"] == result["pose_indices"]

    # Activate: in force, reported by /robot, and active becomes reachable.
    r = service.post(f"/calibrations/{sid}/activate", role="technician")
    assert r.status_code == 200, r.text
    act = r.json()
    assert act["result_id"] == result["result_id"]
    assert act["error_mm"] == pytest.approx(mean_position_error_mm(result))
    assert act["error_mm"] <= service.settings.calibration_max_error_mm
    assert _iso(act["activated_at"]) <= datetime.now(UTC)
    in_force = service.get("/robot").json()["calibration_in_force"]
    assert str(in_force["result_id"]) == str(result["result_id"]) and in_force["T_a"] == result["T_a"]
    _open(service, "active")

    r = service.post("/mode", role="surgeon", json={"target": "active"})
    assert r.status_code == 200, r.text
    assert r.json()["mode"] == "active"
    service.to_standby()

    # The session in force cannot be deleted; another one can.
    r = service.delete(f"/calibrations/{sid}", role="technician")
    assert r.status_code == 409 and "in force" in r.json()["detail"]
    other = service.new_session(simulated_poses(3))
    assert service.delete(f"/calibrations/{other}", role="technician").status_code == 204
    assert service.get(f"/calibrations/{other}").status_code == 404
    assert other not in [s["id"] for s in service.get("/calibrations").json()]


# ----------------------------------------------------------------------------------- regions
def _tool(service) -> np.ndarray:
    return np.array(service.get("/tool").json()["position_mm"])


def _wait_nearest(service, name: str) -> dict:
    return service.wait_for(
        lambda: (t := service.get("/tool").json())["nearest_region"] == name and t, what=f"nearest region {name}"
    )


def test_regions_crud_changes_the_tools_nearest_region_and_distance(service):
    p = _tool(service)
    # A sphere 100 mm away along z, radius 30: the tool is 70 mm from its surface.
    sphere = {"name": "far sphere", "kind": "sphere", "params": {"centre": (p + [0, 0, 100]).tolist(), "radius": 30}}
    r = service.post("/regions", role="surgeon", json=sphere)
    assert r.status_code == 201, r.text
    s_id = r.json()["id"]
    assert r.json()["params"] == sphere["params"] and r.json()["kind"] == "sphere"
    tool = _wait_nearest(service, "far sphere")
    expected = np.linalg.norm(np.array(tool["position_mm"]) - sphere["params"]["centre"]) - 30
    assert tool["distance_mm"] == pytest.approx(expected, abs=0.5)  # jitter of the tracked pose
    assert tool["risk"] == "low"

    # A box 40 mm away (along y, half extent 10): now the nearest.
    box = {
        "name": "box",
        "kind": "box",
        "params": {"centre": (p + [0, 50, 0]).tolist(), "half_extents": [10, 10, 10]},
    }
    r = service.post("/regions", role="surgeon", json=box)
    assert r.status_code == 201, r.text
    b_id = r.json()["id"]
    tool = _wait_nearest(service, "box")
    assert tool["distance_mm"] == pytest.approx(40, abs=0.5)

    # A mesh (icosphere) around the tool: inside, negative distance, high risk.
    ico = icosphere(p, 15.0, 1)
    mesh = {
        "name": "around",
        "kind": "mesh",
        "params": {"vertices": ico.vertices.tolist(), "faces": ico.faces.tolist()},
    }
    r = service.post("/regions", role="surgeon", json=mesh)
    assert r.status_code == 201, r.text
    m_id = r.json()["id"]
    tool = _wait_nearest(service, "around")
    here = np.array(tool["position_mm"])
    assert tool["distance_mm"] == pytest.approx(Mesh(ico.vertices, ico.faces).distance(here), abs=0.5)
    assert tool["distance_mm"] < 0 and tool["risk"] == "high"
    assert tool["speed_limit_mm_s"] == 0
    # Active is refused while the tool is not clear of the regions (a calibration is in force
    # from the lifecycle test when run in order; either way clear_of_regions is named).
    r = service.post("/mode", role="surgeon", json={"target": "active"})
    assert r.status_code == 409 and "clear_of_regions" in r.json()["detail"]

    # A capsule, listed, fetched, deleted.
    cap = {"name": "cap", "kind": "capsule", "params": {"a": [0, 0, 5000], "b": [0, 100, 5000], "radius": 5}}
    r = service.post("/regions", role="admin", json=cap)
    assert r.status_code == 201
    c_id = r.json()["id"]
    listed = service.get("/regions").json()
    assert [x["id"] for x in listed] == [s_id, b_id, m_id, c_id]
    assert [x["name"] for x in listed] == ["far sphere", "box", "around", "cap"]
    got = service.get(f"/regions/{b_id}").json()
    assert got["params"] == box["params"] and got["kind"] == "box" and got["name"] == "box"

    for rid, nearest_after in ((m_id, "box"), (b_id, "far sphere")):
        assert service.delete(f"/regions/{rid}", role="surgeon").status_code == 204
        assert service.get(f"/regions/{rid}").status_code == 404
        _wait_nearest(service, nearest_after)
    for rid in (s_id, c_id):
        assert service.delete(f"/regions/{rid}", role="surgeon").status_code == 204
    assert service.get("/regions").json() == []
    tool = _wait_nearest(service, None)
    assert tool["distance_mm"] is None and tool["risk"] == "low"
    service.to_standby()


# ------------------------------------------------------------------------- found bugs (keep)
def test_the_stored_result_keeps_its_result_id(service):
    """GET …/result is "the latest result": the same document the solve answered, result_id included."""
    sid = service.new_session(simulated_poses(5))
    solved = service.post(f"/calibrations/{sid}/solve", role="technician").json()
    stored = service.get(f"/calibrations/{sid}/result").json()
    assert set(stored) == set(solved), f"missing from the stored result: {sorted(set(solved) - set(stored))}"
    assert stored["result_id"] == solved["result_id"]


def test_the_calibration_in_force_has_the_id_activate_answered(service):
    """/robot's calibration_in_force.result_id is the same JSON value (type included) as the
    result_id of the solve and the activate."""
    sid = service.new_session(simulated_poses(14))
    solved = service.post(f"/calibrations/{sid}/solve", role="technician").json()
    act = service.post(f"/calibrations/{sid}/activate", role="technician").json()
    assert act["result_id"] == solved["result_id"]
    assert service.get("/robot").json()["calibration_in_force"]["result_id"] == act["result_id"]


def test_timestamps_carry_a_time_zone_and_agree_between_create_and_get(service):
    """/mode's ``since`` is UTC with an offset; so must be every created_at, and a POST and the GET
    of the same object must give the same instant."""
    r = service.post("/calibrations", role="technician")
    sid, created = r.json()["id"], r.json()["created_at"]
    assert _iso(created)
    got = service.get(f"/calibrations/{sid}").json()["created_at"]
    assert _iso(got) == _iso(created)
    pose = service.post(f"/calibrations/{sid}/poses", role="technician", json=simulated_poses(3)[0]).json()
    assert _iso(service.get(f"/calibrations/{sid}/poses/0").json()["created_at"]) == _iso(pose["created_at"])
    region = {"name": "tz", "kind": "sphere", "params": {"centre": [0, 0, 9000], "radius": 1}}
    r = service.post("/regions", role="surgeon", json=region)
    rid = r.json()["id"]
    try:
        assert _iso(service.get(f"/regions/{rid}").json()["created_at"]) == _iso(r.json()["created_at"])
    finally:
        service.delete(f"/regions/{rid}", role="surgeon")


def test_regions_created_at_once_are_all_in_force(service):
    """Creates racing each other: every stored region is the supervisor's (none stored but left
    unenforced because an older snapshot of the list was put in force last)."""
    from concurrent.futures import ThreadPoolExecutor

    p = _tool(service)

    def create(i: int):
        body = {
            "name": f"racing {i}",
            "kind": "sphere",
            "params": {"centre": (p + [0, 0, 300 + 5 * i]).tolist(), "radius": 1},
        }
        return service.post("/regions", role="surgeon", json=body)

    with ThreadPoolExecutor(8) as pool:
        answers = list(pool.map(create, range(24)))
    try:
        assert all(r.status_code == 201 for r in answers), [r.text for r in answers if r.status_code != 201]
        stored = {r["name"] for r in service.get("/regions").json()}
        assert stored == {f"racing {i}" for i in range(24)}
        assert {r.name for r in service.app.state.runtime.supervisor.regions} == stored
    finally:
        for r in answers:
            if r.status_code == 201:
                service.delete(f"/regions/{r.json()['id']}", role="surgeon")
