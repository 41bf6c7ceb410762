"""Calibration from measured flange poses (contract §8) and the robot-noise term.

Truth from :func:`calib_core.simulate.simulate_flange` (a UR5-like arm, flange poses reported with
noise). Tolerances are statistical: a coordinate's error against its reported σ, an estimated
noise σ against its REML standard error, a coverage rate against its binomial spread; every
seed is fixed, so a failure is reproducible.
"""

from __future__ import annotations

import numpy as np
import pytest

from calib_core import se3
from calib_core.errors import ConvergenceError, IdentifiabilityError, InputError
from calib_core.formats import parse_measurements
from calib_core.identification import calibrate
from calib_core.identification.points_ml import Noise, fit_points_ml, whitening_matrices
from calib_core.identification.problem import build_problem
from calib_core.identification.robot_noise import _pose_terms, reml_robot_noise
from calib_core.simulate import FlangeSimulationConfig, simulate_flange


def _data(**kw) -> tuple[dict, object]:
    data = simulate_flange(FlangeSimulationConfig(**kw))
    return data.measurements, data


def _errors(result, data) -> np.ndarray:
    """(12,) twist error of (T_a, T_b) in the result's coordinates: ξ − ξ_true."""
    return np.concatenate([result.xi_a - se3.log_se3(data.T_a), result.xi_b - se3.log_se3(data.T_b)])


# ------------------------------------------------------------------------------ accuracy
def test_noise_free_flange_poses_give_the_truth():
    meas, data = _data(n_poses=8, lateral_mm=0, depth_mm=0, robot_translation_mm=0, robot_rotation_rad=0)
    for method in ("points-ml", "paper"):
        res = calibrate(parse_measurements(meas), method=method)
        np.testing.assert_allclose(res.T_a, data.T_a, atol=1e-6)  # mm / rad: rounding only
        np.testing.assert_allclose(res.T_b, data.T_b, atol=1e-6)


def test_flange_poses_flagged_half_turn_ambiguous_are_resolved():
    """Contract §7 with §8: poses whose corners may be in reverse order are resolved from the
    reported flange poses (no serial arm to ask), the reversed ones named in ``poses_reversed``."""
    meas, data = _data(n_poses=12, seed=4, lateral_mm=0, depth_mm=0, robot_translation_mm=0, robot_rotation_rad=0)
    for i in (2, 7):
        meas["poses"][i]["half_turn_ambiguous"] = True
    meas["poses"][7]["points_camera"] = meas["poses"][7]["points_camera"][::-1]
    res = calibrate(parse_measurements(meas))
    assert res.poses_reversed == [7]
    np.testing.assert_allclose(res.T_a, data.T_a, atol=1e-6)
    np.testing.assert_allclose(res.T_b, data.T_b, atol=1e-6)


def test_points_ml_with_robot_noise_is_within_its_std_and_reports_the_noise():
    meas, data = _data(n_poses=40, seed=4)
    res = calibrate(parse_measurements(meas))
    z = _errors(res, data) / res.std
    assert np.all(np.abs(z) < 4.5), z  # 12 coordinates: |z| > 4.5 has probability ~1e-4
    n = res.to_json()["noise"]
    assert n["model"] == "ray+robot" and n["robot_source"] == "estimated"
    assert 0 < n["robot_translation_mm"] < 2 and 0 <= n["robot_rotation_rad"] < 0.01
    share = n["residual_share"]
    assert share["robot"] > 0.5 and share["robot"] + share["camera"] == pytest.approx(1)
    # The camera's σ's come from the chessboard fits, which no flange error reaches.
    assert n["camera_lateral_mm"] == pytest.approx(0.1, rel=0.15) and n["camera_depth_mm"] == pytest.approx(
        0.3, rel=0.15
    )


def test_the_result_file_of_flange_poses_is_the_contracts(result_validator):
    meas, _ = _data(n_poses=12, seed=2)
    for method in ("points-ml", "paper"):
        out = calibrate(parse_measurements(meas), method=method).to_json()
        result_validator.validate(out)
        assert out["poses"] == 12 and len(out["residuals"]["after"]) == 12


