"""Bad requests get the right 4xx with a useful message, and never a 500 (docs/service.md, "Errors").

404 unknown ids; 409 refused mode changes (the supervisor's reason) and conflicts; 422 malformed
JSON, wrong shapes, non-finite numbers, the core's limits, unknown fields, over-long arrays; 413
bodies over ``max_upload_bytes``. Every response of these tests also passes through
:class:`NoServerErrorClient` (< 500).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.api import schemas
from app.supervisor import TABLE, Event, Mode
from app.supervisor.table import IN_FAULT
from calib_core.errors import InputError
from calib_core.formats import MIN_POSES, as_array, default_robot, mean_position_error_mm

from .service_support import API, running_service, simulated_poses

pytestmark = pytest.mark.usefixtures("restore")

ROBOT = default_robot()
UNKNOWN = "00000000-0000-0000-0000-000000000000"
JSON = {"Content-Type": "application/json"}


def _raises(f, *args, **kw) -> str:
    """The core's message for a call that must fail."""
    with pytest.raises(InputError) as e:
        f(*args, **kw)
    return str(e.value)


@pytest.fixture(scope="module")
def sid(service) -> str:
    """A session with a dozen good poses (unsolved)."""
    return service.new_session(simulated_poses(12))


def _locs(r) -> list[list]:
    assert r.status_code == 422, r.text
    return [e["loc"] for e in r.json()["detail"]]


# -------------------------------------------------------------------------------------- 404
@pytest.mark.parametrize(
    ("method", "path"),
    [
        ("GET", "/calibrations/{u}"),
        ("DELETE", "/calibrations/{u}"),
        ("POST", "/calibrations/{u}/poses"),
        ("GET", "/calibrations/{u}/poses"),
        ("GET", "/calibrations/{u}/poses/0"),
        ("PATCH", "/calibrations/{u}/poses/0"),
        ("DELETE", "/calibrations/{u}/poses/0"),
        ("GET", "/calibrations/{u}/measurements"),
        ("GET", "/calibrations/{u}/observability"),
        ("GET", "/calibrations/{u}/next-pose"),
        ("POST", "/calibrations/{u}/solve"),
        ("GET", "/calibrations/{u}/result"),
        ("POST", "/calibrations/{u}/activate"),
    ],
)
def test_404_for_an_unknown_session(service, method, path):
    body = {"excluded": True} if method == "PATCH" else simulated_poses(3)[0] if path.endswith("/poses") else None
    r = service.client.request(method, API + path.format(u=UNKNOWN), headers=service.auth("admin"), json=body)
    assert r.status_code == 404, r.text
    assert UNKNOWN in r.json()["detail"]


@pytest.mark.parametrize("method", ["GET", "PATCH", "DELETE"])
def test_404_for_an_unknown_pose_index(service, sid, method):
    n = service.get(f"/calibrations/{sid}").json()["pose_count"]
    body = {"excluded": True} if method == "PATCH" else None
    for index in (n, 10_000, -1):
        r = service.client.request(
            method, f"{API}/calibrations/{sid}/poses/{index}", headers=service.auth("admin"), json=body
        )
        assert r.status_code == 404, r.text
        assert f"no pose {index}" in r.json()["detail"]
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == n


@pytest.mark.parametrize("method", ["GET", "DELETE"])
def test_404_for_an_unknown_region(service, method):
    r = service.client.request(method, f"{API}/regions/987654", headers=service.auth("admin"))
    assert r.status_code == 404 and r.json()["detail"] == "no region 987654"


