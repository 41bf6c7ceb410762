"""Tasks and teleoperation through the service (contract §10, docs/motion.md): REST and the WebSocket.

One in-process service on stepped time for the module (``service_support``): its simulator's
robot, rendered camera, real tracking and supervisor advance together, so waits count the
service's own seconds. The true tool is ``GET /sim/truth``'s (admin). The tests leave the service
in standby without regions (the ``restore`` fixture); the calibration in force stays.
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import numpy as np
import pytest

from .service_support import API, Service, running_service

pytestmark = pytest.mark.usefixtures("restore")


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> Iterator[Service]:
    """The module's service, its stepped clock never faster than real time: the teleop watchdog's
    200 ms of the service's time stay 200 real ms for this client, which sends in real time (at the
    suite's default 4× speed-up they were 50 real ms, a race a loaded machine could lose). Still a
    real-time race in principle; the watchdog itself is tested on stepped time in
    tests/app/motion/test_controller.py."""
    with running_service(tmp_path_factory.mktemp("motion"), stepped_speedup=1.0) as svc:
        yield svc


def _tool(service) -> np.ndarray:
    """The tool as the camera tracks it now (camera frame, mm)."""
    return np.array(service.get("/tool").json()["position_mm"])


def _true_tool(service) -> np.ndarray:
    return np.array(service.get("/sim/truth", role="admin").json()["tool_tip_camera_mm"])


def _task(service, points, role: str = "surgeon", **extra):
    body = {"frame": "camera", "points": [list(map(float, p)) for p in points], "speed_mm_s": 5.0} | extra
    return service.post("/tasks", role=role, json=body)


def _detail(r) -> str:
    return json.dumps(r.json())


# ------------------------------------------------------------------------------- planning
def test_a_task_needs_a_calibration_in_force(service):
    assert service.get("/robot").json()["calibration_in_force"] is None
    tool = _tool(service)
    r = _task(service, [tool, tool + [5.0, 0.0, 0.0]])
    assert r.status_code == 409 and "calibration" in _detail(r), r.text


@pytest.fixture(scope="module")
def calibrated(service):
    """A calibration in force (``active`` and tasks need one)."""
    return service.calibrate()


def test_planning_refuses_what_cannot_be_run_with_the_reason(calibrated):
    service = calibrated
    tool = _tool(service)
    line = [tool + [0.0, 2.0, 0.0], tool + [6.0, 2.0, 0.0]]
    assert service.get("/registration").status_code == 404  # none in force in this module
    r = service.post("/tasks", role="surgeon", json={"frame": "model", "points": [p.tolist() for p in line]})
    assert r.status_code == 409 and "registration" in _detail(r), r.text
    r = _task(service, [tool, tool])
    assert r.status_code == 422 and "coincide" in _detail(r), r.text
    r = _task(service, [p + [5000.0, 0.0, 0.0] for p in line])
    assert r.status_code == 422, r.text
    for speed in (0.0, -1.0, 20.5):
        assert _task(service, line, speed_mm_s=speed).status_code == 422
    # A path point inside a region's margin: refused, naming the region.
    region = {
        "name": "artery",
        "kind": "sphere",
        "frame": "camera",
        "params": {"centre": (line[1] + [0.0, 0.0, 10.0]).tolist(), "radius": 5.0},
    }
    assert service.post("/regions", role="surgeon", json=region).status_code == 201
    r = _task(service, line)
    assert r.status_code == 422 and "artery" in _detail(r), r.text
    for reg in service.get("/regions").json():
        assert service.delete(f"/regions/{reg['id']}").status_code in (200, 204)
    # Planned, but started only in active.
    r = _task(service, line, name="later")
    assert r.status_code == 201, r.text
    task = r.json()
    assert task["state"] == "planned" and task["created_by"] == service.actor("surgeon")
    r = service.post(f"/tasks/{task['id']}/start", role="surgeon")
    assert r.status_code == 409 and "active" in _detail(r), r.text
    assert service.post(f"/tasks/{task['id']}/abort", role="surgeon").json()["state"] == "aborted"


# ------------------------------------------------------------------------------- running
def test_a_short_task_runs_to_done_with_its_tracking_error_and_trace(calibrated):
    service = calibrated
    service.wait_for(lambda: "active" in service.get("/mode").json()["allowed"], what="active allowed")
    assert service.post("/mode", role="surgeon", json={"target": "active"}).json()["mode"] == "active"
    tool = _tool(service)
    r = _task(service, [tool + [0.0, 2.0, 0.0], tool + [5.0, 2.0, 0.0]], name="short")
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    assert service.post(f"/tasks/{tid}/start", role="surgeon").json()["state"] == "running"
    done = service.wait_for(
        lambda: (t := service.get(f"/tasks/{tid}").json())["state"] in ("done", "aborted", "paused") and t,
        timeout_s=60.0,
        what="the task to end",
    )
    assert done["state"] == "done" and done["progress"] == 1.0, done
    err = done["tracking_error_mm"]
    assert err["samples"] > 0 and err["rms"] is not None and 0 <= err["rms"] <= err["max"] < 2.0, err
    assert np.linalg.norm(_true_tool(service) - np.array(done["path_camera"][-1])) < 1.0
    trace = service.get(f"/tasks/{tid}/trace").json()
    e = np.array(trace["error_mm"])
    assert len(trace["t"]) == len(trace["measured_mm"]) == len(trace["target_mm"]) == len(e) == err["samples"]
    np.testing.assert_allclose(np.linalg.norm(np.subtract(trace["measured_mm"], trace["target_mm"]), axis=1), e)
    assert np.sqrt(np.mean(e**2)) == pytest.approx(err["rms"]) and e.max() == pytest.approx(err["max"])
    assert np.all(np.diff(trace["t"]) > 0)
    assert service.get("/tasks").json()["tasks"][0]["id"] == tid  # newest first
    entries = service.get("/audit", params={"limit": 1000}).json()["entries"]
    mine = [(e["event"], e["actor"]) for e in entries if e["reason"].startswith(f"task {tid} ")]
    assert mine == [
        ("task_planned", service.actor("surgeon")),
        ("task_started", service.actor("surgeon")),
        ("task_done", "supervisor"),
    ], mine


# ------------------------------------------------------------------------------- teleoperation
def _settle(service, send, goal, *, what: str, tol: float = 0.3) -> np.ndarray:
    """Keep the teleop link alive (``send()`` a zero-delta message per poll) until the true tool is
    within ``tol`` of ``goal``; fail at once if the watchdog latched."""

    def there():
        status = send()
        assert status is None or "no teleop message" not in (status["hold_reason"] or ""), status
        tip = _true_tool(service)
        return tip.tolist() if np.linalg.norm(tip - goal) < tol else None

    return np.array(service.wait_for(there, timeout_s=10.0, what=what))


def test_teleop_through_rest_and_the_websocket_moves_the_true_tool_by_scale_times_the_hand(calibrated):
    service = calibrated
    assert service.post("/teleop", role="surgeon", json={"seq": 1, "deadman": True}).status_code == 409  # standby
    assert service.post("/mode/takeover", role="surgeon").json()["mode"] == "tele_surgical"
    service.wait_for(
        lambda: (
            service.get("/teleop").json()["hold_reason"] is None
            or "waiting" not in service.get("/teleop").json()["hold_reason"]
        ),
        what="the teleop servo's first frame",
    )
    seq = iter(range(1, 100_000))

    def post(delta=(0.0, 0.0, 0.0), **kw):
        body = {"seq": next(seq), "delta_mm": list(delta), "deadman": True} | kw
        r = service.post("/teleop", role="surgeon", json=body)
        assert r.status_code == 200, r.text
        return r.json()

    start = _true_tool(service)
    assert post()["engaged"]
    status = post((10.0, 0.0, -5.0))  # 2, 0, -1 mm of tool at the default scale 0.2
    assert status["scale"] == 0.2 and status["engaged"], status
    goal = start + 0.2 * np.array([10.0, 0.0, -5.0])
    _settle(service, post, goal, what="the tool at scale · delta (REST)")

    # PUT /teleop/scale: 409 engaged, 200 clutched.
    r = service.put("/teleop/scale", role="surgeon", json={"scale": 0.5})
    assert r.status_code == 409 and "clutch" in _detail(r), r.text
    assert post(clutch=True)["clutch"]
    r = service.put("/teleop/scale", role="surgeon", json={"scale": 0.5})
    assert r.status_code == 200 and r.json()["scale"] == 0.5, r.text

    # The WebSocket message moves it too (re-engaged at the new scale); a malformed one is refused.
    with service.client.websocket_connect(API + "/events", headers=service.auth("surgeon")) as ws:
        assert ws.receive_json()["type"] == "hello"

        def send(delta=(0.0, 0.0, 0.0), **kw):
            body = {"type": "teleop", "seq": next(seq), "delta_mm": list(delta), "deadman": True} | kw
            ws.send_text(json.dumps(body))

        here = _true_tool(service)
        send()  # unclutched: engages where the hand is
        send((0.0, 4.0, 0.0))
        _settle(service, send, here + [0.0, 2.0, 0.0], what="the tool at scale · delta (WebSocket)")
        bad = next(seq)
        ws.send_text(json.dumps({"type": "teleop", "seq": bad, "delta_mm": [1.0, 2.0], "deadman": True}))
        for _ in range(500):  # tool, mode, teleop events arrive meanwhile at ~10 Hz
            msg = ws.receive_json()
            if msg["type"] == "teleop_refused":
                break
        assert msg["type"] == "teleop_refused" and msg["seq"] == bad and "delta_mm" in msg["reason"], msg
        assert post(clutch=True)["clutch"]  # the scale back to the default for the module
        assert service.put("/teleop/scale", role="surgeon", json={"scale": 0.2}).status_code == 200