def test_without_robot_noise_the_term_is_the_camera_only_estimator():
    """At D = 0 the per-pose GLS is exactly points-ml's: same normal matrix at the same point."""
    meas, _ = _data(n_poses=10, seed=5, robot_translation_mm=0, robot_rotation_rad=0)
    prob = build_problem(parse_measurements(meas))
    noise = Noise(0.1, 0.3, "file")
    res = calibrate(parse_measurements(meas), robot_noise="off")
    cam = fit_points_ml(prob, res.T_a, res.T_b, noise=noise)
    terms = _pose_terms(prob, whitening_matrices(prob.y, noise), cam.T_a, cam.T_b, np.zeros((6, 6)))
    np.testing.assert_allclose(terms.H, cam.normal_matrix, rtol=1e-9, atol=1e-9 * np.abs(cam.normal_matrix).max())
    assert terms.cost == pytest.approx(cam.cost, rel=1e-9)


# ------------------------------------------------------------------ noise estimation
@pytest.mark.parametrize(("t_mm", "r_deg"), [(0.5, 0.02), (1.0, 0.05), (0.2, 0.0)])
def test_the_estimated_robot_noise_recovers_the_truth(t_mm, r_deg):
    meas, _ = _data(n_poses=60, seed=11, robot_translation_mm=t_mm, robot_rotation_rad=np.deg2rad(r_deg))
    n = calibrate(parse_measurements(meas)).to_json()["noise"]
    # Within 3.5 REML standard errors (the SE of σ from 3P = 180 squared errors is ~5 %).
    assert n["robot_translation_mm"] == pytest.approx(t_mm, abs=3.5 * n["robot_translation_se_mm"])
    assert n["robot_translation_se_mm"] < 0.15 * t_mm
    if r_deg > 0:
        assert n["robot_rotation_rad"] == pytest.approx(np.deg2rad(r_deg), abs=3.5 * n["robot_rotation_se_rad"])
    else:  # the camera resolves rotations to ~1e-4 rad per pose: no robot rotation is ≪ 0.01°
        assert n["robot_rotation_rad"] < np.deg2rad(0.01)


def test_reml_on_synthetic_pose_errors_is_unbiased():
    """The REML step alone, on errors drawn from its own model, across 200 draws: its mean is the
    truth within the mean's spread (ML without the 12 parameters' correction is ~P/(P−2) low)."""
    rng = np.random.default_rng(0)
    P, truth = 15, np.array([0.25, 1e-7])
    C = np.broadcast_to(np.diag([0.01] * 3 + [1e-8] * 3), (P, 6, 6)).copy()
    M = rng.normal(size=(P, 6, 12))
    est = []
    for _ in range(200):
        V = C + np.diag([truth[0]] * 3 + [truth[1]] * 3)
        nu = np.einsum("pij,pj->pi", np.linalg.cholesky(V), rng.normal(size=(P, 6)))
        theta = np.linalg.lstsq(M.reshape(-1, 12), nu.reshape(-1), rcond=None)[0]  # V ∝ I within blocks
        rho = nu - M @ theta
        est.append(reml_robot_noise(rho, C, M, np.array([0.1, 1e-8]))[0])
    est = np.array(est)
    spread = est.std(axis=0) / np.sqrt(len(est))
    assert abs(est[:, 0].mean() - truth[0]) < 3 * spread[0]
    assert abs(est[:, 1].mean() - truth[1]) < 3 * spread[1]


# ------------------------------------------------------------------------------ coverage
def _coverage(modes: tuple[str, ...], **kw) -> dict[str, float]:
    """Fraction of the 12 twist coordinates × 16 data sets inside ±1.96 std, per mode."""
    inside = {m: [] for m in modes}
    for seed in range(16):
        meas, data = _data(n_poses=15, seed=100 + seed, **kw)
        ms = parse_measurements(meas)
        for m in modes:
            res = calibrate(ms, robot_noise=m)
            inside[m].append(np.abs(_errors(res, data)) < 1.96 * res.std)
    return {m: float(np.mean(v)) for m, v in inside.items()}


def test_the_std_is_calibrated_with_robot_noise_and_the_camera_only_std_is_not():
    # 16 data sets × 12 coordinates; the coordinates of one set are correlated, so the binomial
    # spread of a 95 % rate over 192 (±1.6 %) is widened: accepted 0.87–0.995.
    cov = _coverage(("auto", "off"))
    assert 0.87 <= cov["auto"] <= 0.995, cov
    assert cov["off"] < 0.75, cov  # σ too small several times over: the robot's error is ignored


