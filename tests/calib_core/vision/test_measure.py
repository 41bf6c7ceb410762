"""From a rendered stereo pair to ordered 3D corners and the board's pose: calib_core.vision.measure.

Truth: pairs rendered at known poses (default noise σ 2 grey levels, blur 0.6 px) in front of
the simulator's rig; the true corners are the pattern mapped by the pose.
"""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from calib_core import se3
from calib_core.errors import InputError
from calib_core.formats import default_robot
from calib_core.vision.measure import MeasurementError, measure_pair, read_image, remeasure_poses
from calib_core.vision.render import render_pair
from calib_core.vision.triangulate import triangulate

from .vision_support import (
    COLS,
    N_CORNERS,
    PATTERN,
    ROWS,
    SQUARE,
    board_pose,
    corners_in_camera,
    in_both,
    pose_error,
    truth_px,
)

N_POSES = 12


@pytest.fixture(scope="module")
def measured(stereo):
    """12 random visible poses (spin 0–360°, tilt ≤ 40°, 0.7–1.0 m), rendered and measured with
    and without the reprojection refinement."""
    rng = np.random.default_rng(20)
    cases = []
    while len(cases) < N_POSES:
        T = board_pose(
            rng.uniform(70, 130),
            rng.uniform(-40, 40),
            rng.uniform(700, 1000),
            spin=rng.uniform(0, 2 * np.pi),
            tilt=np.radians(rng.uniform(0, 40)),
            tilt_axis=rng.uniform(0, 2 * np.pi),
        )
        if not in_both(stereo, T, margin=30):
            continue
        left, right = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=rng)
        case = {"T": T, "X": corners_in_camera(T), "truth": truth_px(stereo, T), "images": (left, right)}
        try:
            case["refined"] = measure_pair(stereo, left, right, ROWS, COLS, PATTERN, refine=True)
            case["plain"] = measure_pair(stereo, left, right, ROWS, COLS, PATTERN, refine=False)
        except MeasurementError as exc:
            case["error"] = f"{exc.status}: {exc}"
        cases.append(case)
    return cases


def _ok(measured):
    return [c for c in measured if "error" not in c]


def test_every_pair_is_measured(measured):
    failed = [f"pose {k}: {c['error']}" for k, c in enumerate(measured) if "error" in c]
    assert not failed, "\n".join(failed)


def test_both_images_are_in_the_same_pattern_order(measured):
    """Left and right corners k are the true corner k (< 0.5 px), and the pair is epipolarly
    consistent (RMS Sampson distance < 0.3 px; measured ≈ 0.02–0.03 px)."""
    for k, c in enumerate(_ok(measured)):
        m = c["refined"]
        for px, truth in ((m.left_px, c["truth"][0]), (m.right_px, c["truth"][1])):
            assert np.linalg.norm(px - truth, axis=1).max() < 0.5, f"pose {k}"
        assert m.epipolar_rms_px < 0.3, f"pose {k}: {m.epipolar_rms_px}"
        assert m.points_camera.shape == (N_CORNERS, 3)
        assert m.covariance.shape == (N_CORNERS, 3, 3)


def _pixel_errors(cases):
    return np.concatenate(
        [np.concatenate([c["refined"].left_px - c["truth"][0], c["refined"].right_px - c["truth"][1]]) for c in cases]
    )


