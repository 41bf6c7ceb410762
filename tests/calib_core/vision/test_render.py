"""The synthetic stereo renderer (calib_core.vision.render) and ``hybridcal simulate --images``.

The renderer is the ground truth of the vision front end's tests, so the main check is
geometric: corners detected in its images must land where ``StereoCamera.project`` puts the
true corners (with the default rig's distortion), to well under a tenth of a pixel.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib_core.formats import default_robot, load_measurements
from calib_core.robot import pattern_grid
from calib_core.vision.camera import StereoCamera, default_stereo_camera
from calib_core.vision.render import board_texture, normalized_grid, render_pair, render_view
from calib_core.workspace import ViewLimits, visible

from .vision_support import rotvec_pose

ROWS, COLS, SQUARE = 6, 9, 10.0  # the shipped robot's board: 7 × 10 squares
PATTERN = pattern_grid(ROWS, COLS, SQUARE)
NOISELESS = {"noise_sigma": 0.0, "blur_sigma_px": 0.3}


@pytest.fixture(scope="module")
def camera() -> StereoCamera:
    return default_stereo_camera()


# Board 700–1200 mm deep, tilted up to 40°, spun about its normal; every corner ≥ 40 px inside
# both images (a detector needs room around a corner: closer to the border it, not the
# renderer, loses accuracy), as test_poses_are_well_inside_both_images checks.
POSES = [
    rotvec_pose(750, x=100),
    rotvec_pose(900, np.radians(40), 0, 100, -20),
    rotvec_pose(1200, 0, np.radians(-40), 40, 40, 0.3),
    rotvec_pose(1000, np.radians(25), np.radians(25), 120, 50, 1.0),
    rotvec_pose(800, np.radians(-30), np.radians(10), 100, -60, 2.5),
    rotvec_pose(1100, np.radians(35), np.radians(-15), 60, 30, -0.7),
    rotvec_pose(700, np.radians(-10), np.radians(38), 110, -10, 0.9),
    rotvec_pose(950, 0, np.radians(40), 80, 0, 0.2),
]


def _truth(camera: StereoCamera, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = PATTERN @ T[:3, :3].T + T[:3, 3]
    return camera.project(X)


def _matched_error(detected: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-corner distance (N,) px, in whichever of the detector's two orders fits the truth."""
    forward = np.linalg.norm(detected - truth, axis=1)
    backward = np.linalg.norm(detected[::-1] - truth, axis=1)
    return forward if np.mean(forward**2) <= np.mean(backward**2) else backward


def _detection_errors(camera: StereoCamera, options: dict) -> tuple[np.ndarray, np.ndarray]:
    """Corner errors (px) over POSES × 2 sides: findChessboardCornersSB, and SB + cornerSubPix."""
    rng = np.random.default_rng(7)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    sb, refined = [], []
    for k, T in enumerate(POSES):
        images = render_pair(camera, T, ROWS, COLS, SQUARE, rng=rng, **options)
        for side, image, truth in zip(("left", "right"), images, _truth(camera, T), strict=True):
            ok, corners = cv2.findChessboardCornersSB(image, (COLS, ROWS))
            assert ok, f"pose {k} {side}: the chessboard was not found"
            sb.append(_matched_error(corners.reshape(-1, 2), truth))
            corners = cv2.cornerSubPix(image, corners.astype(np.float32), (5, 5), (-1, -1), crit)
            refined.append(_matched_error(corners.reshape(-1, 2), truth))
    return np.concatenate(sb), np.concatenate(refined)


@pytest.fixture(scope="module")
def noiseless_errors(camera):
    return _detection_errors(camera, NOISELESS)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e**2)))


# ----------------------------------------------------------------------------- geometry
def test_poses_are_well_inside_both_images(camera):
    for k, T in enumerate(POSES):
        for side, px in zip(("left", "right"), _truth(camera, T), strict=True):
            assert camera.in_image(px, margin=40).all(), f"pose {k} {side}"


def test_pixel_rays_round_trip_through_the_distortion(camera):
    """Each pixel's cached ray, projected with the camera's distortion, lands back on that pixel.

    Tolerance 1e-3 px: the rays are stored as float32 (≈ 3e-8 · f ≈ 1e-4 px), the iteration
    converges to 1e-12; a wrong convention (P=K instead of normalised, a swapped side) is ≥ 1 px.
    """
    for side, (M, D) in (("left", (camera.M1, camera.D1)), ("right", (camera.M2, camera.D2))):
        grid = normalized_grid(camera, side)
        h, w = grid.shape[:2]
        assert (w, h) == camera.image_size
        v, u = np.mgrid[0:h:17, 0:w:23]  # ~3000 pixels, corners of the image included
        v, u = np.append(v.ravel(), h - 1), np.append(u.ravel(), w - 1)
        rays = np.column_stack([grid[v, u].astype(float), np.ones(len(u))])
        px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), M, D)
        err = np.linalg.norm(px.reshape(-1, 2) - np.column_stack([u, v]), axis=1)
        assert err.max() < 1e-3, side


