"""The board's orientation: printed face, half turns the colours cannot tell (contract §7).

Truth: pairs rendered at known poses in front of the simulator's rig; the true corners are the
pattern mapped by the pose, in pattern order. A corner order is judged by the median distance of
detected to true pixels (≪ 1 px when right, ≈ the board's size when reversed or mirrored).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib_core.robot import pattern_grid
from calib_core.vision import measure as measure_module
from calib_core.vision import tracking as tracking_module
from calib_core.vision.camera import StereoCamera
from calib_core.vision.detect import detect_board
from calib_core.vision.measure import MeasurementError, align_half_turns, half_turn, measure_pair, resolve_half_turn
from calib_core.vision.render import render_pair
from calib_core.vision.tracking import StereoFrame, Tracker

from .vision_support import COLS, PATTERN, ROWS, SQUARE, board_pose, in_both, pose_error

FLIP_X = np.diag([1.0, -1.0, -1.0, 1.0])  # a half turn about the platform's x axis: its +z face towards the camera


def _median_px(a, b) -> float:
    return float(np.median(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1)))


def _project(camera, T, pattern):
    return camera.project(pattern @ T[:3, :3].T + T[:3, 3])


@pytest.fixture(scope="module")
def pose_and_pair(stereo):
    T = board_pose(100, 10, 800, spin=0.4, tilt=np.radians(25), tilt_axis=1.0)
    assert in_both(stereo, T)
    return T, render_pair(stereo, T, ROWS, COLS, SQUARE, rng=np.random.default_rng(1))


# ----------------------------------------------------------------------------- printed face
def test_plus_z_board_is_ordered_by_section_1(stereo):
    """A board printed on +z, seen from the +z side: the image shows it mirrored, the corners
    still come in the §1 order with printed_face '+z', and mirrored with the wrong face."""
    T = board_pose(100, -10, 800, spin=2.0, tilt=np.radians(20), tilt_axis=0.3) @ FLIP_X
    assert in_both(stereo, T)
    left, right = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=np.random.default_rng(2), printed_face="+z")
    truth = _project(stereo, T, PATTERN)
    for img, tl in ((left, truth[0]), (right, truth[1])):
        det = detect_board(img, ROWS, COLS, printed_face="+z")
        assert det.ok and not det.ambiguous, det.reason
        assert _median_px(det.corners, tl) < 0.3
        wrong = detect_board(img, ROWS, COLS, printed_face="-z")
        assert wrong.ok and _median_px(wrong.corners, tl) > 10 * SQUARE / 10  # mirrored: squares off
    m = measure_pair(stereo, left, right, ROWS, COLS, PATTERN, printed_face="+z")
    assert not m.half_turn_ambiguous
    dt, dr = pose_error(m.T_camera_pattern, T)
    assert dt < 1.0 and dr < np.radians(0.5)


def test_plus_z_board_seen_from_minus_z_is_plain_card(stereo, pose_and_pair):
    T, (left, _) = pose_and_pair
    back, _ = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=np.random.default_rng(1), printed_face="+z")
    assert not detect_board(back, ROWS, COLS, printed_face="+z").ok  # the back of the card: no board
    assert detect_board(left, ROWS, COLS).ok


def test_measure_refuses_an_unknown_face(stereo, pose_and_pair):
    _, (left, right) = pose_and_pair
    with pytest.raises(measure_module.InputError, match="printed face"):
        measure_pair(stereo, left, right, ROWS, COLS, PATTERN, printed_face="z")


# ------------------------------------------------------------------------ symmetric boards
def test_symmetric_board_is_ambiguous_but_ordered_one_way_or_the_other(stereo):
    """7 × 9 inner corners (8 × 10 squares) look the same after a half turn: ok, ambiguous, and
    the corners are exactly the §1 order or its reverse; left and right follow the same
    geometric convention for this (nearly frontal) view."""
    rows, cols = 7, 9
    pattern = pattern_grid(rows, cols, SQUARE)
    for spin in (0.3, 0.3 + np.pi):
        T = board_pose(100, 0, 800, spin=spin, tilt=np.radians(15), tilt_axis=0.5)
        left, right = render_pair(stereo, T, rows, cols, SQUARE, rng=np.random.default_rng(3))
        truth = _project(stereo, T, pattern)
        orders = []
        for img, tl in ((left, truth[0]), (right, truth[1])):
            det = detect_board(img, rows, cols)
            assert det.ok and det.ambiguous
            as_is, rev = _median_px(det.corners, tl), _median_px(det.corners[::-1], tl)
            assert min(as_is, rev) < 0.3 and max(as_is, rev) > 20
            orders.append(as_is < rev)
        assert orders[0] == orders[1]


# --------------------------------------------------------------- measure with an ambiguous pair
def _ambiguous_detector(monkeypatch, module, flip_sides: set[str]):
    """Make ``module.detect_board`` report every board as ambiguous, reversing it for the sides
    in ``flip_sides`` (calls alternate left, right)."""
    real = detect_board
    calls = {"n": 0}

    def fake(image, rows, cols, **kw):
        det = real(image, rows, cols, **kw)
        side = "left" if calls["n"] % 2 == 0 else "right"
        calls["n"] += 1
        if not det.ok:
            return det
        corners = half_turn(det.corners) if side in flip_sides else det.corners
        return dataclasses.replace(det, corners=corners, ambiguous=True)

    monkeypatch.setattr(module, "detect_board", fake)


@pytest.mark.parametrize("flip", [set(), {"left"}, {"right"}, {"left", "right"}])
def test_measure_aligns_right_to_left_and_flags_the_pair(stereo, pose_and_pair, monkeypatch, flip):
    T, (left, right) = pose_and_pair
    _ambiguous_detector(monkeypatch, measure_module, flip)
    m = measure_pair(stereo, left, right, ROWS, COLS, PATTERN)
    assert m.half_turn_ambiguous and m.to_json()["half_turn_ambiguous"] is True
    truth = PATTERN @ T[:3, :3].T + T[:3, 3]
    expected = truth[::-1] if "left" in flip else truth  # the left image's order
    assert np.median(np.linalg.norm(m.points_camera - expected, axis=1)) < 1.0
    assert m.epipolar_rms_px < 1.0

    # The kinematics' prediction decides it (even 40° off), and one 90° off does not.
    T_pred = T.copy()
    T_pred[:3, :3] = T[:3, :3] @ _rot_z(np.radians(40))
    m2 = measure_pair(stereo, left, right, ROWS, COLS, PATTERN, predicted=T_pred)
    assert not m2.half_turn_ambiguous
    assert np.median(np.linalg.norm(m2.points_camera - truth, axis=1)) < 1.0
    T_bad = T.copy()
    T_bad[:3, :3] = T[:3, :3] @ _rot_z(np.radians(90))
    resolved, why = resolve_half_turn(stereo, PATTERN, m, T_bad)
    assert resolved is None and "ambiguous" in why


def test_one_decided_image_decides_the_pair(stereo, pose_and_pair):
    _T, (left, right) = pose_and_pair
    dl, dr = detect_board(left, ROWS, COLS), detect_board(right, ROWS, COLS)
    undecided = dataclasses.replace(dr, corners=half_turn(dr.corners), ambiguous=True)
    lp, rp, ambiguous = align_half_turns(stereo, dl, undecided)
    assert not ambiguous and np.array_equal(lp, dl.corners) and np.allclose(rp, dr.corners)
    undecided = dataclasses.replace(dl, corners=half_turn(dl.corners), ambiguous=True)
    lp, rp, ambiguous = align_half_turns(stereo, undecided, dr)
    assert not ambiguous and np.allclose(lp, dl.corners)


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


# ------------------------------------------------------------------------------- tracking
def test_tracker_resolves_by_prediction_and_continuity_never_silently(stereo, monkeypatch):
    T0 = board_pose(100, 0, 800, spin=0.2, tilt=np.radians(20), tilt_axis=0.4)
    T1 = board_pose(40, 60, 820, spin=0.35, tilt=np.radians(22), tilt_axis=0.4)  # far: detected afresh
    rng = np.random.default_rng(5)
    frames = [StereoFrame(*render_pair(stereo, T, ROWS, COLS, SQUARE, rng=rng), t) for T, t in ((T0, 0.0), (T1, 0.1))]
    _ambiguous_detector(monkeypatch, tracking_module, {"left", "right"})  # every detection reversed
    tracker = Tracker(stereo, PATTERN, ROWS, COLS)

    lost = tracker.process(frames[0])
    assert not lost.valid and lost.status == "ambiguous"
    sideways = T0.copy()
    sideways[:3, :3] = T0[:3, :3] @ _rot_z(np.radians(90))  # decides neither order
    lost = tracker.process(frames[0], predicted=sideways)
    assert not lost.valid and lost.status == "ambiguous" and "neither order" in lost.reason

    got = tracker.process(frames[0], predicted=lambda: T0)  # a callable: evaluated only when needed
    assert got.valid
    dt, dr = pose_error(got.T_camera_platform, T0)
    assert dt < 1.0 and dr < np.radians(0.5)

    # A frame the tracker must detect afresh (the board jumped): resolved by the last pose.
    tracker._last = tracker._motion = None
    got = tracker.process(frames[1])
    assert got.valid and got.method == "full", (got.status, got.reason)
    dt, dr = pose_error(got.T_camera_platform, T1)
    assert dt < 1.0 and dr < np.radians(0.5)

    # Too long ago: the last pose no longer decides.
    tracker.reset()
    with pytest.raises(MeasurementError):
        tracker._measure(
            (
                tracking_module.detect_board(frames[1].left, ROWS, COLS),
                tracking_module.detect_board(frames[1].right, ROWS, COLS),
            ),
            5.0,
            None,
        )


# ----------------------------------------------- a +z board from images to the calibration
def test_plus_z_board_measured_and_calibrated_against_truth(stereo):
    """The shipped robot with its board printed on +z and the camera on that side (the seed's
    camera turned half round the serial base's y axis, 1.5 m further on): 10 poses rendered,
    measured with printed_face '+z' and calibrated land near the truth (T_a's origin within 2 mm,
    its rotation within 0.2°; the wrong order would be centimetres off, as below); measured with
    the wrong face, calibrate says so in one line instead of failing on a large residual."""
    from calib_core import se3
    from calib_core.errors import InputError
    from calib_core.formats import default_robot_description, parse_measurements, parse_robot
    from calib_core.identification import calibrate
    from calib_core.simulate import SimulationConfig, simulate
    from calib_core.workspace import ViewLimits

    raw = default_robot_description()
    raw["pattern"]["printed_face"] = "+z"
    robot = parse_robot(raw)
    flip = np.diag([-1.0, 1.0, -1.0, 1.0])
    flip[2, 3] = 1500.0
    cfg = SimulationConfig(n_poses=10, seed=8)
    cfg.T_a = flip @ cfg.T_a
    cfg.nominal = (flip @ cfg.nominal[0], cfg.nominal[1])
    cfg.view = ViewLimits(max_tilt_deg=45.0).seen_by(stereo)  # squares the detector finds in both images
    sim = simulate(robot, raw, cfg)
    rng = np.random.default_rng(4)
    measured = {"+z": [], "-z": []}
    for T, pose in zip(sim.T_camera_platform, sim.measurements["poses"], strict=True):
        left, right = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=rng, printed_face="+z")
        for face in measured:
            m = measure_pair(stereo, left, right, ROWS, COLS, robot.pattern, printed_face=face)
            measured[face].append({**pose, "points_camera": m.points_camera.tolist()})
    truth_pts = robot.pattern_in_camera(sim.T_camera_platform)
    got = np.array([p["points_camera"] for p in measured["+z"]])
    assert np.median(np.linalg.norm(got - truth_pts, axis=2)) < 1.0  # §1 order

    res = calibrate(parse_measurements({**sim.measurements, "poses": measured["+z"]}))
    dt = np.linalg.norm(res.T_a[:3, 3] - cfg.T_a[:3, 3])
    dr = np.linalg.norm(se3.log_so3(res.T_a[:3, :3] @ cfg.T_a[:3, :3].T))
    assert dt < 2.0 and dr < np.radians(0.2), (dt, np.degrees(dr))

    with pytest.raises(InputError, match=r"printed_face") as exc:
        calibrate(parse_measurements({**sim.measurements, "poses": measured["-z"]}))
    assert "\n" not in str(exc.value)


def test_remeasured_ambiguous_pairs_are_resolved_by_calibrate(simulated, stereo, monkeypatch):
    """From images to the result: every pair of the simulated set measured as ambiguous (every
    other pose read rotated by a half turn), written with ``"half_turn_ambiguous": true`` by
    remeasure, and calibrate takes exactly those poses reversed and lands near the truth (T_a's
    origin within 2 mm)."""
    import json

    from calib_core.formats import default_robot, parse_measurements
    from calib_core.identification import calibrate
    from calib_core.vision.measure import remeasure_poses

    real = detect_board
    calls = {"n": 0}

    def fake(image, rows, cols, **kw):  # pose i: left then right; odd poses read rotated
        det = real(image, rows, cols, **kw)
        pose = calls["n"] // 2
        calls["n"] += 1
        corners = half_turn(det.corners) if pose % 2 else det.corners
        return dataclasses.replace(det, corners=corners, ambiguous=True)

    monkeypatch.setattr(measure_module, "detect_board", fake)
    meas = json.loads(simulated["measurements"].read_text())
    robot = default_robot()
    out, failed = remeasure_poses(
        meas, simulated["dir"], StereoCamera.load(simulated["stereo"]), robot.pattern, ROWS, COLS
    )
    assert not failed and all(p["half_turn_ambiguous"] is True for p in out["poses"])
    res = calibrate(parse_measurements(out))
    assert res.poses_reversed == list(range(1, len(out["poses"]), 2))
    T_a_true = np.asarray(simulated["truth"]["T_a"])
    assert np.linalg.norm(res.T_a[:3, 3] - T_a_true[:3, 3]) < 2.0