def test_3d_error_is_what_the_pixel_noise_explains(stereo, measured):
    """3D corner RMS error ≤ 1.5 × the reference: the TRUE projections plus Gaussian noise of the
    σ seen in the detections (detected − true, per coordinate), triangulated (20 draws).

    The reference is what an ideal detector with that noise would give; 1.5× leaves room for the
    detection errors not being independent Gaussian (neighbouring corners share image noise and
    the renderer's ≈ 0.02 px residual), while a wrong correspondence, a wrong undistortion or a
    biased triangulation adds far more (measured ratio ≈ 1.0).
    """
    cases = _ok(measured)
    sigma = float(np.sqrt(np.mean(_pixel_errors(cases) ** 2)))  # per coordinate
    assert 0.001 < sigma < 0.02, (
        sigma
    )  # the saddle fit: ≈ 0.003 px per coordinate on these renders (cornerSubPix ≈ 0.03)
    err2 = np.concatenate([np.sum((c["refined"].points_camera - c["X"]) ** 2, axis=1) for c in cases])
    rng = np.random.default_rng(21)
    ref2 = []
    for _ in range(20):
        for c in cases:
            tl, tr = c["truth"]
            tri = triangulate(stereo, tl + rng.normal(0, sigma, tl.shape), tr + rng.normal(0, sigma, tr.shape))
            ref2.append(np.sum((tri.points - c["X"]) ** 2, axis=1))
    front_end, reference = np.sqrt(err2.mean()), np.sqrt(np.concatenate(ref2).mean())
    assert front_end <= 1.5 * reference, (front_end, reference, sigma)


def test_pixel_sigma_is_estimated_from_the_pair(measured):
    """The σ measure_pair estimates (epipolar RMS, floor MIN_PIXEL_SIGMA = 0.004 px) is within a factor 1.5 of the
    detection noise actually present (per coordinate, against the truth), pose by pose."""
    for k, c in enumerate(_ok(measured)):
        m = c["refined"]
        actual = np.sqrt(np.mean(np.concatenate([m.left_px - c["truth"][0], m.right_px - c["truth"][1]]) ** 2))
        assert actual / 1.5 < m.pixel_sigma < 1.5 * actual, (k, m.pixel_sigma, actual)


def test_point_covariance_is_plausible(measured):
    """Mean squared Mahalanobis distance of the 3D corner errors over all 648 corners ≈ 3.

    The covariance uses the estimated σ, which itself scatters by ~20 % per pair; the errors of
    a pair's corners are correlated: accept 1.5–6 (a covariance off by 2× in σ gives 0.75 or 12;
    measured 2.5 with cornerSubPix corners and a 0.02 px floor on σ).
    """
    d2 = []
    for c in _ok(measured):
        m = c["refined"]
        e = m.points_camera - c["X"]
        d2.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(m.covariance), e))
    mean = float(np.mean(np.concatenate(d2)))
    assert 1.5 < mean < 6.0, mean


