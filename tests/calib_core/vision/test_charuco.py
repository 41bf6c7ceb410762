"""ChArUco boards (calib_core.vision.charuco): ids ↔ pattern frame, corners on renders against the
renderer's truth, partly hidden boards, stereo measurement, tracking and refusals.

The renderer draws ``cv2.aruco.CharucoBoard.generateImage`` with every square a whole number of
texels, so the true corner k is ``StereoCamera.project`` of pattern point k; a detected corner
that carried a wrong id, or an id ↔ pattern mapping that was off by a row, a mirror or a half
turn, would be a square (≥ 15 px) away from its truth.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.vision.charuco import (
    MIN_CORNERS,
    PREDICTED_FRAMES,
    CharucoSpec,
    CharucoTracker,
    check_charuco,
    corner_set_problem,
    detect_charuco,
    measure_charuco_pair,
)
from calib_core.vision.measure import MeasurementError
from calib_core.vision.render import charuco_texture, render_pair
from calib_core.vision.tracking import StereoFrame

from .vision_support import board_pose, pose_error, rms

SPEC = check_charuco("DICT_5X5_100", 7, 10, 12.0, 9.0)  # 7 × 10 squares: 6 × 9 = 54 inner corners
NOISELESS = {"noise_sigma": 0.0, "blur_sigma_px": 0.3}

POSES = [
    board_pose(40, 10, 650),
    board_pose(60, -20, 800, spin=0.4, tilt=np.radians(30)),
    board_pose(80, 30, 900, spin=2.0, tilt=np.radians(25), tilt_axis=1.0),
    board_pose(50, 0, 700, spin=-1.2, tilt=np.radians(35), tilt_axis=2.5),
    board_pose(90, -30, 750, spin=3.0, tilt=np.radians(20), tilt_axis=-0.5),
]


def _truth(camera, spec: CharucoSpec, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixels (N, 2) of the true pattern points in the left and right images."""
    X = spec.points() @ T[:3, :3].T + T[:3, 3]
    return camera.project(X)


def _render(camera, T, *, rng, spec=SPEC, occluders=(), **options):
    return render_pair(camera, T, 0, 0, 0.0, rng=rng, texture=charuco_texture(spec, occluders=occluders), **options)


# --------------------------------------------------------------------------- the convention
def test_opencv_corner_id_k_is_pattern_point_k_in_the_platform_frame():
    """OpenCV's corner k, shifted by half the board, is pattern point k: row-major, x along the
    columns, point 0 at the board's −x, −y corner, centred on the platform origin in z = 0."""
    chess = SPEC.board().getChessboardCorners()
    shift = np.array([SPEC.cols * SPEC.square_mm / 2, SPEC.rows * SPEC.square_mm / 2, 0.0])
    np.testing.assert_allclose(SPEC.points(), chess - shift, atol=1e-5)
    P = SPEC.points()
    assert P[0, 0] < 0 and P[0, 1] < 0 and np.allclose(P[:, :2].mean(axis=0), 0) and np.all(P[:, 2] == 0)
    assert P[1, 0] - P[0, 0] == pytest.approx(SPEC.square_mm) and P[1, 1] == P[0, 1]  # along x first
    assert P[SPEC.corner_cols, 1] - P[0, 1] == pytest.approx(SPEC.square_mm)  # next row: +y
    assert len(P) == (SPEC.rows - 1) * (SPEC.cols - 1)


# --------------------------------------------------------------------------- one image
@pytest.fixture(scope="module")
def noiseless_errors(stereo) -> np.ndarray:
    """Corner errors (px) of every detected corner over POSES × 2 sides, noiseless renders."""
    rng = np.random.default_rng(3)
    errors = []
    for k, T in enumerate(POSES):
        for side, image, truth in zip(("left", "right"), _render(stereo, T, rng=rng, **NOISELESS),
                                      _truth(stereo, SPEC, T), strict=True):  # fmt: skip
            det = detect_charuco(image, SPEC)
            assert det.ok, f"pose {k} {side}: {det.reason}"
            assert len(det.ids) == SPEC.n_corners, f"pose {k} {side}: {len(det.ids)} of {SPEC.n_corners} corners"
            errors.append(np.linalg.norm(det.corners - truth[det.ids], axis=1))
    return np.concatenate(errors)