def test_detected_corners_match_the_projection_without_noise(noiseless_errors):
    """No noise, 0.3 px blur: RMS < 0.1 px, max < 0.3 px (measured ≈ 0.05 / 0.20).

    The limit is the SB detector's own accuracy (its error grows at the outer corners and with
    blur); a half-texel shift of the texture (≈ 0.16 px here) or unfiltered, aliased sampling
    (measured RMS 0.15 px, max 0.5 px) fails this.
    """
    e = noiseless_errors[0]
    assert _rms(e) < 0.1 and e.max() < 0.3, (_rms(e), e.max())


def test_refined_corners_match_the_projection_closely(noiseless_errors):
    """After cornerSubPix (which, unlike SB, has no bias on these images): RMS < 0.07 px, max < 0.15.

    Measured ≈ 0.045 / 0.11: the renderer is exact to a few hundredths of a pixel.
    """
    e = noiseless_errors[1]
    assert _rms(e) < 0.07 and e.max() < 0.15, (_rms(e), e.max())


def test_detected_corners_match_the_projection_with_default_noise(camera):
    """Default noise (σ 2 grey levels) and blur (0.6 px): RMS < 0.2 px (measured ≈ 0.07)."""
    e = _detection_errors(camera, {})[0]
    assert _rms(e) < 0.2, _rms(e)


# ----------------------------------------------------------------------------- colours
def test_texture_colours_and_area(camera):
    """Square (0, 0), next to corner 0, is black; the opposite corner square (6, 9) is white.

    With a texel size that does not divide the square (7.3 px/mm) the black area still equals
    35 squares (half of 7 × 10) to 0.1 %: edges are area-exact, not snapped to texels.
    """
    tex = board_texture(ROWS, COLS, SQUARE, px_per_mm=7.3)

    def at(x, y):
        u, v = tex.affine @ [x, y, 1.0]
        return int(tex.image[round(v), round(u)])

    s = SQUARE
    assert at(-COLS / 2 * s, -ROWS / 2 * s) == 0  # square (0, 0): black
    assert at(COLS / 2 * s, ROWS / 2 * s) == 255  # square (rows, cols) = (6, 9): white
    assert at(-COLS / 2 * s + s, -ROWS / 2 * s) == 255  # its neighbour (0, 1): white
    assert at(0.0, -(ROWS / 2 + 0.5) * s) == 255  # the margin: white
    sx, sy = tex.texels_per_mm
    black_mm2 = np.sum(1.0 - tex.image / 255.0) / (sx * sy)
    assert black_mm2 == pytest.approx(35 * s * s, rel=1e-3)


def test_rendered_colours_follow_the_pattern_convention(camera):
    """In a frontal view the pixel at square (0, 0)'s centre is dark, at square (6, 9)'s bright."""
    T = rotvec_pose(800, x=60)
    left, right = render_pair(camera, T, ROWS, COLS, SQUARE, rng=np.random.default_rng(0))
    centres = np.array([[-COLS / 2 * SQUARE, -ROWS / 2 * SQUARE, 0], [COLS / 2 * SQUARE, ROWS / 2 * SQUARE, 0]])
    for image, px in zip((left, right), camera.project(centres @ T[:3, :3].T + T[:3, 3]), strict=True):
        (u0, v0), (u1, v1) = np.round(px).astype(int)
        assert image[v0, u0] < 60  # black squares render at 30 grey levels (+ noise)
        assert image[v1, u1] > 190  # white at 220


def test_back_of_the_board_is_not_a_chessboard(camera):
    """Seen from behind (platform z towards the camera) the board is plain grey card.

    Control: the same board position seen from the front is found by both detectors, so the
    failure is the rendering's, not the detector's.
    """
    front = rotvec_pose(800, x=60)
    back = front @ rotvec_pose(0.0, rx=np.pi)  # half turn about the board's x axis: z flips
    left_px, _ = _truth(camera, front)
    x0, y0 = np.floor(left_px.min(0)).astype(int) - 60
    x1, y1 = np.ceil(left_px.max(0)).astype(int) + 60
    for T, found in ((front, True), (back, False)):
        image = render_view(camera, "left", T, board_texture(ROWS, COLS, SQUARE), rng=np.random.default_rng(1))
        crop = np.ascontiguousarray(image[y0:y1, x0:x1])  # the classic detector is slow on failure
        assert bool(cv2.findChessboardCorners(crop, (COLS, ROWS))[0]) is found
        assert bool(cv2.findChessboardCornersSB(image, (COLS, ROWS))[0]) is found
    # The back is uniform: across the board's projection only noise varies (σ 2 grey levels).
    (u0, v0), (u1, v1) = left_px.min(0).astype(int), left_px.max(0).astype(int)
    inner = image[v0:v1, u0:u1]
    assert inner.std() < 4.0 and abs(inner.mean() - 128) < 3