def test_pose_is_accurate(measured):
    """T_camera_pattern: translation < 0.1 mm, rotation < 1e-3 rad, every pose.

    Expected: with σ ≈ 0.02 px the corners' depth σ is ≈ 0.05 mm at 0.85 m, so the board's tilt
    (corners ±40 mm from its centre) is known to ~2e-4 rad and its centre to ~0.01 mm (measured:
    mean 2.1e-4 rad, max 0.017 mm and 7.6e-4 rad over the 12 poses).
    """
    for k, c in enumerate(_ok(measured)):
        dt, dr = pose_error(c["refined"].T_camera_pattern, c["T"])
        assert dt < 0.1 and dr < 1e-3, (k, dt, dr)
        R = c["refined"].T_camera_pattern[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_pose_covariance_is_plausible(measured):
    """Mean Mahalanobis² of the pose error (left perturbation, as documented) ≈ 6 (6 dof).

    12 poses: sampling std of the mean ≈ 1; detection errors are not quite independent and σ has
    a 0.004 px floor: accept 2–15 (measured 3.4 with cornerSubPix corners and a 0.02 px floor).
    """
    d2 = []
    for c in _ok(measured):
        m = c["refined"]
        xi = se3.log_se3(m.T_camera_pattern @ np.linalg.inv(c["T"]))
        d2.append(xi @ np.linalg.solve(m.pose_covariance, xi))
    assert 2.0 < np.mean(d2) < 15.0, d2


def test_refinement_on_the_pixels(stereo, measured):
    """refine=True minimises the reprojection error: never above that of the unrefined pose; and
    it does not make the rotation worse on average (mean error ratio < 1.02).

    Measured: the rotation errors agree to ~1e-4 relative (mean ratio ≈ 1.000): the
    covariance-weighted point fit is already first-order efficient, so the refinement cannot
    improve measurably (also at 0.3–1 px of noise). A strict improvement (ratio < 0.95) is
    therefore not asserted.
    """
    ratios = []
    for k, c in enumerate(_ok(measured)):
        m1, m0 = c["refined"], c["plain"]
        ul = stereo.undistort_pixels(m0.left_px, "left")
        ur = stereo.undistort_pixels(m0.right_px, "right")
        a, b = stereo.project(PATTERN @ m0.T_camera_pattern[:3, :3].T + m0.T_camera_pattern[:3, 3], distort=False)
        rms_plain = np.sqrt(np.mean(np.concatenate([a - ul, b - ur]) ** 2))
        assert m1.reprojection_rms_px <= rms_plain + 1e-9, (k, m1.reprojection_rms_px, rms_plain)
        assert np.isnan(m0.reprojection_rms_px)
        np.testing.assert_array_equal(m1.points_camera, m0.points_camera)  # only the pose differs
        ratios.append(pose_error(m1.T_camera_pattern, c["T"])[1] / pose_error(m0.T_camera_pattern, c["T"])[1])
    assert np.mean(ratios) < 1.02, ratios


def test_explicit_pixel_sigma_scales_the_covariance(stereo, measured):
    c = _ok(measured)[0]
    left, right = c["images"]
    m = measure_pair(stereo, left, right, ROWS, COLS, PATTERN, pixel_sigma=0.1)
    assert m.pixel_sigma == 0.1
    ref = c["refined"]
    np.testing.assert_allclose(m.covariance, ref.covariance * (0.1 / ref.pixel_sigma) ** 2, rtol=1e-9)
    np.testing.assert_allclose(m.points_camera, ref.points_camera, atol=1e-12)


# ------------------------------------------------------------------- pairs that must fail
def _check_not_wrong(stereo, c, left, right, what):
    """MeasurementError, or a measurement of the true board (corners < 1 mm, in pattern order)."""
    try:
        m = measure_pair(stereo, left, right, ROWS, COLS, PATTERN)
    except MeasurementError as exc:
        assert exc.status in ("mismatch", "not_found", "partial", "blurred", "ambiguous")
        return exc
    err = np.linalg.norm(m.points_camera - c["X"], axis=1).max()
    assert err < 1.0, (
        f"{what}: a wrong measurement instead of an error: board at {np.round(m.T_camera_pattern[:3, 3], 1)} mm "
        f"(true {np.round(c['T'][:3, 3], 1)}), corner error up to {err:.0f} mm, "
        f"epipolar RMS {m.epipolar_rms_px:.2f} px, reprojection RMS {m.reprojection_rms_px:.1f} px"
    )
    return m


@pytest.mark.parametrize("which", ["right twice", "left twice"])
def test_one_image_passed_twice_is_not_measured(stereo, measured, which):
    """The same image as left and right: identical pixels are nearly epipolar-consistent for a
    horizontal rig (the epipolar lines are the rows), so only the geometry can catch it."""
    c = _ok(measured)[0]
    left, right = c["images"]
    image = right if which == "right twice" else left
    _check_not_wrong(stereo, c, image, image, which)


def test_swapped_images_are_a_mismatch(stereo, measured):
    c = _ok(measured)[0]
    left, right = c["images"]
    got = _check_not_wrong(stereo, c, right, left, "swapped")
    assert isinstance(got, MeasurementError)


@pytest.mark.parametrize("side", ["left", "right"])
def test_an_image_rotated_by_a_half_turn_is_not_measured_wrongly(stereo, measured, side):
    """One image read upside down (a half turn): its corners no longer correspond to the other
    image's; the result is an error (and never a mis-ordered measurement)."""
    for c in _ok(measured)[:3]:
        left, right = c["images"]
        if side == "left":
            left = np.ascontiguousarray(left[::-1, ::-1])
        else:
            right = np.ascontiguousarray(right[::-1, ::-1])
        _check_not_wrong(stereo, c, left, right, f"{side} rotated")


def test_wrong_image_size_is_an_input_error(stereo, measured):
    left, right = _ok(measured)[0]["images"]
    with pytest.raises(InputError, match="640×480"):
        measure_pair(stereo, cv2.resize(left, (640, 480)), right, ROWS, COLS, PATTERN)


def test_no_board_is_a_measurement_error(stereo):
    blank = np.full((stereo.height, stereo.width), 100, np.uint8)
    with pytest.raises(MeasurementError) as info:
        measure_pair(stereo, blank, blank, ROWS, COLS, PATTERN)
    assert info.value.status == "not_found" and "left image" in str(info.value)
    assert isinstance(info.value, InputError)  # the CLI's exit code 2


def test_read_image(stereo, tmp_path, measured):
    left = _ok(measured)[0]["images"][0]
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), left)
    np.testing.assert_array_equal(read_image(good, stereo), left)
    colour = tmp_path / "colour.png"
    cv2.imwrite(str(colour), cv2.cvtColor(left, cv2.COLOR_GRAY2BGR))
    np.testing.assert_array_equal(read_image(colour, stereo), left)
    text = tmp_path / "notes.png"
    text.write_text("not an image\n")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(left, (640, 480)))
    for path, fragment in ((tmp_path / "missing.png", "no such image"), (text, "not an image"), (small, "640×480")):
        with pytest.raises(InputError, match=fragment):
            read_image(path, stereo)


