"""Half turns and the printed face in the service (contract §7): captures resolved by the
kinematic prediction, ambiguous poses stored and resolved by the solve, bad input refused (4xx
with the error model, nothing stored)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib_core.formats import default_robot_description
from calib_core.vision import measure as measure_module
from calib_core.vision.detect import detect_board
from calib_core.vision.measure import half_turn
from calib_core.vision.tracking import StereoFrame

from .service_support import simulated_poses

pytestmark = pytest.mark.usefixtures("restore")


@pytest.fixture
def undecided(monkeypatch):
    """Every board detected by ``measure`` is reported ambiguous and read rotated by a half turn."""

    def fake(image, rows, cols, **kw):
        det = detect_board(image, rows, cols, **kw)
        return dataclasses.replace(det, corners=half_turn(det.corners), ambiguous=True) if det.ok else det

    monkeypatch.setattr(measure_module, "detect_board", fake)


def _frame_and_truth(service):
    """The simulated pair at the robot's joints now, and the true corners (N, 3) in the camera."""
    from app.hardware import SimulatedImages

    rt = service.app.state.runtime
    robot, sim = rt.robot, rt.hardware.robot
    q, p = (np.asarray(v) for v in sim.joints())
    left, right = SimulatedImages(robot, sim.T_a, sim.T_b, rt.stereo, seed=3).pair(q, p)
    truth = robot.pattern_in_camera(robot.forward(q, p, sim.T_a, sim.T_b))
    return StereoFrame(left, right, 0.0), q, p, truth


def test_capture_resolves_an_ambiguous_board_by_the_prediction(service, undecided):
    sid = service.new_session()
    frame, q, p, truth = _frame_and_truth(service)
    stored = service.app.state.capture._measure_and_store(sid, frame, q, p)
    assert stored["measurement"]["half_turn"] == "prediction"
    assert "half_turn_ambiguous" not in stored
    pts = np.asarray(stored["points_camera"])
    assert np.median(np.linalg.norm(pts - truth, axis=1)) < 1.0  # the §1 order, not the reverse


def test_capture_without_a_prediction_stores_the_flag(service, undecided, monkeypatch):
    sid = service.new_session()
    frame, q, p, truth = _frame_and_truth(service)
    capture = service.app.state.capture
    monkeypatch.setattr(capture, "_predicted_platform", lambda *a, **k: None)
    stored = capture._measure_and_store(sid, frame, q, p)
    assert stored["measurement"]["half_turn"] == "ambiguous" and stored["half_turn_ambiguous"] is True
    pts = np.asarray(stored["points_camera"])
    assert np.median(np.linalg.norm(pts[::-1] - truth, axis=1)) < 1.0  # as read: reversed
    got = service.get(f"/calibrations/{sid}/poses/{stored['index']}").json()
    assert got["half_turn_ambiguous"] is True


def test_solve_resolves_ambiguous_poses_over_rest(service):
    poses = simulated_poses(12)
    flipped = [1, 4, 5, 9]
    for i, pose in enumerate(poses):
        if i % 2 == 1 or i in flipped:
            pose["half_turn_ambiguous"] = True
        if i in flipped:
            pose["points_camera"] = pose["points_camera"][::-1]
    sid = service.new_session(poses)
    r = service.post(f"/calibrations/{sid}/solve", role="technician")
    assert r.status_code == 200, r.text
    assert r.json()["poses_reversed"] == flipped


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda p: p.update(half_turn_ambiguous="yes"), "half_turn_ambiguous"),
        (lambda p: p.update(half_turn_ambiguous=1), "half_turn_ambiguous"),
        (
            lambda p: (
                p.pop("points_camera"),
                p.update(T_camera_platform=np.eye(4).tolist(), half_turn_ambiguous=True),
            ),
            "half_turn_ambiguous",
        ),
    ],
    ids=["string", "number", "given_pose"],
)
def test_bad_half_turn_flag_is_422_and_stores_nothing(service, edit, words):
    sid = service.new_session()
    pose = simulated_poses(12)[0]
    edit(pose)
    r = service.post(f"/calibrations/{sid}/poses", role="technician", json=pose)
    assert r.status_code == 422, r.text
    assert words in str(r.json()["detail"]) and {"detail", "code"} <= r.json().keys()
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == 0


def test_session_robot_with_a_bad_printed_face_is_422(service):
    before = len(service.get("/calibrations").json())
    raw = default_robot_description()
    raw["pattern"]["printed_face"] = "front"
    r = service.post("/calibrations", role="technician", json={"robot": raw})
    assert r.status_code == 422, r.text
    assert "printed_face" in r.json()["detail"]
    assert len(service.get("/calibrations").json()) == before
    raw["pattern"]["printed_face"] = "+z"
    r = service.post("/calibrations", role="technician", json={"robot": raw})
    assert r.status_code == 201, r.text