def test_detected_corners_land_on_the_renderers_truth(noiseless_errors):
    """Noiseless renders (0.3 px blur): RMS < 0.08 px, max < 0.3 px. A wrong id (a neighbour) is
    ≥ 15 px off at these distances; the chessboard's own renders reach ≈ 0.04 px RMS."""
    assert rms(noiseless_errors) < 0.08, rms(noiseless_errors)
    assert noiseless_errors.max() < 0.3, noiseless_errors.max()


def test_corners_with_the_simulators_blur_and_noise_stay_sub_pixel(stereo):
    rng = np.random.default_rng(11)
    errors = []
    for T in POSES:
        for image, truth in zip(_render(stereo, T, rng=rng), _truth(stereo, SPEC, T), strict=True):
            det = detect_charuco(image, SPEC)
            assert det.ok, det.reason
            errors.append(np.linalg.norm(det.corners - truth[det.ids], axis=1))
    e = np.concatenate(errors)
    assert rms(e) < 0.15 and e.max() < 0.6, (rms(e), e.max())


def test_a_partly_covered_board_gives_the_corners_left_visible_with_their_ids(stereo):
    """A "hand" over the board's −x third: the corners under it are missing, those seen are
    where the truth puts them."""
    hand = np.array([[-80, -60], [-15, -60], [-25, 60], [-80, 60]], float)  # board mm
    T = POSES[1]
    left, right = _render(stereo, T, rng=np.random.default_rng(5), occluders=(hand,))
    xy = SPEC.points()[:, :2]
    under = np.array([cv2.pointPolygonTest(hand.astype(np.float32), (float(x), float(y)), False) >= 0 for x, y in xy])
    for image, truth in zip((left, right), _truth(stereo, SPEC, T), strict=True):
        det = detect_charuco(image, SPEC)
        assert det.ok, det.reason
        assert not under[det.ids].any(), "a corner under the occluder was reported"
        assert MIN_CORNERS <= len(det.ids) < SPEC.n_corners - under.sum() // 2
        err = np.linalg.norm(det.corners - truth[det.ids], axis=1)
        assert err.max() < 0.6, err.max()
    m = measure_charuco_pair(stereo, left, right, SPEC)
    X = SPEC.points()[m.ids] @ T[:3, :3].T + T[:3, 3]
    assert np.abs(m.points_camera - X).max() < 1.5  # mm: ≈ 0.4 mm depth noise per 0.1 px at 0.8 m
    dt, dR = pose_error(m.T_camera_pattern, T)
    assert dt < 1.0 and dR < 3e-3, (dt, dR)
    assert m.to_json()["ids"] == m.ids.tolist() and len(m.to_json()["points_camera"]) == len(m.ids)


def test_a_board_covered_almost_everywhere_is_refused_with_the_reason(stereo):
    # An L-shaped hand leaves only the +x, +y corner of the board: at most 2 × 2 corners there.
    hand = np.array([[-80, -60], [80, -60], [80, 6], [30, 6], [30, 60], [-80, 60]], float)
    left, right = _render(stereo, POSES[0], rng=np.random.default_rng(2), occluders=(hand,))
    with pytest.raises(
        MeasurementError, match=r"only \d ChArUco corners found, at least 6|no chessboard corners|no ChArUco markers"
    ):
        measure_charuco_pair(stereo, left, right, SPEC)


# --------------------------------------------------------------------------- stereo
def test_stereo_measurement_matches_the_true_board(stereo):
    rng = np.random.default_rng(9)
    for k, T in enumerate(POSES):
        left, right = _render(stereo, T, rng=rng)
        m = measure_charuco_pair(stereo, left, right, SPEC)
        assert len(m.ids) == SPEC.n_corners, k
        X = SPEC.points()[m.ids] @ T[:3, :3].T + T[:3, 3]
        err = np.linalg.norm(m.points_camera - X, axis=1)
        assert rms(err) < 0.6, (k, rms(err))  # mm; mostly depth (σ_depth ≈ 0.2–0.4 mm here)
        dt, dR = pose_error(m.T_camera_pattern, T)
        assert dt < 0.5 and dR < 2e-3, (k, dt, dR)
        assert m.covariance.shape == (len(m.ids), 3, 3)


def test_a_board_that_does_not_match_the_options_is_refused(stereo):
    left, right = _render(stereo, POSES[0], rng=np.random.default_rng(1))
    other = check_charuco("DICT_6X6_250", 7, 10, 12.0, 9.0)  # another dictionary: no marker matches
    with pytest.raises(MeasurementError, match="no ChArUco markers"):
        measure_charuco_pair(stereo, left, right, other)
    wrong_size = check_charuco("DICT_5X5_100", 7, 10, 10.0, 7.5)  # right board, wrong square size
    with pytest.raises(MeasurementError, match="the board's squares are not 10 mm"):
        measure_charuco_pair(stereo, left, right, wrong_size)