@pytest.mark.parametrize("value", [2**63, -(2**63) - 1], ids=["2^63", "-2^63-1"])
def test_ids_beyond_64_bits_are_a_4xx_not_a_500(service, sid, value):
    """SQLite integers are 64-bit: an id outside that range cannot exist (404) or is invalid (422)."""
    for method, path in (
        ("GET", f"/regions/{value}"),
        ("DELETE", f"/regions/{value}"),
        ("GET", f"/calibrations/{sid}/poses/{value}"),
        ("PATCH", f"/calibrations/{sid}/poses/{value}"),
        ("DELETE", f"/calibrations/{sid}/poses/{value}"),
    ):
        body = {"excluded": True} if method == "PATCH" else None
        r = service.client.request(method, API + path, headers=service.auth("admin"), json=body)
        assert r.status_code in (404, 422), f"{method} {path}: {r.status_code} {r.text[:200]}"


@pytest.mark.parametrize("value", [2**31, 2**40], ids=["2^31", "2^40"])
def test_ids_beyond_32_bits_are_a_404_not_a_500(service, sid, value):
    """Ids and pose indices are 32-bit INTEGER columns on PostgreSQL: an id from 2**31 on cannot
    exist, and PostgreSQL refuses to compare one ("integer out of range": it was a 500 there)."""
    for method, path in (
        ("GET", f"/regions/{value}"),
        ("DELETE", f"/regions/{value}"),
        ("GET", f"/models/{value}"),
        ("GET", f"/registrations/{value}"),
        ("POST", f"/registrations/{value}/accept"),
        ("GET", f"/calibrations/{sid}/poses/{value}"),
        ("PATCH", f"/calibrations/{sid}/poses/{value}"),
        ("DELETE", f"/calibrations/{sid}/poses/{value}"),
    ):
        body = {"excluded": True} if method == "PATCH" else None
        r = service.client.request(method, API + path, headers=service.auth("admin"), json=body)
        assert r.status_code == 404, f"{method} {path}: {r.status_code} {r.text[:200]}"


def test_a_nul_character_in_a_name_or_an_id_is_a_4xx_not_a_500(service):
    """PostgreSQL's text holds no NUL character (SQLite's does): a name with one is refused (422),
    an id with one is no session's (404); both were 500s on PostgreSQL."""
    sphere = {"name": "a\x00b", "kind": "sphere", "params": {"centre": [0, 0, -5000], "radius": 1}}
    r = service.post("/regions", role="surgeon", json=sphere)
    assert r.status_code == 422 and "NUL" in r.text, r.text
    assert service.get("/regions").json() == []
    r = service.get("/calibrations/a%00b")
    assert r.status_code == 404, r.text
    n_models = len(service.get("/models").json())
    stl = service.get("/sim/patient.stl").content
    r = service.post("/models", role="surgeon", params={"filename": "fe\x00mur.stl"}, content=stl)
    assert r.status_code == 422 and "NUL" in r.text, r.text
    assert len(service.get("/models").json()) == n_models


def test_404_for_the_result_of_an_unsolved_session(service, sid):
    for r in (service.get(f"/calibrations/{sid}/result"), service.post(f"/calibrations/{sid}/activate")):
        assert r.status_code == 404 and "has not been solved" in r.json()["detail"]


def test_422_for_ids_of_the_wrong_type(service, sid):
    assert _locs(service.get(f"/calibrations/{sid}/poses/first")) == [["path", "index"]]
    assert _locs(service.get("/regions/abc")) == [["path", "rid"]]


# -------------------------------------------------------------------------------------- 409
def test_409_active_without_a_calibration_with_the_supervisors_reason(service):
    assert service.get("/robot").json()["calibration_in_force"] is None
    r = service.post("/mode", role="surgeon", json={"target": "active"})
    assert r.status_code == 409
    detail = r.json()["detail"]
    assert detail.startswith("refused: ") and "calibration_in_force" in detail
    # It is the supervisor's reason, as logged.
    entries = service.get("/audit", params={"limit": 1000}).json()["entries"]
    last = [e for e in entries if e["event"] == "request_active"][-1]
    assert last["reason"] == detail and last["accepted"] is False and last["guards"]["calibration_in_force"] is False
    assert service.mode() == "standby"


