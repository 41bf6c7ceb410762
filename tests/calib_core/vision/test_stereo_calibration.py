"""Calibrating the stereo camera from chessboard pairs: calib_core.vision.stereo_calibration and
``hybridcal stereo-calibrate``.

12 pairs of the board are rendered in front of the simulator's rig (0.55–0.9 m, tilted 20–45°,
spun freely) and the calibration must recover that rig. The CLI runs as a subprocess on a
5-pair subset at the same time as the in-process calibration, so the two share the two cores
instead of queueing.
"""

from __future__ import annotations

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.robot import pattern_grid
from calib_core.vision.camera import StereoCamera
from calib_core.vision.render import render_pair
from calib_core.vision.stereo_calibration import (
    MIN_PAIRS,
    find_pairs,
    format_stereo_report,
    outlier_limit,
    stereo_calibrate,
)

from .vision_support import COLS, ENV, HYBRIDCAL, ROWS, SQUARE, assert_one_line_error, board_pose, in_both, run_cli

N_PAIRS = 12


def _render_pairs(camera, folder, n, seed):
    """``n`` visible board poses drawn at random (fixed seed), written as NAME_left/right.png."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    while len(names) < n:
        z = rng.uniform(550, 900)
        tilt, axis, spin = np.radians(rng.uniform(20, 45)), rng.uniform(0, 2 * np.pi), rng.uniform(-np.pi, np.pi)
        T = board_pose(rng.uniform(-20, 220), rng.uniform(-150, 150), z, spin=spin, tilt=tilt, tilt_axis=axis)
        if not in_both(camera, T, margin=25):
            continue
        left, right = render_pair(camera, T, ROWS, COLS, SQUARE, rng=rng)
        name = f"view{len(names):02d}"
        assert cv2.imwrite(str(folder / f"{name}_left.png"), left)
        assert cv2.imwrite(str(folder / f"{name}_right.png"), right)
        names.append(name)
    return names


@pytest.fixture(scope="module")
def calibrated(stereo, tmp_path_factory):
    d = tmp_path_factory.mktemp("stereo_cal")
    names = _render_pairs(stereo, d / "pairs", N_PAIRS, seed=11)
    subset = d / "subset"
    subset.mkdir()
    for name in names[:MIN_PAIRS]:
        for side in ("left", "right"):
            shutil.copy(d / "pairs" / f"{name}_{side}.png", subset)
    cmd = [*HYBRIDCAL, "stereo-calibrate", "subset", "--rows", "6", "--cols", "9", "--square", "10", "-o", "S.yaml"]
    proc = subprocess.Popen(cmd, cwd=d, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        cal = stereo_calibrate(d / "pairs", ROWS, COLS, SQUARE)
    finally:
        out, err = proc.communicate(timeout=180)
    return {"dir": d, "cal": cal, "names": names, "cli": (proc.returncode, out, err)}


def test_every_pair_is_used(calibrated):
    cal = calibrated["cal"]
    assert cal.skipped == {}
    assert sorted(cal.per_pair_rms_px) == calibrated["names"]


def test_reprojection_rms(calibrated):
    """RMS < 0.3 px overall and per image (the corners are accurate to ~0.1 px)."""
    cal = calibrated["cal"]
    assert cal.rms_px < 0.3
    assert max(max(v) for v in cal.per_pair_rms_px.values()) < 0.3


def test_focal_lengths(calibrated, stereo):
    """fx, fy of both cameras within 0.5 % (9 px). 12 views of a 80 × 50 mm grid at 0.55–0.9 m:
    from the classic detector's corners (≈ 0.04 px RMS, the default) the same images give 0.01 %;
    from sb corners ≈ 0.4 %."""
    c = calibrated["cal"].camera
    for name, M, M0 in (("left", c.M1, stereo.M1), ("right", c.M2, stereo.M2)):
        for i, axis in ((0, "fx"), (1, "fy")):
            assert abs(M[i, i] / M0[i, i] - 1) < 0.005, f"{name} {axis}: {M[i, i]:.2f} vs {M0[i, i]:.2f}"


def test_principal_points(calibrated, stereo):
    """cx, cy of both cameras within 3 px, the least determined intrinsics: calibrated from the
    classic detector's corners (the default) this pose set gives ≤ 1.1 px; from sb corners up to 6 px."""
    c = calibrated["cal"].camera
    errors = {
        f"{name} {axis}": M[1 if axis == "cy" else 0, 2] - M0[1 if axis == "cy" else 0, 2]
        for name, M, M0 in (("left", c.M1, stereo.M1), ("right", c.M2, stereo.M2))
        for axis in ("cx", "cy")
    }
    assert all(abs(e) < 3.0 for e in errors.values()), {k: round(float(v), 2) for k, v in errors.items()}