def test_board_behind_the_camera_leaves_the_background(camera):
    """A board behind the camera must not appear (mirrored) in the image."""
    opts = {"noise_sigma": 0.0, "blur_sigma_px": 0.0}
    tex = board_texture(ROWS, COLS, SQUARE)
    behind = render_view(camera, "left", rotvec_pose(-800.0), tex, **opts)
    nothing = render_view(camera, "left", rotvec_pose(800.0, x=5000.0), tex, **opts)  # far outside the view
    assert np.array_equal(behind, nothing)
    assert 30 < nothing.mean() < 150 and nothing.std() > 3  # a non-uniform, not black background


# ---------------------------------------------------------------------------- workspace
def test_visible_requires_the_corners_inside_both_images(robot, camera):
    """With ``stereo`` set, a pose inside the angular field of view but off the images is refused."""
    cfg = ViewLimits(stereo=camera)
    T = np.stack([rotvec_pose(1000.0), rotvec_pose(1000.0, x=420.0)])  # x/z = 0.42 < 0.5, but u ≈ 1400 px
    assert visible(robot, T, ViewLimits()).tolist() == [True, True]
    assert visible(robot, T, cfg).tolist() == [True, False]
    # and the margin counts: a corner 10 px inside the left image is refused with 20 px margin
    xs = robot.pattern[:, 0].max()
    x = (camera.width - 1 - 10 - camera.M1[0, 2]) / camera.M1[0, 0] * 1000.0 - xs
    assert not visible(robot, rotvec_pose(1000.0, x=x)[None], cfg)[0]
    assert visible(robot, rotvec_pose(1000.0, x=x)[None], ViewLimits(stereo=camera, image_margin_px=5.0))[0]


_SCRIPT = Path(sys.executable).with_name("hybridcal")
HYBRIDCAL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "calib_core.cli"]
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    """Three runs started together: images into a new folder, into a non-empty one, --stereo alone."""
    d = tmp_path_factory.mktemp("images")
    (d / "full").mkdir()
    (d / "full" / "old.png").write_bytes(b"")
    jobs = {
        "ok": ["simulate", "-o", "X.json", "--poses", "4", "--seed", "1", "--images", "imgs"],
        "full": ["simulate", "-o", "Y.json", "--poses", "4", "--seed", "1", "--images", "full"],
        "stereo_only": ["simulate", "-o", "Z.json", "--poses", "4", "--stereo", "imgs/stereo.yaml"],
    }

    def run(args):
        return subprocess.run(
            [*HYBRIDCAL, *args], cwd=d, env=ENV, capture_output=True, text=True, timeout=120, check=False
        )

    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {name: pool.submit(run, args) for name, args in jobs.items()}
        return d, {name: f.result() for name, f in futures.items()}


def test_simulate_images_writes_a_consistent_data_set(cli_runs, camera, measurements_validator):
    d, runs = cli_runs
    proc = runs["ok"]
    assert proc.returncode == 0, proc.stderr
    loaded = StereoCamera.load(d / "imgs" / "stereo.yaml")
    for key in ("M1", "D1", "M2", "D2", "R", "T"):
        np.testing.assert_allclose(getattr(loaded, key), getattr(camera, key), atol=1e-12)
    pngs = sorted(p.name for p in (d / "imgs").glob("*.png"))
    assert pngs == [f"pose_{i:03d}_{s}.png" for i in range(4) for s in ("left", "right")]
    meas = json.loads((d / "X.json").read_text())
    measurements_validator.validate(meas)
    load_measurements(d / "X.json")  # the extra field does not disturb the parser
    truth = json.loads((d / "X.truth.json").read_text())
    assert (d / truth["stereo"]).resolve() == (d / "imgs" / "stereo.yaml").resolve()
    robot = default_robot()
    for i, (pose, T) in enumerate(zip(meas["poses"], truth["T_camera_platform"], strict=True)):
        pair = [cv2.imread(str(d / pose["images"][s]), cv2.IMREAD_UNCHANGED) for s in ("left", "right")]
        for image in pair:
            assert image is not None and image.dtype == np.uint8
            assert image.shape == (camera.height, camera.width)
        truth_px = camera.project(robot.pattern_in_camera(np.asarray(T)))
        for px in truth_px:
            assert camera.in_image(px, margin=20.0).all(), f"pose {i}: a corner is off an image"
        if i == 0:  # the images show the board where the truth file says (camera and pose agree)
            for image, px in zip(pair, truth_px, strict=True):
                ok, corners = cv2.findChessboardCornersSB(image, (COLS, ROWS))
                assert ok and _matched_error(corners.reshape(-1, 2), px).max() < 0.5


def test_simulate_images_refuses_a_non_empty_folder(cli_runs):
    d, runs = cli_runs
    proc = runs["full"]
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "not empty" in lines[0] and "Traceback" not in proc.stderr
    assert not (d / "Y.json").exists() and not (d / "Y.truth.json").exists()
    assert sorted(p.name for p in (d / "full").iterdir()) == ["old.png"]


def test_simulate_stereo_needs_images(cli_runs):
    d, runs = cli_runs
    proc = runs["stereo_only"]
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "--images" in proc.stderr
    assert not (d / "Z.json").exists()