def test_409_reset_outside_fault(service):
    r = service.post("/mode/reset", role="technician")
    assert r.status_code == 409 and r.json()["detail"] == TABLE[Mode.STANDBY, Event.RESET].reason


def test_409_for_targets_that_are_not_requests(service):
    r = service.post("/mode", role="surgeon", json={"target": "fault"})
    assert r.status_code == 409 and "only by the emergency stop" in r.json()["detail"]
    r = service.post("/mode", role="surgeon", json={"target": "warp"})
    assert r.status_code == 409 and r.json()["detail"] == "unknown target mode 'warp'"
    assert service.mode() == "standby"


def test_409_in_fault_for_requests_and_takeover(service):
    assert service.post("/mode/estop").status_code == 200
    try:
        for target in ("standby", "calibrating", "active", "tele_surgical"):
            r = service.post("/mode", role="surgeon", json={"target": target})
            assert r.status_code == 409 and r.json()["detail"] == IN_FAULT
        r = service.post("/mode/takeover", role="surgeon")
        assert r.status_code == 409 and r.json()["detail"] == IN_FAULT
        assert service.mode() == "fault"
    finally:
        service.to_standby()


def test_409_capture_outside_calibrating(service, sid):
    r = service.post(f"/calibrations/{sid}/capture", role="technician")
    assert r.status_code == 409
    assert r.json()["detail"] == "capture moves the robot: request 'calibrating' first (mode is standby)"
    assert service.get("/robot").json()["moving"] is False


def test_409_activate_a_result_over_the_error_limit(service):
    """Poses with 30× the simulator's noise solve, but their mean error after calibration exceeds
    ``calibration_max_error_mm``: the result is refused and nothing is put in force."""
    noisy = service.new_session(simulated_poses(30, seed=2, lateral_mm=3.0, depth_mm=9.0))
    r = service.post(f"/calibrations/{noisy}/solve", role="technician")
    assert r.status_code == 200, r.text
    err, limit = mean_position_error_mm(r.json()), service.settings.calibration_max_error_mm
    assert err > limit, "the noisy data set must exceed the limit for this test"
    r = service.post(f"/calibrations/{noisy}/activate", role="technician")
    assert r.status_code == 409
    assert r.json()["detail"] == f"mean position error after calibration {err:.3f} mm exceeds the limit {limit} mm"
    assert service.get("/robot").json()["calibration_in_force"] is None


# -------------------------------------------------------------------------------------- 422
def test_422_malformed_json(service, sid):
    for body in (b'{"target": ', b"{target: 'standby'}", b"\xff\xfe", b""):
        r = service.client.post(API + "/mode", headers=service.auth("surgeon") | JSON, content=body)
        assert r.status_code == 422, (body, r.text)
    r = service.client.post(
        f"{API}/calibrations/{sid}/poses", headers=service.auth("admin") | JSON, content=b'{"q_serial": [1,'
    )
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "json_invalid"
    assert service.mode() == "standby"


def test_422_deeply_nested_json_is_refused_not_crashed(service):
    body = b"[" * 100_000 + b"]" * 100_000
    r = service.client.post(API + "/mode", headers=service.auth("surgeon") | JSON, content=body)
    assert r.status_code in (400, 422)


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_422_non_finite_numbers(service, sid, token):
    pose = simulated_poses(3)[0]
    q = ", ".join(str(v) for v in pose["q_serial"][1:])
    points = pose["points_camera"]
    text = f'{{"q_serial": [{token}, {q}], "q_parallel": {pose["q_parallel"]}, "points_camera": {points}}}'
    n = service.get(f"/calibrations/{sid}").json()["pose_count"]
    r = service.client.post(f"{API}/calibrations/{sid}/poses", headers=service.auth("admin") | JSON, content=text)
    assert _locs(r) == [["body", "q_serial", 0]] and r.json()["detail"][0]["type"] == "finite_number"
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == n
    region = f'{{"name": "n", "kind": "sphere", "params": {{"centre": [0, 0, 0], "radius": {token}}}}}'
    r = service.client.post(API + "/regions", headers=service.auth("admin") | JSON, content=region)
    assert r.status_code == 422, r.text
    nominal = "[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"
    bad = f"[[1,0,0,{token}],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"
    r = service.client.post(
        API + "/calibrations",
        headers=service.auth("admin") | JSON,
        content=f'{{"nominal": {{"T_a": {bad}, "T_b": {nominal}}}}}',
    )
    assert _locs(r) == [["body", "nominal", "T_a", 0, 3]]
    assert service.get("/regions").json() == []