def test_measurement_json(measured):
    m = _ok(measured)[0]["refined"]
    data = json.loads(json.dumps(m.to_json()))
    assert np.array(data["points_camera"]).shape == (N_CORNERS, 3)
    assert np.array(data["T_camera_pattern"]).shape == (4, 4)
    assert np.array(data["points_covariance"]).shape == (N_CORNERS, 3, 3)
    assert np.array(data["pose_covariance"]).shape == (6, 6)
    assert np.array(data["left_px"]).shape == (N_CORNERS, 2)


# ---------------------------------------------------------------------------- remeasure
def test_remeasure_leaves_out_a_failed_pair(stereo, simulated, tmp_path):
    """remeasure_poses on 4 simulated poses, one with a blank left image: that pose is reported
    and dropped (never kept with its stale simulated points); the others get new points with
    covariance, within 1 mm of the truth and in pattern order."""
    meas = json.loads(simulated["measurements"].read_text())
    meas["poses"] = meas["poses"][:4]
    for pose in meas["poses"]:
        for side in ("left", "right"):
            src = simulated["dir"] / pose["images"][side]
            shutil.copy(src, tmp_path / src.name)
            pose["images"][side] = src.name
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((stereo.height, stereo.width), 100, np.uint8))
    meas["poses"][2]["images"]["left"] = "blank.png"
    robot = default_robot()
    out, failed = remeasure_poses(meas, tmp_path, stereo, robot.pattern, ROWS, COLS)
    assert list(failed) == [2] and "not_found" in failed[2]
    assert len(out["poses"]) == 3
    truth = np.array(simulated["truth"]["T_camera_platform"])
    for pose, T in zip(out["poses"], truth[[0, 1, 3]], strict=True):
        X = robot.pattern_in_camera(T)
        assert np.linalg.norm(np.array(pose["points_camera"]) - X, axis=1).max() < 1.0
        assert np.array(pose["points_covariance"]).shape == (N_CORNERS, 3, 3)
        assert "T_camera_platform" not in pose
    assert len(meas["poses"]) == 4  # the input is not modified


def test_remeasure_needs_images(stereo, simulated):
    meas = json.loads(simulated["measurements"].read_text())
    del meas["poses"][1]["images"]
    with pytest.raises(InputError, match=r"poses\[1\]"):
        remeasure_poses(meas, simulated["dir"], stereo, default_robot().pattern, ROWS, COLS)
