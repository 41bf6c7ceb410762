"""Registration inspection, the review before activation, the camera preview and the viewer
selection (docs/service.md, "Dashboard endpoints")."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from calib_core.formats import default_robot

from .service_support import API, simulated_poses

pytestmark = pytest.mark.usefixtures("restore")
ROBOT = default_robot()


def _predicted(pose: dict, result: dict) -> np.ndarray:
    T = ROBOT.forward(pose["q_serial"], pose["q_parallel"], np.array(result["T_a"]), np.array(result["T_b"]))
    return ROBOT.pattern_in_camera(T)


def test_inspection_before_and_after_a_solve(service):
    poses = simulated_poses(12)
    bad = dict(poses[4], points_camera=(np.array(poses[4]["points_camera"]) + [0, 0, 2.0]).tolist())
    sid = service.new_session([*poses[:4], bad, *poses[5:]])

    r = service.get(f"/calibrations/{sid}/inspection")
    assert r.status_code == 200, r.text
    before = r.json()
    assert before["source"] == "quick estimate from 12 poses"
    assert before["tool_tip"] is None  # no result yet: no covariance to propagate
    assert [p["index"] for p in before["poses"]] == list(range(12))
    assert before["statistics"]["worst_pose"] == 4  # the pose moved 2 mm in depth
    # The same estimate, the same observability as its own endpoint (the page asks only once).
    assert before["observability"] == service.get(f"/calibrations/{sid}/observability").json()

    service.patch(f"/calibrations/{sid}/poses/4", role="technician", json={"excluded": True})
    result = service.post(f"/calibrations/{sid}/solve", role="technician").json()
    after = service.get(f"/calibrations/{sid}/inspection").json()
    assert after["source"] == f"result {result['result_id']}"
    stats = after["statistics"]
    assert stats["poses"] == 11 and stats["corners"] == 11 * len(ROBOT.pattern)
    # The used poses' corners at the result, recomputed here: the same RMS.
    d = np.concatenate(
        [
            np.linalg.norm(np.array(p["points_camera"]) - _predicted(p, result), axis=1)
            for i, p in enumerate(poses)
            if i != 4
        ]
    )
    assert stats["rms_mm"] == pytest.approx(float(np.sqrt(np.mean(d**2))), rel=1e-9)
    assert 0.05 < stats["rms_mm"] < 0.5  # 0.1 / 0.3 mm simulated noise
    excluded = next(p for p in after["poses"] if p["index"] == 4)
    assert excluded["excluded"] is True and excluded["rms_mm"] > 1.5  # shown, not counted

    tip = after["tool_tip"]
    assert tip["result_id"] == result["result_id"]
    sigma = np.array(tip["sigma_mm"])
    assert np.all(sigma > 0)
    assert tip["rms_mm"] < 0.2 and tip["bound95_mm"] > np.max(sigma)
    q, p = (np.array(v) for v in (service.get("/robot").json()[k] for k in ("q_serial", "q_parallel")))
    expected = ROBOT.tool_in_camera(q, p, np.array(result["T_a"]), np.array(result["T_b"]))
    assert np.allclose(tip["position_mm"], expected, atol=0.5)  # the robot moves a little between the calls


def test_pose_corners_are_the_stored_points_and_the_prediction(service):
    poses = simulated_poses(8, seed=4)
    sid = service.new_session(poses)
    assert service.get(f"/calibrations/{sid}").json()["latest_result_id"] is None
    result = service.post(f"/calibrations/{sid}/solve", role="technician").json()
    assert service.get(f"/calibrations/{sid}").json()["latest_result_id"] == result["result_id"]
    c = service.get(f"/calibrations/{sid}/poses/3/corners").json()
    assert c["source"] == f"result {result['result_id']}"
    assert np.array_equal(c["measured_mm"], poses[3]["points_camera"])
    assert np.allclose(c["predicted_mm"], _predicted(poses[3], result), atol=1e-9)
    d = np.linalg.norm(np.array(c["measured_mm"]) - np.array(c["predicted_mm"]), axis=1)
    assert np.allclose(c["residual_mm"], d) and c["max_mm"] == pytest.approx(d.max())
    assert service.get(f"/calibrations/{sid}/poses/99/corners").status_code == 404
    assert service.get(f"/calibrations/{sid}/poses/-1/corners").status_code == 404


def test_unordered_points_are_paired_with_their_predicted_corners(service):
    poses = simulated_poses(8, seed=5)
    shuffled = dict(poses[2], points_camera=poses[2]["points_camera"][::-1], ordered=False)
    sid = service.new_session([*poses[:2], shuffled, *poses[3:]])
    service.post(f"/calibrations/{sid}/solve", role="technician")
    c = service.get(f"/calibrations/{sid}/poses/2/corners").json()
    assert c["max_mm"] < 2.0  # not the board's size: each point met its own corner
    assert sorted(map(tuple, c["measured_mm"])) == sorted(map(tuple, poses[2]["points_camera"]))


def test_unordered_points_fewer_than_the_corners_are_paired_too(service):
    poses = simulated_poses(8, seed=9)
    partial = dict(poses[1], points_camera=poses[1]["points_camera"][10:50][::-1], ordered=False)
    sid = service.new_session([poses[0], partial, *poses[2:]])
    c = service.get(f"/calibrations/{sid}/poses/1/corners").json()
    assert len(c["measured_mm"]) == len(c["predicted_mm"]) == 40 and c["max_mm"] < 2.0
    row = next(p for p in service.get(f"/calibrations/{sid}/inspection").json()["poses"] if p["index"] == 1)
    assert row["max_mm"] == pytest.approx(c["max_mm"])


def test_review_names_outliers_by_the_sessions_pose_index(service):
    poses = simulated_poses(12, seed=10)
    moved = dict(poses[7], points_camera=(np.array(poses[7]["points_camera"]) + [1.5, 0, 4.0]).tolist())
    sid = service.new_session([*poses[:7], moved, *poses[8:]])
    service.patch(f"/calibrations/{sid}/poses/0", role="technician", json={"excluded": True})
    result = service.post(f"/calibrations/{sid}/solve", role="technician").json()
    assert [o["pose"] for o in result["outlier_poses"]] == [6]  # the solved file lacks pose 0
    outliers = next(c for c in service.get(f"/calibrations/{sid}/review").json()["checks"] if c["id"] == "outliers")
    assert outliers["value"] == [7] and outliers["passed"] is False


def test_review_agrees_with_activate(service):
    good = service.new_session(simulated_poses(12))
    service.post(f"/calibrations/{good}/solve", role="technician")
    rev = service.get(f"/calibrations/{good}/review").json()
    assert rev["passed"] is True
    assert all(c["passed"] for c in rev["checks"] if c["blocking"])
    assert service.post(f"/calibrations/{good}/activate", role="technician").status_code == 200

    # Every pose's board moved by a different few mm: no T_a, T_b explains it; the error check fails.
    rng = np.random.default_rng(2)
    shaken = [
        dict(p, points_camera=(np.array(p["points_camera"]) + rng.normal(0, 3, 3)).tolist())
        for p in simulated_poses(12, seed=2)
    ]
    bad = service.new_session(shaken)
    service.post(f"/calibrations/{bad}/solve", role="technician")
    rev = service.get(f"/calibrations/{bad}/review").json()
    failed = [c for c in rev["checks"] if c["blocking"] and not c["passed"]]
    assert rev["passed"] is False and [c["check"] for c in failed] == [
        "mean position error after calibration |t_c - t_m| (mm)"
    ]
    assert failed[0]["value"] > failed[0]["limit"] == service.settings.calibration_max_error_mm
    r = service.post(f"/calibrations/{bad}/activate", role="technician")
    assert r.status_code == 409 and "exceeds the limit" in r.json()["detail"]
    assert service.get(f"/calibrations/{service.new_session()}/review").status_code == 404  # not solved


def test_camera_preview_shows_both_images_with_the_board_found(service):
    r = service.get("/camera/preview", params={"width": 320})
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    w, h = service.app.state.runtime.stereo.image_size
    assert img.shape == (round(h * 320 / w), 2 * 320 + 4, 3)
    assert r.headers["x-board-left"] == "ok" and r.headers["x-board-right"] == "ok"
    # Drawn corners are coloured (OpenCV's pattern colours); the rendered board is grey.
    b, g, rch = (img[..., i].astype(int) for i in range(3))
    assert np.sum((np.abs(b - g) > 60) | (np.abs(g - rch) > 60)) > 200
    assert service.get("/camera/preview", params={"width": 50}).status_code == 422


def test_camera_preview_says_when_the_camera_is_dead(service):
    cam = service.app.state.runtime.hardware.camera
    cam.alive = False
    try:
        r = service.get("/camera/preview")
        assert r.status_code == 409 and "no frames" in r.json()["detail"]
    finally:
        cam.alive = True


def test_viewer_endpoints_without_a_viewer(service):
    assert service.get("/viewer").json() == {"port": None, "path": None, "selection": None, "registration": None}
    sid = service.new_session(simulated_poses(3))
    r = service.put("/viewer/selection", json={"session": sid, "index": 0})
    assert r.status_code == 409 and "--viewer-port 0" in r.json()["detail"]
    assert service.put("/viewer/selection", json={"session": sid, "index": -1}).status_code == 422
    assert service.delete("/viewer/selection").status_code == 204
    r = service.put("/viewer/registration", json={"id": 1})
    assert r.status_code == 409 and "--viewer-port 0" in r.json()["detail"]
    assert service.put("/viewer/registration", json={"id": "1"}).status_code == 422
    assert service.delete("/viewer/registration").status_code == 204


def test_solve_streams_its_iterations(service):
    sid = service.new_session(simulated_poses(12, seed=6))
    with service.client.websocket_connect(f"{API}/events?token={service.tokens['observer']}") as ws:
        ws.receive_json()  # hello
        result = service.post(f"/calibrations/{sid}/solve", role="technician").json()
        steps, deadline = [], time.monotonic() + 5
        while time.monotonic() < deadline:
            msg = ws.receive_json()
            if msg["type"] == "solve" and msg["session"] == sid:
                if msg["state"] == "finished":
                    break
                if msg["state"] == "iteration":
                    steps.append({k: msg[k] for k in ("iteration", "cost", "damping")})
    assert msg["state"] == "finished" and msg["result_id"] == result["result_id"]
    assert steps == result["convergence"]  # live, the same steps the result keeps


@pytest.mark.parametrize("hold", ["estop", "standby and back"])
def test_a_hold_during_the_capture_planning_never_moves_the_robot(fresh_service, monkeypatch, hold):
    """The supervisor may hold the robot while a capture plans its pose (~1 s): the capture must
    then refuse to command the motion (the hold's own stop came before it), also when the mode is
    back in calibrating by then (the capture was asked for before the hold)."""
    svc = fresh_service
    sid = svc.new_session()
    assert svc.post("/mode", role="surgeon", json={"target": "calibrating"}).status_code == 200
    import app.services.planning

    rt = svc.app.state.runtime
    plan = app.services.planning.next_pose

    def plan_then_estop(*args, **kw):
        out = plan(*args, **kw)
        if hold == "estop":
            rt.supervisor.estop(actor="test", reason="held while planning")  # a real e-stop, at this moment
        else:
            assert rt.supervisor.request("standby", actor="test").accepted
            assert rt.supervisor.request("calibrating", actor="test").accepted
        return out

    monkeypatch.setattr(app.services.planning, "next_pose", plan_then_estop)
    q0 = svc.get("/robot").json()["q_serial"]
    r = svc.post(f"/calibrations/{sid}/capture", role="technician")
    assert r.status_code == 409 and "interrupted" in r.json()["detail"]
    assert ("fault" if hold == "estop" else "calibrating") in r.json()["detail"]
    time.sleep(0.2)
    robot = svc.get("/robot").json()
    assert robot["moving"] is False and np.allclose(robot["q_serial"], q0, atol=1e-9)


def test_a_quick_estimate_is_solved_once_for_the_same_poses(service, monkeypatch):
    """Inspection, a pose's corners and observability all ask for the estimate; without a result
    the poses are solved once (until they change), not per request."""
    import app.services.sessions

    solves = []
    real = app.services.sessions.calibrate
    monkeypatch.setattr(app.services.sessions, "calibrate", lambda *a, **k: solves.append(1) or real(*a, **k))
    poses = simulated_poses(9, seed=11)
    sid = service.new_session(poses[:8])
    first = service.get(f"/calibrations/{sid}/inspection").json()
    service.get(f"/calibrations/{sid}/poses/2/corners")
    service.get(f"/calibrations/{sid}/observability")
    assert len(solves) == 1 and first["source"] == "quick estimate from 8 poses"
    service.post(f"/calibrations/{sid}/poses", role="technician", json=poses[8])
    assert service.get(f"/calibrations/{sid}/inspection").json()["source"] == "quick estimate from 9 poses"
    service.patch(f"/calibrations/{sid}/poses/8", role="technician", json={"excluded": True})
    again = service.get(f"/calibrations/{sid}/inspection").json()
    assert again["source"] == "quick estimate from 8 poses" and again["statistics"] == first["statistics"]
    assert len(solves) == 3  # 8 poses, 9 poses, 8 again (the cache keeps one set per session)