def test_422_wrong_shapes(service, sid):
    pose = simulated_poses(3)[0]
    url = f"/calibrations/{sid}/poses"
    assert _locs(service.post(url, json=pose | {"q_parallel": [1.0, 2.0]})) == [["body", "q_parallel"]]
    locs = _locs(service.post(url, json=pose | {"points_camera": [[1.0, 2.0]] * 54}))
    assert locs and all(loc[:2] == ["body", "points_camera"] for loc in locs)
    assert _locs(service.post(url, json=pose | {"q_serial": "fast"})) == [["body", "q_serial"]]
    assert _locs(service.post(url, json=[pose])) == [["body"]]
    T = np.eye(4).tolist()
    assert _locs(service.post(url, json=pose | {"T_camera_platform": T[:3]})) == [["body", "T_camera_platform"]]
    # The schema takes 1 to 12 joints; the core knows this robot has 5, and says so.
    bad = pose | {"q_serial": pose["q_serial"][:4]}
    r = service.post(url, json=bad)
    assert r.status_code == 422 and r.json()["error"] == "InputError"
    assert r.json()["detail"] == _raises(as_array, bad["q_serial"], (ROBOT.serial.dof,), "pose.q_serial")
    # Points: the pattern has 54; 53 in pattern order cannot be matched.
    r = service.post(url, json=pose | {"points_camera": pose["points_camera"][:-1]})
    assert r.status_code == 422 and f"the pattern has {len(ROBOT.pattern)}" in r.json()["detail"]


def test_422_outside_the_joint_limits_and_stroke_with_the_cores_message(service, sid):
    pose = simulated_poses(3)[0]
    q = list(pose["q_serial"])
    q[2] = float(ROBOT.serial.limits[2, 1]) + 0.1
    r = service.post(f"/calibrations/{sid}/poses", role="technician", json=pose | {"q_serial": q})
    assert r.status_code == 422
    assert r.json()["detail"] == _raises(ROBOT.serial.check_limits, np.array(q), label="pose.q_serial")
    p = list(pose["q_parallel"])
    p[1] = ROBOT.parallel.stroke[1] + 5.0
    r = service.post(f"/calibrations/{sid}/poses", role="technician", json=pose | {"q_parallel": p})
    assert r.status_code == 422
    assert r.json()["detail"] == _raises(ROBOT.parallel.check_stroke, np.array(p), label="pose.q_parallel")


def test_422_too_few_poses_to_solve(service):
    few = service.new_session(simulated_poses(MIN_POSES - 1))
    r = service.post(f"/calibrations/{few}/solve", role="technician")
    assert r.status_code == 422
    assert r.json()["detail"] == f"the session has {MIN_POSES - 1} usable poses; at least {MIN_POSES} are needed"
    # Excluded poses do not count.
    enough = service.new_session(simulated_poses(MIN_POSES))
    assert service.patch(f"/calibrations/{enough}/poses/0", json={"excluded": True}).status_code == 200
    r = service.post(f"/calibrations/{enough}/solve", role="technician")
    assert r.status_code == 422 and f"has {MIN_POSES - 1} usable poses" in r.json()["detail"]
    assert service.get(f"/calibrations/{few}/result").status_code == 404