def test_distortion(calibrated, stereo):
    """The distortion model reproduces the true one where the board was seen: the distorted
    position of rays across the central image region agrees to < 1 px."""
    c = calibrated["cal"].camera
    xs, ys = np.meshgrid(np.linspace(-0.25, 0.25, 11), np.linspace(-0.2, 0.2, 9))
    rays = np.column_stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    for M, D, M0, D0 in ((c.M1, c.D1, stereo.M1, stereo.D1), (c.M2, c.D2, stereo.M2, stereo.D2)):
        a, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), M, D)
        b, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), M0, D0)
        # compare the displacement the distortion causes, not the intrinsics
        a0, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), M, np.zeros(5))
        b0, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), M0, np.zeros(5))
        assert np.abs((a - a0) - (b - b0)).max() < 1.0


def test_baseline_and_rotation(calibrated, stereo):
    """Baseline within 0.5 % (1 mm), R within 0.2° of the true 0.5° toe-in, T along −x
    (classic corners on the same images: 0.01 %, 0.006°)."""
    c = calibrated["cal"].camera
    assert abs(c.baseline_mm / stereo.baseline_mm - 1) < 0.005, c.baseline_mm
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(c.R @ stereo.R.T)[0]))
    assert angle < 0.2, angle
    assert np.dot(c.T, stereo.T) / (np.linalg.norm(c.T) * stereo.baseline_mm) > np.cos(np.radians(0.5))


def test_report_names_every_pair(calibrated):
    report = format_stereo_report(calibrated["cal"])
    assert all(name in report for name in calibrated["names"])
    assert "baseline" in report and "<- worst" in report


def test_cli_writes_a_loadable_stereo_file(calibrated, stereo):
    """``hybridcal stereo-calibrate DIR --rows 6 --cols 9 --square 10 -o S.yaml`` (5 pairs):
    exit 0, a file StereoCamera.load accepts, close to the rig (5 pairs: fx within 2 %,
    baseline within 2 %), and the report on stderr."""
    rc, _, err = calibrated["cli"]
    assert rc == 0, err
    assert "Stereo calibration from 5 pairs" in err
    cam = StereoCamera.load(calibrated["dir"] / "S.yaml")
    assert cam.image_size == stereo.image_size
    assert abs(cam.M1[0, 0] / stereo.M1[0, 0] - 1) < 0.02
    assert abs(cam.baseline_mm / stereo.baseline_mm - 1) < 0.02


def test_cli_too_few_pairs(calibrated, tmp_path):
    """One good pair and one without a board (5 needed): exit non-zero, one line on stderr
    naming the count, no output file."""
    pairs = tmp_path / "few"
    pairs.mkdir()
    name = calibrated["names"][0]
    for side in ("left", "right"):
        shutil.copy(calibrated["dir"] / "pairs" / f"{name}_{side}.png", pairs)
        cv2.imwrite(str(pairs / f"zblank_{side}.png"), np.full((960, 1280), 100, np.uint8))
    args = ["stereo-calibrate", "few", "--rows", "6", "--cols", "9", "--square", "10", "-o", "S.yaml"]
    proc = run_cli(args, tmp_path)
    line = assert_one_line_error(proc, "too few pairs")
    assert "only 1 of 2 pairs" in line and "at least 5" in line
    assert not (tmp_path / "S.yaml").exists()


def test_stereo_calibrate_refuses_bad_arguments(tmp_path):
    # A board symmetric under a half turn is fine here (contract §7): the folder is what is wrong.
    with pytest.raises(InputError, match="no image pairs"):
        stereo_calibrate(tmp_path, 6, 8, SQUARE)
    with pytest.raises(InputError, match="at least 2"):
        stereo_calibrate(tmp_path, 1, 8, SQUARE)
    with pytest.raises(InputError, match="square size"):
        stereo_calibrate(tmp_path, ROWS, COLS, 0.0)


# ------------------------------------------------- any chessboard, half turns, outlier views
SYM_ROWS, SYM_COLS = 7, 9  # 8 × 10 squares: the same after a half turn, colours never decide


@pytest.fixture(scope="module")
def symmetric_pairs(stereo, tmp_path_factory):
    """9 pairs of a symmetric board, spun freely (so about half are read rotated), plus one pair
    whose right image is shifted 4 px down (the board moved between the exposures): the outlier."""
    d = tmp_path_factory.mktemp("symmetric")
    rng = np.random.default_rng(7)
    names = []
    while len(names) < 10:
        z = rng.uniform(550, 900)
        tilt, axis, spin = np.radians(rng.uniform(20, 45)), rng.uniform(0, 2 * np.pi), rng.uniform(-np.pi, np.pi)
        T = board_pose(rng.uniform(-20, 220), rng.uniform(-150, 150), z, spin=spin, tilt=tilt, tilt_axis=axis)
        pattern = pattern_grid(SYM_ROWS, SYM_COLS, SQUARE)
        X = pattern @ T[:3, :3].T + T[:3, 3]
        left_px, right_px = stereo.project(X)
        if not (stereo.in_image(left_px, 40).all() and stereo.in_image(right_px, 40).all()):
            continue
        left, right = render_pair(stereo, T, SYM_ROWS, SYM_COLS, SQUARE, rng=rng)
        name = f"view{len(names):02d}"
        if len(names) == 4:
            right = np.roll(right, 4, axis=0)  # 4 px down: off the epipolar lines, no depth explains it
            name = "moved"
        assert cv2.imwrite(str(d / f"{name}_left.png"), left)
        assert cv2.imwrite(str(d / f"{name}_right.png"), right)
        names.append(name)
    return d, names


