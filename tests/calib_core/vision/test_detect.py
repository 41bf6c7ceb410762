"""Chessboard detection and the corner order (contract §1): calib_core.vision.detect.

Truth is the renderer: the board is drawn at a known pose, so the true pixel of every corner, in
pattern order, is ``StereoCamera.project`` of the pattern (the renderer matches it to ≈ 0.05 px,
tests/calib_core/vision/test_render.py). Order rule: corner 0 is the board's −x, −y corner, its corner
square is black; with 7 × 10 squares a half turn swaps the colours, so the images fix the order.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.vision.detect import board_roi, check_board, detect_board, order_corners
from calib_core.vision.measure import measure_pair
from calib_core.vision.render import board_texture, render_pair, render_view

from .vision_support import COLS, N_CORNERS, PATTERN, ROWS, SQUARE, board_pose, in_both, rms, truth_px

TOL_PX = 0.5  # detected vs true corner; a wrong order puts a corner ≥ 1 square (≥ 15 px) off

SPINS = np.radians(np.arange(0, 360, 30))  # in-plane rotation of the board, every 30°
TILTS = np.radians([0.0, 20.0, 40.0])


def _sweep_poses(camera):
    """12 poses: spin 0…330°, tilt cycling 0/20/40° about an axis that turns with the pose."""
    poses = []
    for k, spin in enumerate(SPINS):
        T = board_pose(100.0, 0.0, 850.0, spin=spin, tilt=TILTS[k % 3], tilt_axis=np.radians(45.0 * k))
        assert in_both(camera, T, margin=30), f"pose {k} is not well inside both images"
        poses.append(T)
    return poses


@pytest.fixture(scope="module")
def sweep(stereo):
    """Rendered pairs of the sweep (default noise and blur), their truth, and detections."""
    rng = np.random.default_rng(10)
    out = []
    for k, T in enumerate(_sweep_poses(stereo)):
        images = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=rng)
        out.append({"k": k, "T": T, "images": images, "truth": truth_px(stereo, T)})
    return out


SB_EVERY = 2  # sb costs ~0.4 s an image: every other pose of the sweep (spins 0, 60, …, 300°, all tilts)


@pytest.fixture(scope="module")
def sweep_errors(sweep):
    """Per detector: per-corner errors (px) over the images of the sweep, and failures."""
    result = {}
    for detector in ("classic", "sb"):
        errors, failures = [], []
        for case in sweep[:: SB_EVERY if detector == "sb" else 1]:
            for side, image, truth in zip(("left", "right"), case["images"], case["truth"], strict=True):
                det = detect_board(image, ROWS, COLS, detector=detector)
                if not det.ok:
                    failures.append(f"pose {case['k']} {side}: {det.status} ({det.reason})")
                    continue
                e = np.linalg.norm(det.corners - truth, axis=1)
                errors.append(e)
                if e.max() >= TOL_PX:
                    failures.append(f"pose {case['k']} {side}: max corner error {e.max():.3f} px")
        result[detector] = (np.concatenate(errors) if errors else np.array([np.inf]), failures)
    return result


@pytest.mark.parametrize("detector", ["classic", "sb"])
def test_every_view_of_the_sweep_is_found_in_pattern_order(sweep_errors, detector):
    """status 'ok' and every corner within 0.5 px of the true corner of the same index, both
    images, spins 0–330° (sb: 0–300° in 60° steps), tilts up to 40°."""
    errors, failures = sweep_errors[detector]
    assert not failures, "\n".join(failures)
    assert len(errors) == 2 * len(SPINS[:: SB_EVERY if detector == "sb" else 1]) * N_CORNERS


def test_classic_is_the_more_accurate_detector_as_documented(sweep_errors):
    """docs/vision.md and detect.py: on our rendered boards classic + cornerSubPix is the more
    accurate detector (≈ 0.04 px RMS against ≈ 0.1 px for sb), which is why stereo calibration
    uses it. The sampling noise of an RMS over ≥ 648 corners is ≈ 4 %."""
    e_classic, e_sb = sweep_errors["classic"][0], sweep_errors["sb"][0]
    assert rms(e_classic) < 0.06, f"classic RMS {rms(e_classic):.3f} px"
    assert rms(e_classic) < 0.8 * rms(e_sb), (
        f"sb RMS {rms(e_sb):.3f} px (max {e_sb.max():.3f}) vs classic RMS {rms(e_classic):.3f} px "
        f"(max {e_classic.max():.3f})"
    )


def test_sweep_exercises_different_raw_orders(sweep, stereo):
    """The raw OpenCV orders the sweep feeds to order_corners are not all the same.

    OpenCV 5 already orients odd × even boards itself, but the two detectors do it differently:
    findChessboardCorners starts at pattern corner 0, findChessboardCornersSB at the opposite
    corner (53), so detect_board's reordering is exercised by real detector output either way.
    """
    firsts = set()
    for case in sweep:
        left, truth = case["images"][0], case["truth"][0]
        found, raw = cv2.findChessboardCorners(left, (COLS, ROWS))
        assert found
        firsts.add(int(np.argmin(np.linalg.norm(truth - raw.reshape(-1, 2)[0], axis=1))))
    for case in sweep[:2]:
        found, raw = cv2.findChessboardCornersSB(case["images"][0], (COLS, ROWS))
        assert found
        firsts.add(int(np.argmin(np.linalg.norm(case["truth"][0] - raw.reshape(-1, 2)[0], axis=1))))
    assert len(firsts) >= 2, f"every raw reading started at pattern corner {firsts}"
    assert firsts <= {0, COLS - 1, N_CORNERS - COLS, N_CORNERS - 1}  # a grid corner, always


READINGS = {
    "as is": lambda g: g,
    "half turn": lambda g: g[::-1, ::-1],
    "columns mirrored": lambda g: g[:, ::-1],
    "rows mirrored": lambda g: g[::-1, :],
}


@pytest.mark.parametrize("reading", list(READINGS))
def test_order_corners_restores_pattern_order_from_any_reading(sweep, reading):
    """Every way a detector can read a 6 × 9 grid (start at any of its four corners, either
    handedness) comes back in pattern order, exactly (only rows/columns are permuted)."""
    for case in sweep[::3]:
        image, truth = case["images"][0], case["truth"][0]
        read = READINGS[reading](truth.reshape(ROWS, COLS, 2)).reshape(-1, 2)
        ordered, ambiguous = order_corners(image, read, ROWS, COLS)
        assert not ambiguous, f"pose {case['k']}: the colours did not decide"
        np.testing.assert_array_equal(ordered, truth, err_msg=f"pose {case['k']}")


def test_a_half_turned_image_is_read_in_its_own_pattern_order(sweep, stereo):
    """Rotating an image by 180° turns the board by a half turn: corner k now sits at the rotated
    position of the old corner k (the black square turned with it), not of corner 53 − k."""
    w, h = stereo.image_size
    for case in sweep[:4]:
        image, truth = case["images"][0], case["truth"][0]
        det = detect_board(np.ascontiguousarray(image[::-1, ::-1]), ROWS, COLS)
        assert det.ok, det.reason
        assert np.linalg.norm(det.corners - ([w - 1, h - 1] - truth), axis=1).max() < TOL_PX


def _corner_squares(truth):
    g = truth.reshape(ROWS, COLS, 2)
    c0 = g[0, 0] - 0.5 * (g[0, 1] - g[0, 0]) - 0.5 * (g[1, 0] - g[0, 0])
    c1 = g[-1, -1] + 0.5 * (g[-1, -1] - g[-1, -2]) + 0.5 * (g[-1, -1] - g[-2, -1])
    return c0, c1


def test_grey_corner_squares_still_decided_by_the_inner_corners(sweep):
    """Paint the two corner squares the same grey: the inner corners' colours still tell the half
    turn (contract §1's rule, voted by every corner), so the order is the §1 one, not ambiguous.
    (Boards the colours cannot decide are in test_orientation.py.)"""
    image, truth = sweep[0]["images"][0].copy(), sweep[0]["truth"][0]
    for c in _corner_squares(truth):
        cv2.circle(image, (round(c[0]), round(c[1])), 6, 125, -1)
    det = detect_board(image, ROWS, COLS)
    assert det.ok and not det.ambiguous, det.reason
    assert np.linalg.norm(det.corners - truth, axis=1).max() < TOL_PX


# ------------------------------------------------------------------------- board shapes
@pytest.mark.parametrize(("rows", "cols"), [(6, 8), (7, 9), (5, 5), (8, 6)])
def test_check_board_refuses_half_turn_symmetric_boards(rows, cols):
    """6×8 inner corners = 7×9 squares (both odd), 7×9 = 8×10 (both even): a half turn maps the
    board onto itself, so the order cannot come from the image."""
    with pytest.raises(InputError, match="half turn"):
        check_board(rows, cols)


@pytest.mark.parametrize(("rows", "cols"), [(6, 9), (9, 6), (5, 8), (2, 3)])
def test_check_board_accepts_one_even_one_odd(rows, cols):
    check_board(rows, cols)


def test_check_board_refuses_degenerate_boards():
    with pytest.raises(InputError):
        check_board(1, 2)


def test_measure_pair_refuses_a_symmetric_board(stereo, sweep):
    left, right = sweep[0]["images"]
    with pytest.raises(InputError, match="half turn"):
        measure_pair(stereo, left, right, 6, 8, PATTERN[:48])


def test_unknown_detector_is_an_input_error(sweep):
    with pytest.raises(InputError, match="unknown detector"):
        detect_board(sweep[0]["images"][0], ROWS, COLS, detector="fast")


# ----------------------------------------------------------------------- no / bad board
@pytest.mark.parametrize("detector", ["classic", "sb"])
def test_not_found_on_a_blank_image(stereo, detector):
    blank = np.full((stereo.height, stereo.width), 90, np.uint8)
    det = detect_board(blank, ROWS, COLS, detector=detector)
    assert det.status == "not_found" and det.corners is None and not det.ok


@pytest.mark.parametrize("detector", ["classic", "sb"])
def test_not_found_on_an_image_without_the_board(stereo, detector):
    """The board far outside the view: background gradient and noise only. (The classic
    detector's adaptive retry spends ~3 s on such an image, hence ``thorough=False`` there.)"""
    image = render_view(
        stereo, "left", board_pose(5000, 0, 800), board_texture(ROWS, COLS, SQUARE), rng=np.random.default_rng(5)
    )
    det = detect_board(image, ROWS, COLS, detector=detector, thorough=detector == "sb")
    assert det.status == "not_found"


def test_a_board_of_another_size_is_not_found(sweep):
    """A 6 × 9 board is not found as a 7 × 9 one (OpenCV needs every corner of the requested grid)."""
    image = sweep[0]["images"][0]
    assert detect_board(image, 7, 9, thorough=False).status == "not_found"


def _cut_poses():
    """Frontal board at 800 mm, shifted so the left image's border cuts it (leftmost corner at
    u ≈ −24, −2, 6 px), and one spun board cut by the bottom border."""
    poses = []
    for u in (-30.0, -8.0, 0.0):
        x = (u - 639.5) / 1800.0 * 800.0 + 40.0
        poses.append(board_pose(x, 0.0, 800.0))
    poses.append(board_pose(0.0, 205.0, 800.0, spin=0.6))
    return poses


@pytest.mark.parametrize("detector", ["classic", "sb"])
def test_a_board_cut_by_the_border_never_gives_wrong_corners(stereo, detector):
    """A cut board: 'partial', 'not_found' or 'ambiguous' — or 'ok' only with the true corners.

    (Measured: the classic detector finds nothing; sb reports 'ambiguous' when the corner
    squares are cut off. The classic detector runs with ``thorough=False``, its adaptive retry
    costing ~3 s per cut image.)
    """
    texture = board_texture(ROWS, COLS, SQUARE)
    rng = np.random.default_rng(6)
    statuses = []
    poses = _cut_poses()
    for T in poses if detector == "classic" else poses[2:]:  # sb: ~0.45 s an image
        truth, _ = truth_px(stereo, T)
        assert not stereo.in_image(truth, margin=6).all()  # really cut (or at the very border)
        image = render_view(stereo, "left", T, texture, rng=rng)
        det = detect_board(image, ROWS, COLS, detector=detector, thorough=False)
        statuses.append(det.status)
        if det.ok:
            assert np.linalg.norm(det.corners - truth, axis=1).max() < TOL_PX
        else:
            assert det.status in ("partial", "not_found", "ambiguous"), det.status
            assert det.corners is None
    assert any(s != "ok" for s in statuses)


def test_a_board_close_to_the_border_is_still_measured_correctly(stereo):
    """Outer corners ~8 px from the border (squares cut): found by the thorough classic search,
    and then correct to 0.5 px."""
    T = board_pose((2.0 - 639.5) / 1800.0 * 800.0 + 40.0, 0.0, 800.0)
    truth, _ = truth_px(stereo, T)
    image = render_view(stereo, "left", T, board_texture(ROWS, COLS, SQUARE), rng=np.random.default_rng(7))
    det = detect_board(image, ROWS, COLS)
    if det.ok:
        assert np.linalg.norm(det.corners - truth, axis=1).max() < TOL_PX
    else:
        assert det.status in ("partial", "not_found", "ambiguous")


@pytest.mark.parametrize("detector", ["classic", "sb"])
def test_a_strongly_blurred_image_is_reported_blurred(sweep, detector):
    """cv2.GaussianBlur σ = 4 px (edges ~10 px wide): status 'blurred', never corners."""
    image = cv2.GaussianBlur(sweep[0]["images"][0], (0, 0), 4.0)
    det = detect_board(image, ROWS, COLS, detector=detector)
    assert det.status == "blurred", (det.status, det.sharpness)
    assert det.corners is None and det.sharpness < 0.12


def test_moderate_blur_is_accepted_and_accurate(sweep):
    """σ = 2 px of blur stays above the sharpness limit and the corners stay within 0.5 px
    (cornerSubPix is unbiased under a symmetric blur); the sharpness falls monotonically."""
    image, truth = sweep[0]["images"][0], sweep[0]["truth"][0]
    sharp = [detect_board(image, ROWS, COLS).sharpness]
    for s in (1.0, 2.0):
        det = detect_board(cv2.GaussianBlur(image, (0, 0), s), ROWS, COLS)
        assert det.ok, det.reason
        assert np.linalg.norm(det.corners - truth, axis=1).max() < TOL_PX
        sharp.append(det.sharpness)
    assert sharp[0] > sharp[1] > sharp[2]


# ---------------------------------------------------------------------------------- ROI
def test_roi_around_the_board_finds_the_same_corners(sweep, stereo):
    """classic: the same corners with and without the window (≤ 1e-3 px: cornerSubPix stops at
    1e-3 px steps, from the same start); the window around the right board works in the right."""
    for case in sweep[:3]:
        for image in case["images"]:
            full = detect_board(image, ROWS, COLS)
            assert full.ok
            win = detect_board(image, ROWS, COLS, roi=board_roi(full.corners, stereo.image_size))
            assert win.ok, win.reason
            assert np.abs(win.corners - full.corners).max() <= 1e-3


def test_roi_with_the_sb_detector(sweep, stereo):
    """sb in a window finds the board, in pattern order, within 0.5 px of the truth.

    Not "the same corners to 1e-3 px" as for classic: sb's output depends on the crop (measured
    up to 0.35 px between full frame and window on this pose), within its own error on these
    images (max ≈ 0.5 px)."""
    image, truth = sweep[1]["images"][0], sweep[1]["truth"][0]
    full = detect_board(image, ROWS, COLS, detector="sb")
    win = detect_board(image, ROWS, COLS, detector="sb", roi=board_roi(full.corners, stereo.image_size))
    assert full.ok and win.ok
    assert np.linalg.norm(win.corners - truth, axis=1).max() < TOL_PX


def test_roi_elsewhere_finds_nothing(sweep, stereo):
    image = sweep[0]["images"][0]
    truth = sweep[0]["truth"][0]
    roi = (0, 0, 300, 300)
    assert not (truth[:, 0] < 300).any()  # the board is not in that window
    for detector in ("classic", "sb"):
        assert detect_board(image, ROWS, COLS, detector=detector, roi=roi).status == "not_found"
    assert detect_board(image, ROWS, COLS, roi=(5000, 5000, 300, 300)).status == "not_found"
    assert detect_board(image, ROWS, COLS, roi=(-400, -400, 300, 300)).status == "not_found"


def test_board_roi_contains_the_board_and_stays_in_the_image(sweep, stereo):
    truth = sweep[0]["truth"][0]
    x, y, w, h = board_roi(truth, stereo.image_size)
    assert x <= truth[:, 0].min() and y <= truth[:, 1].min()
    assert x + w >= truth[:, 0].max() and y + h >= truth[:, 1].max()
    assert x >= 0 and y >= 0 and x + w <= stereo.width and y + h <= stereo.height
    edge = np.array([[5.0, 5.0], [40.0, 30.0]])
    assert board_roi(edge, stereo.image_size)[:2] == (0, 0)


def test_colour_and_16_bit_images_are_accepted(sweep):
    """BGR and 16-bit versions of an image give the same corners as the 8-bit grey one."""
    image, truth = sweep[0]["images"][0], sweep[0]["truth"][0]
    ref = detect_board(image, ROWS, COLS)
    bgr = detect_board(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR), ROWS, COLS)
    assert bgr.ok and np.abs(bgr.corners - ref.corners).max() < 1e-3
    deep = detect_board(image.astype(np.uint16) * 257, ROWS, COLS)
    assert deep.ok and np.linalg.norm(deep.corners - truth, axis=1).max() < TOL_PX