def test_422_unknown_fields(service, sid):
    pose = simulated_poses(3)[0]
    sphere = {"centre": [0, 0, 0], "radius": 1, "x": 0}
    cases = [
        ("POST", f"/calibrations/{sid}/poses", pose | {"colour": "red"}, ["body", "colour"]),
        ("PATCH", f"/calibrations/{sid}/poses/0", {"excluded": True, "why": "x"}, ["body", "why"]),
        ("POST", "/mode", {"target": "standby", "force": True}, ["body", "force"]),
        ("POST", "/mode/estop", {"reason": "x", "force": True}, ["body", "force"]),
        ("POST", "/calibrations", {"robt": {}}, ["body", "robt"]),
        ("POST", f"/calibrations/{sid}/solve", {"method": "points-ml", "iterations": 3}, ["body", "iterations"]),
        ("POST", "/regions", {"name": "s", "kind": "sphere", "params": sphere}, None),
    ]
    for method, path, body, loc in cases:
        r = service.client.request(method, API + path, headers=service.auth("admin"), json=body)
        assert r.status_code == 422, (path, r.text)
        if loc is not None:
            assert loc in _locs(r) and r.json()["detail"][0]["type"] == "extra_forbidden"
    assert service.mode() == "standby" and service.get("/regions").json() == []


def test_422_wrong_values(service, sid):
    assert _locs(service.post(f"/calibrations/{sid}/solve", json={"method": "magic"})) == [["body", "method"]]
    assert _locs(service.post(f"/calibrations/{sid}/solve", json={"robust": "l1"})) == [["body", "robust"]]
    assert _locs(service.post("/mode", json={"target": "x" * 33})) == [["body", "target"]]
    assert _locs(service.post("/mode", json={"target": "standby", "reason": "x" * 501})) == [["body", "reason"]]
    assert _locs(service.post("/mode", json={})) == [["body", "target"]]
    for params in ({"offset": -1}, {"limit": 0}, {"limit": 1001}, {"limit": "all"}):
        assert service.get("/audit", params=params).status_code == 422
    bad_regions = [
        {"name": "", "kind": "sphere", "params": {"centre": [0, 0, 0], "radius": 1}},
        {"name": "n" * 129, "kind": "sphere", "params": {"centre": [0, 0, 0], "radius": 1}},
        {"name": "r", "kind": "cone", "params": {}},
        {"name": "r", "kind": "sphere", "params": {"centre": [0, 0, 0], "radius": -1}},
        {"name": "r", "kind": "box", "params": {"centre": [0, 0, 0], "half_extents": [1, 0, 1]}},
        {"name": "r", "kind": "capsule", "params": {"a": [0, 0, 0], "radius": 1}},
        {"name": "r", "kind": "mesh", "params": {"vertices": [[0, 0, 0]] * 4, "faces": [[0, 1, 4]] * 4}},
        {"name": "r", "kind": "mesh", "params": {"vertices": [[0, 0, 0]] * 4, "faces": [[0, 1, -1]] * 4}},
    ]
    for region in bad_regions:
        assert service.post("/regions", json=region).status_code == 422, region
    assert service.get("/regions").json() == []


def test_422_the_cores_checks_of_a_session(service):
    r = service.post("/calibrations", json={"robot": {"serial": []}})
    assert r.status_code == 422 and r.json()["error"] == "InputError" and r.json()["detail"].startswith("robot")
    skew = np.eye(4)
    skew[0, 1] = 0.5
    r = service.post("/calibrations", json={"nominal": {"T_a": skew.tolist(), "T_b": np.eye(4).tolist()}})
    assert r.status_code == 422 and "nominal.T_a" in r.json()["detail"]