def test_the_std_is_calibrated_without_robot_noise():
    cov = _coverage(("auto",), robot_translation_mm=0.0, robot_rotation_rad=0.0)["auto"]
    assert 0.87 <= cov <= 0.995, cov


def test_the_term_beats_the_camera_only_estimate_when_the_robot_dominates():
    """Over 8 data sets, the mean squared error of T_a's translation is lower with the term
    (efficiency of the right weights: 0.39 against 0.98 mm RMS in benchmarks/results/flange.md)."""
    err = {"auto": [], "off": []}
    for seed in range(8):
        meas, data = _data(n_poses=15, seed=300 + seed, robot_translation_mm=1.0, robot_rotation_rad=np.deg2rad(0.05))
        for mode in err:
            res = calibrate(parse_measurements(meas), robot_noise=mode)
            err[mode].append(np.sum((res.T_a[:3, 3] - data.T_a[:3, 3]) ** 2))
    assert np.mean(err["auto"]) < np.mean(err["off"]), err


# ------------------------------------------------------------------------------ refusals
def test_flange_poses_rotating_about_one_axis_are_refused():
    meas, data = _data(n_poses=10, seed=1, lateral_mm=0, depth_mm=0, robot_translation_mm=0, robot_rotation_rad=0)
    base = data.T_base_flange_true[0]
    G = np.stack([base @ se3.exp_se3([0, 0, 5.0 * i, 0, 0, 0.1 * i]) for i in range(10)])  # about flange z only
    T = data.T_a @ G @ data.T_b
    poses = [{"T_base_flange": g.tolist(), "T_camera_platform": t.tolist()} for g, t in zip(G, T, strict=True)]
    with pytest.raises(IdentifiabilityError, match="only rotates about one direction"):
        calibrate(parse_measurements(meas | {"poses": poses}))
    still = [{"T_base_flange": base.tolist(), "T_camera_platform": T[0].tolist()}] * 4
    with pytest.raises(IdentifiabilityError, match="never rotates"):
        calibrate(parse_measurements(meas | {"poses": still}))


def test_flange_poses_in_metres_are_refused_as_implausible():
    meas, _ = _data(n_poses=12, seed=6)
    for p in meas["poses"]:
        for row in p["T_base_flange"][:3]:
            row[3] /= 1000.0  # a controller that reports metres
    with pytest.raises(ConvergenceError, match="T_base_flange is in mm"):
        calibrate(parse_measurements(meas))


def test_a_pose_with_a_wrong_flange_pose_is_flagged_not_dropped():
    meas, _ = _data(n_poses=20, seed=8)
    G = np.asarray(meas["poses"][7]["T_base_flange"])
    meas["poses"][7]["T_base_flange"] = (G @ se3.exp_se3([8.0, -5.0, 4.0, 0, 0.01, 0])).tolist()
    out = calibrate(parse_measurements(meas)).to_json()
    assert [o["pose"] for o in out["outlier_poses"]] == [7]
    assert out["poses"] == 20


def test_robot_noise_options():
    meas, _ = _data(n_poses=8, seed=9)
    ms = parse_measurements(meas)
    assert calibrate(ms, robot_noise="off").to_json()["noise"]["model"] == "ray"
    assert calibrate(ms, robust="huber").to_json()["noise"]["model"] == "ray"  # not combined: camera-only
    with pytest.raises(InputError, match="robust loss"):
        calibrate(ms, robust="huber", robot_noise="on")
    with pytest.raises(InputError, match="unknown robot noise mode"):
        calibrate(ms, robot_noise="maybe")


def test_robot_noise_on_joint_poses_of_the_hybrid_robot():
    """``on`` takes the term for joint poses too (encoder errors); with exact joints it finds ~0."""
    from calib_core.formats import default_robot, default_robot_description
    from calib_core.simulate import SimulationConfig, simulate

    sim = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=20, seed=3))
    ms = parse_measurements(sim.measurements)
    off, on = calibrate(ms), calibrate(ms, robot_noise="on")
    assert off.to_json()["noise"]["model"] == "ray" and on.to_json()["noise"]["model"] == "ray+robot"
    assert on.to_json()["noise"]["robot_translation_mm"] < 0.05
    np.testing.assert_allclose(on.T_a[:3, 3], off.T_a[:3, 3], atol=3 * off.std[:3].max())