def test_the_tracker_follows_the_board_and_loses_it_when_it_leaves(stereo):
    """A board moving 1 mm a frame is followed by refining the last corners in place
    (``predicted``), with the markers detected again every PREDICTED_FRAMES frames; a jump falls
    back to detection; an empty frame loses it."""
    tracker = CharucoTracker(stereo, SPEC)
    rng = np.random.default_rng(4)
    trajectory = [POSES[1] @ _shift(k, -0.5 * k) for k in range(PREDICTED_FRAMES + 3)] + [POSES[2]]
    methods = []
    for t, T in enumerate(trajectory):
        left, right = _render(stereo, T, rng=rng)
        tp = tracker.process(StereoFrame(left, right, float(t)))
        assert tp.valid, (t, tp.reason)
        dt, dR = pose_error(tp.T_camera_platform, T)
        assert dt < 1.0 and dR < 3e-3, (t, tp.method, dt, dR)
        methods.append(tp.method)
    assert methods[0] == "full"
    assert methods[1 : PREDICTED_FRAMES + 1] == ["predicted"] * PREDICTED_FRAMES, methods
    assert methods[PREDICTED_FRAMES + 1] == "window", methods  # the markers again, around the last board
    assert methods[-1] in ("window", "full"), methods  # a jump: no prediction
    # Half the board out of the image: predicted corners outside it are not refined (cornerSubPix
    # would raise), the rest of the board is still measured or the frame is refused, never a crash.
    tp = tracker.process(StereoFrame(*_render(stereo, POSES[2] @ _shift(-260, 0), rng=rng), 50.0))
    assert tp.method != "predicted"
    blank = np.full((stereo.image_size[1], stereo.image_size[0]), 60, np.uint8)
    tp = tracker.process(StereoFrame(blank, blank.copy(), 99.0))
    assert not tp.valid and tp.status == "not_found"


def _shift(x_mm: float, y_mm: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x_mm, y_mm, 0.0]
    return T


# --------------------------------------------------------------------------- options
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("DICT_9X9_1", 7, 10, 12.0, 9.0), "unknown ArUco dictionary"),
        (("getPredefinedDictionary", 7, 10, 12.0, 9.0), "unknown ArUco dictionary"),
        ((None, 7, 10, 12.0, 9.0), "unknown ArUco dictionary"),
        (("DICT_5X5_100", 7, 10, 12.0, 12.0), "must be smaller than square_mm"),
        (("DICT_5X5_100", 7, 10, 12.0, 14.0), "must be smaller than square_mm"),
        (("DICT_5X5_100", 2, 10, 12.0, 9.0), "rows: a ChArUco board needs an integer ≥ 3"),
        (("DICT_5X5_100", 7, 2.5, 12.0, 9.0), "cols: a ChArUco board needs an integer ≥ 3"),
        (("DICT_5X5_100", 7, 10, -1.0, 9.0), "square_mm: expected a positive"),
        (("DICT_5X5_100", 7, 10, 12.0, float("nan")), "marker_mm: expected a positive"),
        (("DICT_4X4_50", 12, 12, 12.0, 9.0), "needs 72 markers but DICT_4X4_50 has 50"),
    ],
)
def test_bad_board_options_are_refused_in_one_line(args, message):
    with pytest.raises(InputError, match=message) as info:
        check_charuco(*args, where="robot.pattern")
    assert "\n" not in str(info.value) and str(info.value).startswith("robot.pattern: ")


def test_opencv_s_own_dictionary_names_are_accepted():
    assert check_charuco("DICT_APRILTAG_36h11", 7, 10, 12.0, 9.0).dictionary == "DICT_APRILTAG_36h11"
    assert check_charuco("DICT_ARUCO_ORIGINAL", 7, 10, 12.0, 9.0).board() is not None


def test_corner_sets_that_cannot_give_a_pose_are_named():
    assert "at least 6" in corner_set_problem(SPEC, np.arange(5))
    assert "one line" in corner_set_problem(SPEC, np.arange(9))  # the first row
    assert "one line" in corner_set_problem(SPEC, np.arange(0, 54, 9))  # the first column
    assert corner_set_problem(SPEC, np.array([0, 1, 2, 9, 10, 11])) == ""