@pytest.mark.parametrize(
    ("field", "make"),
    [
        ("q_serial", lambda pose: [0.0] * (schemas.MAX_JOINTS + 1)),
        ("points_camera", lambda pose: [[1.0, 2.0, 900.0]] * (schemas.MAX_POINTS + 1)),
        ("points_covariance", lambda pose: [np.eye(3).tolist()] * (schemas.MAX_POINTS + 1)),
    ],
)
def test_422_arrays_over_the_limits(service, sid, field, make):
    pose = simulated_poses(3)[0]
    r = service.post(f"/calibrations/{sid}/poses", json=pose | {field: make(pose)})
    assert _locs(r) == [["body", field]] and r.json()["detail"][0]["type"] == "too_long"


def test_422_a_mesh_over_the_vertex_limit(service):
    n = schemas.MAX_MESH_VERTICES + 1
    text = (
        '{"name": "huge", "kind": "mesh", "params": {"vertices": ['
        + ",".join(["[0,0,0]"] * n)
        + '], "faces": [[0,1,2],[0,1,3],[0,2,3],[1,2,3]]}}'
    )
    assert len(text) < 16 * 1024 * 1024  # under the default body limit: it is the schema that refuses
    r = service.client.post(API + "/regions", headers=service.auth("admin") | JSON, content=text)
    assert r.status_code == 422 and "vertices" in r.json()["detail"][0]["loc"]
    assert service.get("/regions").json() == []


# -------------------------------------------------------------------------------------- 413
LIMIT = 2048


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A service with a 2 KiB body limit."""
    with running_service(tmp_path_factory.mktemp("small"), max_upload_bytes=LIMIT) as svc:
        yield svc


def test_413_for_a_body_over_the_limit(small):
    pose = simulated_poses(3)[0]
    assert len(json.dumps(pose)) > LIMIT  # 54 points
    sid = small.new_session()
    r = small.post(f"/calibrations/{sid}/poses", json=pose)
    assert r.status_code == 413
    assert r.json() == {"detail": f"request body over the limit of {LIMIT} bytes", "code": "body_too_large"}
    assert small.get(f"/calibrations/{sid}").json()["pose_count"] == 0
    # Under the limit: accepted.
    brief = {"q_serial": pose["q_serial"], "q_parallel": pose["q_parallel"], "T_camera_platform": np.eye(4).tolist()}
    assert small.post(f"/calibrations/{sid}/poses", json=brief).status_code == 201


def test_413_for_a_streamed_body_over_the_limit(small):
    """A chunked body (no Content-Length) over the limit is refused the same way ("streamed or not")."""

    def chunks():
        for _ in range(4):
            yield b" " * 2048

    r = small.client.post(API + "/mode", headers=small.auth("surgeon") | JSON, content=chunks())
    assert r.status_code == 413, f"{r.status_code} {r.text}"
    assert r.json() == {"detail": f"request body over the limit of {LIMIT} bytes", "code": "body_too_large"}


def test_a_capture_frame_without_a_measurable_board_is_409_not_422(service, sid):
    """A valid capture whose stereo pair shows no board (the board left the images, a hand in
    front) is a state of the world, not bad input: 409 ``board_not_measured``, nothing stored."""
    from app.errors import BoardNotMeasured, http_error
    from app.hardware import SimulatedImages

    rt = service.app.state.runtime
    capture = service.app.state.capture
    robot = rt.robot
    images = SimulatedImages(robot, rt.hardware.robot.T_a, rt.hardware.robot.T_b, rt.stereo, seed=1)
    q, p = (np.asarray(v) for v in rt.hardware.robot.joints())
    q_away = q.copy()
    q_away[0] = robot.serial.limits[0, 1]  # the base turned to its limit: the board leaves the images
    left, right = images.pair(q_away, p)
    assert left.std() == 0 and right.std() == 0  # nothing but the background
    from calib_core.vision.tracking import StereoFrame

    before = service.get(f"/calibrations/{sid}").json()["pose_count"]
    with pytest.raises(BoardNotMeasured) as info:
        capture._measure_and_store(sid, StereoFrame(left, right, 0.0), q_away, p)
    assert http_error(info.value) == (409, "board_not_measured")
    assert "no board" in str(info.value)
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == before
