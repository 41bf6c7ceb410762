"""The blurred-saddle corner refiner (calib_core/vision/subpixel.py) on analytic renders with known truth.

The renders here are this file's own (not calib_core.vision.render): a chessboard through a
homography and, optionally, a radial lens, integrated over each pixel on an 8 × 8 sub-pixel grid
(each sample box-filtered across the square edges), a Gaussian optical blur on that grid, noise and
8-bit rounding. The truth is the homography's image of the board's corners through the same lens.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.vision.detect import detect_board
from calib_core.vision.subpixel import grid_angles, grid_spacing, refine_corners

ROWS, COLS = 4, 5  # inner corners (5 × 6 squares: one even, one odd count, as detect_board needs)
SIZE = (240, 200)  # width, height
SUPER = 8


def homography(square_px: float, tilt_deg: float, spin_deg: float, centre=(120.3, 99.6)) -> np.ndarray:
    """Board (in squares, corner (0, 0) at the origin, the board's centre at ((COLS−1)/2, (ROWS−1)/2))
    → ideal image pixels, through a camera of f = 400 px looking at a board tilted about its x axis."""
    f = 400.0
    t, s = math.radians(tilt_deg), math.radians(spin_deg)
    R = cv2.Rodrigues(np.array([t, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, 0.0, s]))[0]
    z = f / square_px  # one square (unit) is square_px pixels at the centre
    K = np.array([[f, 0, centre[0]], [0, f, centre[1]], [0, 0, 1.0]])
    shift = np.array([[1, 0, -(COLS - 1) / 2], [0, 1, -(ROWS - 1) / 2], [0, 0, 1.0]])
    return K @ np.column_stack([R[:, 0], R[:, 1], [0, 0, z]]) @ shift


def render(
    H: np.ndarray,
    *,
    blur: float,
    noise: float,
    levels=(40.0, 210.0),
    k1: float = 0.0,
    seed: int = 0,
    quantise: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """``(image (h, w), truth (ROWS·COLS, 2))``. ``k1``: a radial lens, ideal = c + (p − c)(1 + k1 r²),
    r = |p − c| / 400 (p a distorted pixel)."""
    w, h = SIZE
    c = np.array([w / 2, h / 2])
    xs = (np.arange(w * SUPER) + 0.5) / SUPER - 0.5
    ys = (np.arange(h * SUPER) + 0.5) / SUPER - 0.5
    X, Y = np.meshgrid(xs, ys)
    if k1:
        g = 1 + k1 * ((X - c[0]) ** 2 + (Y - c[1]) ** 2) / 400.0**2
        X, Y = c[0] + (X - c[0]) * g, c[1] + (Y - c[1]) * g
    Hi = np.linalg.inv(H)
    d = Hi[2, 0] * X + Hi[2, 1] * Y + Hi[2, 2]
    u = (Hi[0, 0] * X + Hi[0, 1] * Y + Hi[0, 2]) / d
    v = (Hi[1, 0] * X + Hi[1, 1] * Y + Hi[1, 2]) / d
    half = 0.5 / SUPER / math.sqrt(abs(np.linalg.det(H[:2, :2] / H[2, 2])))  # a sample's half width, squares

    def axis(t):
        k = np.floor(t)
        frac = t - k
        return (1.0 - 2.0 * np.mod(k, 2.0)) * np.minimum(np.minimum(frac, 1 - frac) / half, 1.0)

    refl = 0.5 * (1.0 - axis(u) * axis(v))  # square (−1, −1) beyond corner 0 is black
    inside = (u >= -1) & (u <= COLS) & (v >= -1) & (v <= ROWS)
    margin = (u >= -2) & (u <= COLS + 1) & (v >= -2) & (v <= ROWS + 1)
    refl = np.where(inside, refl, np.where(margin, 1.0, 0.45)).astype(np.float32)
    if blur > 0:
        refl = cv2.GaussianBlur(refl, (0, 0), blur * SUPER)
    pix = refl.reshape(h, SUPER, w, SUPER).mean(axis=(1, 3), dtype=np.float64)
    img = levels[0] + (levels[1] - levels[0]) * pix
    img = img + noise * np.random.default_rng(seed).standard_normal(img.shape)
    if quantise:
        img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    # Truth: the ideal corners, then the lens inverted by fixed-point iteration.
    jj, ii = np.meshgrid(np.arange(COLS), np.arange(ROWS))
    p = np.column_stack([jj.ravel(), ii.ravel(), np.ones(ROWS * COLS)]) @ H.T
    ideal = p[:, :2] / p[:, 2:]
    dist = ideal.copy()
    for _ in range(100):
        dist = c + (ideal - c) / (1 + k1 * np.sum((dist - c) ** 2, axis=1, keepdims=True) / 400.0**2)
    return img, dist


def start_corners(img: np.ndarray) -> np.ndarray:
    """OpenCV's classic detection + cornerSubPix (the window detect_board uses): the refiner's start."""
    found, c = cv2.findChessboardCorners(img, (COLS, ROWS), flags=0)
    assert found, "the classic detector must find the test board"
    c = c.reshape(-1, 2)
    spacing = float(np.percentile(grid_spacing(c, ROWS, COLS), 5))
    win = int(np.clip(0.4 * spacing, 2, 11))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
    return cv2.cornerSubPix(img, c.reshape(-1, 1, 2).copy(), (win, win), (-1, -1), crit).reshape(-1, 2).astype(float)


def rms_to_truth(corners: np.ndarray, truth: np.ndarray) -> float:
    d = np.linalg.norm(truth[:, None] - corners[None], axis=2).min(axis=1)  # any order
    return float(np.sqrt(np.mean(d**2)))


def refine(img: np.ndarray, start: np.ndarray):
    return refine_corners(img, start, spacing=grid_spacing(start, ROWS, COLS), angles=grid_angles(start, ROWS, COLS))


POSES = ((20.0, 0.0, 8.0), (22.0, 30.0, -25.0), (18.0, 40.0, 60.0))  # square px, tilt°, spin°


@pytest.mark.parametrize(("blur", "noise", "limit"), [(0.8, 3.0, 0.05), (1.5, 1.0, 0.03)])
def test_accuracy_against_truth_beats_cornersubpix(blur, noise, limit):
    """RMS over 3 tilted poses ≤ ``limit`` px (the issue's 0.05 px at blur 0.8 / noise 3; the
    bound for these patches is ≈ 0.02 px there, and below 0.01 px at noise 1), and at most 80 % of
    cornerSubPix's error on the same images: cornerSubPix's gradient-orthogonality condition is
    biased by the noise and by a tilted board's unequal quadrants."""
    ours, theirs, truths = [], [], []
    for k, (sq, tilt, spin) in enumerate(POSES):
        img, truth = render(homography(sq, tilt, spin), blur=blur, noise=noise, seed=k)
        start = start_corners(img)
        fit = refine(img, start)
        assert fit.all_ok
        ours.append(fit.corners)
        theirs.append(start)
        truths.append(truth)
    ours_rms = rms_to_truth(np.concatenate(ours), np.concatenate(truths))
    sub_rms = rms_to_truth(np.concatenate(theirs), np.concatenate(truths))
    assert ours_rms <= limit, (ours_rms, sub_rms)
    assert ours_rms <= 0.8 * sub_rms, (ours_rms, sub_rms)


def test_fitted_blur_and_contrast_are_the_images():
    """The nuisance parameters are estimated, not assumed: the fitted blur is √(σ² + 1/12) (the pixel's
    area) within 15 %, the contrast the levels' difference within 3 %."""
    for blur in (0.6, 1.4):
        img, _ = render(homography(24.0, 10.0, 5.0), blur=blur, noise=0.5, levels=(60.0, 180.0), seed=3)
        fit = refine(img, start_corners(img))
        assert fit.all_ok
        expected = math.sqrt(blur**2 + 1 / 12)
        assert np.median(fit.blur) == pytest.approx(expected, rel=0.15)
        assert np.median(fit.contrast) == pytest.approx(120.0, rel=0.03)


def test_invariant_under_brightness_and_contrast():
    """a·I + b (a = 0.45, b = 90, float images: no rounding) moves no corner by more than 2e-3 px
    (the robust scale's floor of 0.3 grey levels is the only absolute number in the fit)."""
    img, _ = render(homography(20.0, 25.0, 15.0), blur=0.8, noise=3.0, seed=5, quantise=False)
    start = start_corners(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    a = refine(img.astype(np.float32), start)
    b = refine((0.45 * img + 90.0).astype(np.float32), start)
    assert a.all_ok and b.all_ok
    assert np.max(np.linalg.norm(a.corners - b.corners, axis=1)) < 2e-3
    assert np.median(b.contrast / a.contrast) == pytest.approx(0.45, rel=1e-3)


def _patch(kind: str, seed: int = 0) -> np.ndarray:
    """A 60 × 60 image around (30.3, 29.6): a saddle, flat grey, a straight edge, or one dark quadrant."""
    ys, xs = np.mgrid[0:60, 0:60].astype(float)
    dx, dy = xs - 30.3, ys - 29.6
    n1 = -math.sin(0.35) * dx + math.cos(0.35) * dy
    n2 = -math.sin(0.35 + 1.5) * dx + math.cos(0.35 + 1.5) * dy
    e1, e2 = np.tanh(n1 / 0.9), np.tanh(n2 / 0.9)
    shape = {"saddle": e1 * e2, "flat": 0 * e1, "edge": e1, "l_corner": (1 + e1) * (1 + e2) / 2 - 1}[kind]
    img = 125 + 80 * shape + 3 * np.random.default_rng(seed).standard_normal(shape.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("kind", ["flat", "edge", "l_corner"])
def test_non_saddle_patches_are_rejected(kind):
    """Flat grey, a straight edge and a single dark quadrant are not corners: ``ok`` is False,
    started on the point itself with and without edge directions; the saddle control passes."""
    start = np.array([[30.0, 30.0]])
    for angles in (None, np.array([[0.35, 0.35 + 1.5]])):
        assert refine_corners(_patch("saddle"), start, spacing=24.0, angles=angles).ok.all()
        assert not refine_corners(_patch(kind), start, spacing=24.0, angles=angles).ok.any()


def test_with_lens_distortion():
    """A strong radial lens (k1 = −0.3 at r = 400 px: the board's lines visibly bent) costs little:
    ≤ 0.05 px RMS at blur 0.8 / noise 2, still ≤ cornerSubPix's error."""
    ours, theirs, truths = [], [], []
    for k, (sq, tilt, spin) in enumerate(POSES):
        img, truth = render(homography(sq * 1.1, tilt, spin), blur=0.8, noise=2.0, k1=-0.3, seed=10 + k)
        start = start_corners(img)
        fit = refine(img, start)
        assert fit.all_ok
        ours.append(fit.corners)
        theirs.append(start)
        truths.append(truth)
    ours_rms = rms_to_truth(np.concatenate(ours), np.concatenate(truths))
    sub_rms = rms_to_truth(np.concatenate(theirs), np.concatenate(truths))
    assert ours_rms <= 0.05, (ours_rms, sub_rms)
    assert ours_rms <= sub_rms, (ours_rms, sub_rms)


def test_without_edge_directions():
    """Started without the grid's directions (estimated from a circle of grey levels), the same corners."""
    img, _ = render(homography(20.0, 30.0, 40.0), blur=0.8, noise=2.0, seed=7)
    start = start_corners(img)
    with_dirs = refine(img, start)
    free = refine_corners(img, start, spacing=grid_spacing(start, ROWS, COLS))
    assert with_dirs.all_ok and free.all_ok
    assert np.max(np.linalg.norm(with_dirs.corners - free.corners, axis=1)) < 1e-3


def test_grid_helpers_on_an_affine_grid():
    """grid_spacing / grid_angles on an exact sheared grid: spacing = the shortest neighbour distance,
    angles = the grid lines' directions."""
    a, b = np.array([10.0, 2.0]), np.array([-3.0, 9.0])
    jj, ii = np.meshgrid(np.arange(COLS), np.arange(ROWS))
    pts = 50 + jj.ravel()[:, None] * a + ii.ravel()[:, None] * b
    short = min(np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(a + b), np.linalg.norm(a - b))
    assert np.allclose(grid_spacing(pts, ROWS, COLS), short)
    ang = grid_angles(pts, ROWS, COLS)
    assert np.allclose(ang[:, 0], math.atan2(a[1], a[0]))
    assert np.allclose(ang[:, 1], math.atan2(b[1], b[0]))


def test_detect_board_refinement_options():
    """detect_board: "model" (default) is closer to the truth than "cornersubpix" on the same image;
    an unknown option is an InputError."""
    img, truth = render(homography(20.0, 30.0, 10.0), blur=1.0, noise=3.0, seed=11)
    model = detect_board(img, ROWS, COLS)
    plain = detect_board(img, ROWS, COLS, refine="cornersubpix")
    assert model.ok and plain.ok, (model.reason, plain.reason)
    assert rms_to_truth(model.corners, truth) < rms_to_truth(plain.corners, truth)
    with pytest.raises(InputError):
        detect_board(img, ROWS, COLS, refine="fast")


def test_detect_board_refuses_a_non_saddle_corner():
    """A bright smear over one corner of an otherwise good board: the frame is inconsistent, not a
    corner fitted to glare."""
    img, truth = render(homography(22.0, 10.0, 5.0), blur=0.8, noise=2.0, seed=12)
    c = np.rint(truth[7]).astype(int)
    glare = img.copy()
    cv2.circle(glare, (int(c[0]), int(c[1])), 4, 255, -1)
    found, _ = cv2.findChessboardCorners(glare, (COLS, ROWS), flags=0)
    det = detect_board(glare, ROWS, COLS)
    if found:  # the classic detector may or may not find the board; if it does, the fit must refuse it
        assert det.status == "inconsistent", det
    else:
        assert not det.ok