def test_symmetric_board_calibrates_and_the_outlier_is_left_out(symmetric_pairs, stereo):
    d, names = symmetric_pairs
    cal = stereo_calibrate(d, SYM_ROWS, SYM_COLS, SQUARE)
    assert set(cal.outliers) == {"moved"} and not cal.outliers_kept
    assert "moved" not in cal.per_pair_rms_px and len(cal.per_pair_rms_px) == len(names) - 1
    assert cal.skipped == {}
    assert len(cal.half_turn_matched) == len(names)  # every view's right order was matched
    assert cal.rms_px < 0.3 and cal.rms_left_px < 0.3 and cal.rms_right_px < 0.3
    assert abs(cal.camera.baseline_mm / stereo.baseline_mm - 1) < 0.01
    report = format_stereo_report(cal)
    assert "moved" in report and "left out" in report and "per camera alone" in report
    js = cal.to_json()
    assert js["outliers"].keys() == {"moved"} and js["pairs_used"] == len(names) - 1
    assert js["outlier_rms_px"]["moved"] > 3 * np.median([v["left"] for v in js["per_view_rms_px"].values()])


def test_outlier_kept_on_request(symmetric_pairs):
    d, names = symmetric_pairs
    cal = stereo_calibrate(d, SYM_ROWS, SYM_COLS, SQUARE, keep_outliers=True)
    assert set(cal.outliers) == {"moved"} and cal.outliers_kept
    assert "moved" in cal.per_pair_rms_px and len(cal.per_pair_rms_px) == len(names)
    assert "outlier (kept)" in format_stereo_report(cal)


def test_outlier_limit():
    """max(3 × median, median + 5 MAD): the MAD term wins for spread-out errors, 3 × median otherwise."""
    assert outlier_limit([0.1] * 9) == pytest.approx(0.3)
    spread = [0.1, 0.2, 0.3, 0.4, 0.5]
    assert outlier_limit(spread) == pytest.approx(0.3 + 5 * 1.4826 * 0.1)


def test_cli_json_report_and_keep_outliers(symmetric_pairs, tmp_path):
    d, _ = symmetric_pairs
    args = ["stereo-calibrate", d, "--rows", "7", "--cols", "9", "--square", "10", "-o", "S.yaml", "--json", "r.json"]
    proc = run_cli([*args, "--keep-outliers"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    js = json.loads((tmp_path / "r.json").read_text())
    assert js["outliers_kept"] is True and "moved" in js["per_view_rms_px"] and "moved" in js["outliers"]
    assert js["baseline_mm"] > 0 and js["rms_px"]["left"] > 0
    StereoCamera.load(tmp_path / "S.yaml")
    proc = run_cli([*args[:-2], "--json", "missing/r.json"], tmp_path)
    assert_one_line_error(proc, "json folder missing")


# ----------------------------------------------------------------------------- find_pairs
def test_find_pairs_in_both_layouts(tmp_path):
    png = cv2.imencode(".png", np.zeros((4, 4), np.uint8))[1].tobytes()
    flat = tmp_path / "flat"
    flat.mkdir()
    for name in ("b_left.png", "b_right.png", "a_left.png", "a_right.png", "c_left.png", "notes_left.txt"):
        (flat / name).write_bytes(png)
    got = find_pairs(flat)
    assert [n for n, _, _ in got] == ["a", "b"]  # sorted; c has no right image
    assert got[0][1].name == "a_left.png" and got[0][2].name == "a_right.png"

    split = tmp_path / "split"
    (split / "left").mkdir(parents=True)
    (split / "right").mkdir()
    for name in ("x.png", "y.png"):
        (split / "left" / name).write_bytes(png)
    (split / "right" / "y.png").write_bytes(png)
    got = find_pairs(split)
    assert [(n, left.parent.name, right.parent.name) for n, left, right in got] == [("y", "left", "right")]


def test_find_pairs_errors(tmp_path):
    with pytest.raises(InputError, match="not a folder"):
        find_pairs(tmp_path / "missing")
    with pytest.raises(InputError, match="no image pairs"):
        find_pairs(tmp_path)
