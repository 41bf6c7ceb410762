"""Identification of T_a, T_b (seed §4.3) through ``calib_core.identification.calibrate``.

Simulated data sets with known truth (``calib_core.simulate``); every data set is simulated once
per module. Errors are measured in the test, independently of ``calib_core.se3`` where it matters.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import scipy.linalg

from calib_core.errors import ConvergenceError, IdentifiabilityError, InputError
from calib_core.formats import parse_measurements
from calib_core.identification import METHODS, calibrate
from calib_core.simulate import SimulationConfig, ray_covariance, simulate

# ----------------------------------------------------------------------------- helpers


def _rot(axis, angle: float) -> np.ndarray:
    """4×4 rotation about ``axis`` by ``angle`` (Rodrigues, written out here)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
    return T


def _shift(t) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(|Δt| mm, rotation angle rad); the angle from ‖R − R_true‖_F = 2√2 sin(θ/2), exact near 0."""
    dt = float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
    s = np.linalg.norm(T[:3, :3] - T_true[:3, :3]) / (2 * np.sqrt(2))
    return dt, float(2 * np.arcsin(min(s, 1.0)))


def _kabsch(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Least-squares rigid T with Y ≈ R X + t (the test's own, not calib_core's)."""
    mx, my = X.mean(0), Y.mean(0)
    U, _, Vt = np.linalg.svd((Y - my).T @ (X - mx))
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    T = np.eye(4)
    T[:3, :3] = U @ D @ Vt
    T[:3, 3] = my - T[:3, :3] @ mx
    return T


def _truth(data) -> tuple[np.ndarray, np.ndarray]:
    return np.array(data.truth["T_a"]), np.array(data.truth["T_b"])


def _assert_recovers(cal, data, tol_mm: float, tol_rad: float) -> None:
    T_a, T_b = _truth(data)
    for name, T, T_true in (("T_a", cal.T_a, T_a), ("T_b", cal.T_b, T_b)):
        dt, angle = _pose_error(T, T_true)
        assert dt < tol_mm, f"{name}: translation off by {dt:.3g} mm"
        assert angle < tol_rad, f"{name}: rotation off by {angle:.3g} rad"


def _normalised_errors(cal, data) -> np.ndarray:
    """(12,) error of (ξ_a, ξ_b) over the reported one-sigma std."""
    xi = np.concatenate([cal.xi_a, cal.xi_b])
    xi_true = np.concatenate([data.truth["xi_a"], data.truth["xi_b"]])
    return (xi - xi_true) / cal.std


def _regenerate(data, robot, q_serial: np.ndarray, q_parallel: np.ndarray) -> dict:
    """The data set's measurement dict with new joint values and noise-free corners consistent with the truth."""
    T_a, T_b = _truth(data)
    pts = robot.pattern_in_camera(robot.forward(q_serial, q_parallel, T_a, T_b))
    meas = copy.deepcopy(data.measurements)
    for pose, qs, qp, y in zip(meas["poses"], q_serial, q_parallel, pts, strict=True):
        pose.update(q_serial=qs.tolist(), q_parallel=qp.tolist(), points_camera=y.tolist())
    return meas


def _shift_pose_points(meas: dict, i: int, offset_mm: float) -> dict:
    out = copy.deepcopy(meas)
    out["poses"][i]["points_camera"] = (np.array(out["poses"][i]["points_camera"]) + offset_mm).tolist()
    return out


# ----------------------------------------------------------------------------- data (once per module)


@pytest.fixture(scope="module")
def clean(robot, raw_robot):
    """Noise-free data set, seed-like nominal (Table 1)."""
    data = simulate(robot, raw_robot, SimulationConfig(seed=11, lateral_mm=0, depth_mm=0))
    return data, parse_measurements(data.measurements)


@pytest.fixture(scope="module")
def clean_no_nominal(robot, raw_robot):
    data = simulate(robot, raw_robot, SimulationConfig(seed=12, lateral_mm=0, depth_mm=0, nominal=None))
    return data, parse_measurements(data.measurements)


@pytest.fixture(scope="module")
def noisy(robot, raw_robot):
    """Default noise (0.1 mm lateral, 0.3 mm depth), 30 poses."""
    data = simulate(robot, raw_robot, SimulationConfig(seed=0))
    return data, parse_measurements(data.measurements)


@pytest.fixture(scope="module")
def noisy_seeds(robot, raw_robot):
    """20 independent noisy data sets (default noise, 30 poses)."""
    out = []
    for seed in range(100, 120):
        data = simulate(robot, raw_robot, SimulationConfig(seed=seed))
        out.append((data, parse_measurements(data.measurements)))
    return out


@pytest.fixture(scope="module")
def points_ml_fits(noisy_seeds):
    return [calibrate(ms, method="points-ml") for _, ms in noisy_seeds]


@pytest.fixture(scope="module")
def paper_fits(noisy_seeds):
    return [calibrate(ms, method="paper") for _, ms in noisy_seeds]


# ----------------------------------------------------------------------------- 1. noise-free recovery

# Noise-free data: the truth is an exact zero-residual solution, and both solvers stop orders of
# magnitude below 1e-6 (relative 1e-12 for paper, 1e-4 of a 1 nm noise floor for points-ml), so
# 1e-6 mm / 1e-6 rad is far above rounding yet far below any real mis-identification.
EXACT_MM = 1e-6
EXACT_RAD = 1e-6


@pytest.mark.parametrize("init", ["nominal", "best", "closed-form"])
@pytest.mark.parametrize("method", METHODS)
def test_noise_free_recovers_truth_from_seed_nominal(clean, method, init):
    data, ms = clean
    cal = calibrate(ms, method=method, init=init)
    assert cal.converged
    _assert_recovers(cal, data, EXACT_MM, EXACT_RAD)
    if init != "best":
        assert cal.initialisation == init


@pytest.mark.parametrize("method", METHODS)
def test_noise_free_without_nominal_uses_closed_form(clean_no_nominal, method):
    data, ms = clean_no_nominal
    assert "nominal" not in data.measurements and ms.nominal is None
    cal = calibrate(ms, method=method)
    _assert_recovers(cal, data, EXACT_MM, EXACT_RAD)
    j = cal.to_json()
    assert j["initialisation"] == "closed-form"
    assert j["residuals"]["before_source"] == "closed-form"


def test_init_nominal_without_nominal_is_input_error(clean_no_nominal):
    with pytest.raises(InputError, match="nominal"):
        calibrate(clean_no_nominal[1], init="nominal")


HALF_TURN_AXES = ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 1, 1])


def _half_turn_nominal(data, axis) -> dict:
    """Nominal T_a = true T_a rotated by π about ``axis`` (serial base frame), T_b off by (3, −4, 5) mm."""
    T_a, T_b = _truth(data)
    meas = copy.deepcopy(data.measurements)
    meas["nominal"] = {"T_a": (T_a @ _rot(axis, np.pi)).tolist(), "T_b": (T_b @ _shift([3, -4, 5])).tolist()}
    return meas


@pytest.mark.parametrize("axis", HALF_TURN_AXES)
@pytest.mark.parametrize("method", METHODS)
def test_noise_free_from_half_turn_nominal_with_best_init(clean, method, axis):
    data, _ = clean
    ms = parse_measurements(_half_turn_nominal(data, axis))
    cal = calibrate(ms, method=method, init="best")
    _assert_recovers(cal, data, EXACT_MM, EXACT_RAD)
    # And the "before" errors are the (wrong) nominal's, as the contract's residuals.before says.
    assert cal.to_json()["residuals"]["before_source"] == "nominal"


def test_paper_from_half_turn_nominal_does_not_blame_the_poses(clean):
    """The pose set is identifiable (the very same poses pass with init='best' above), so a start
    that the seed's additive-twist LM cannot recover from must not be reported as rank-deficient
    poses (IdentifiabilityError, exit code 3, "add poses ..."). A local minimum may be returned, or
    a ConvergenceError raised; the data's identifiability is not in question.

    (Observed cause: the additive update of ξ₁ runs off to |w| = 64π, where A(ξ₁) of Eq. (8) is
    singular, and the rank check is made with the Jacobian at that ξ rather than at log T_a.)"""
    data, _ = clean
    ms = parse_measurements(_half_turn_nominal(data, [1, 1, 0]))
    try:
        calibrate(ms, method="paper", init="nominal")
    except ConvergenceError:
        pass
    except IdentifiabilityError as exc:
        pytest.fail(f"identifiable poses reported as rank-deficient: {exc}")


# ----------------------------------------------------------------------------- 2. noisy: the headline


def test_headline_sub_millimetre_after_large_before(noisy):
    _, ms = noisy
    summary = calibrate(ms, method="points-ml").to_json()["summary"]
    # The seed (§5): after calibration max < 0.8 mm, mean 0.384 mm; with 0.1/0.3 mm corner noise the
    # ML fit must be at least as good: sub-millimetre mean and max.
    assert summary["after"]["distance_mm"]["mean"] < 1.0
    assert summary["after"]["distance_mm"]["max"] < 1.0
    # Before = the Table 1 nominal, ~150 mm off in depth: errors of that order (> 50 mm).
    assert summary["before"]["distance_mm"]["mean"] > 50.0


def test_headline_paper_method(noisy):
    _, ms = noisy
    summary = calibrate(ms, method="paper").to_json()["summary"]
    assert summary["before"]["distance_mm"]["mean"] > 50.0
    # The seed's unweighted fit of log(T_m T_c⁻¹) measures translation at the camera origin: each
    # T_m's rotation noise (~2 mrad about the board's in-plane axes for 0.3 mm depth noise) times
    # the ~750 mm lever arm enters at the mm level, so only 2 mm is asked of it — still two
    # orders of magnitude below the nominal's error.
    assert summary["after"]["distance_mm"]["mean"] < 2.0


def test_points_ml_beats_paper_on_translation(noisy_seeds, points_ml_fits, paper_fits):
    def rms_translation(fits, which):
        errs = []
        for (data, _), cal in zip(noisy_seeds[:5], fits[:5], strict=True):
            T_true = _truth(data)[0 if which == "a" else 1]
            errs.append(_pose_error(cal.T_a if which == "a" else cal.T_b, T_true)[0])
        return float(np.sqrt(np.mean(np.square(errs))))

    # Weighting each corner by its real precision (depth 3× worse than lateral) instead of mixing mm
    # and rad is worth far more than 3×; 3× over 5 seeds leaves a wide margin against chance.
    for which in ("a", "b"):
        ml, paper = rms_translation(points_ml_fits, which), rms_translation(paper_fits, which)
        assert ml * 3 < paper, f"T_{which}: points-ml RMS {ml:.4f} mm vs paper {paper:.4f} mm"


# ----------------------------------------------------------------------------- 3. honest std


def _check_calibrated_std(z: np.ndarray) -> None:
    """z: (seeds, 12) normalised errors. If the std is right each z is ~N(0, 1)."""
    per_coord = np.sqrt(np.mean(z**2, axis=0))
    pooled = float(np.sqrt(np.mean(z**2)))
    # Per coordinate: RMS of 20 N(0,1) draws is sqrt(χ²₂₀/20), 99.9 % interval [0.54, 1.50]; the
    # bounds [0.5, 1.6] catch a std off by a factor of 2 (variance for std, missing σ scale, ...).
    assert np.all(per_coord > 0.5) and np.all(per_coord < 1.6), per_coord.round(2)
    # Pooled over 240 (correlated) values: 1 ± ~0.15 if independent; [0.75, 1.33] allows for the
    # correlation and still catches a std 35 % too small or too large.
    assert 0.75 < pooled < 1.33, pooled


def test_points_ml_std_is_honest(noisy_seeds, points_ml_fits):
    z = np.array([_normalised_errors(cal, data) for (data, _), cal in zip(noisy_seeds, points_ml_fits, strict=True)])
    _check_calibrated_std(z)


def test_paper_std_is_honest(noisy_seeds, paper_fits):
    z = np.array([_normalised_errors(cal, data) for (data, _), cal in zip(noisy_seeds, paper_fits, strict=True)])
    _check_calibrated_std(z)


def test_points_ml_estimates_noise_sigmas(points_ml_fits):
    # σ's from ~1600 corners: ~1–2 % relative standard error, so 10 % is a > 5σ bound.
    for cal in points_ml_fits:
        assert cal.noise["source"] == "estimated"
        assert abs(cal.noise["lateral_mm"] / 0.1 - 1) < 0.10, cal.noise
        assert abs(cal.noise["depth_mm"] / 0.3 - 1) < 0.10, cal.noise


def test_points_ml_std_is_honest_for_given_platform_poses(noisy_seeds, robot):
    """Poses given as T_camera_platform (each fitted from noisy corners by the test's own Kabsch):
    the reported std must still describe the actual error of the estimate."""
    z = []
    for data, _ in noisy_seeds:
        meas = copy.deepcopy(data.measurements)
        for pose in meas["poses"]:
            pose["T_camera_platform"] = _kabsch(robot.pattern, np.array(pose.pop("points_camera"))).tolist()
        cal = calibrate(parse_measurements(meas), method="points-ml")
        z.append(_normalised_errors(cal, data))
    _check_calibrated_std(np.array(z))


# ----------------------------------------------------------------------------- 4. rank-deficient poses


@pytest.mark.parametrize(
    ("moving", "message"),
    [(None, "never rotates"), ("wrist_roll", "one direction"), ("base", "one direction"), ("elbow", "one direction")],
)
@pytest.mark.parametrize("method", METHODS)
def test_rank_deficient_poses_name_the_missing_motion(clean, robot, method, moving, message):
    data, _ = clean
    names = [j.name for j in robot.serial.joints]
    q_s = np.tile(data.q_serial[0], (len(data.q_serial), 1))  # the arm stays put...
    if moving is not None:  # ...except one joint, which takes its simulated values
        k = names.index(moving)
        q_s[:, k] = data.q_serial[:, k]
    meas = _regenerate(data, robot, q_s, data.q_parallel)  # the triglide keeps moving
    ms = parse_measurements(meas)
    assert len(ms.poses) == len(data.q_serial)
    with pytest.raises(IdentifiabilityError, match=message):
        calibrate(ms, method=method)


# ----------------------------------------------------------------------------- 5./6. outlier poses


BAD_POSE = 7


def _corrupt(meas: dict, kind: str) -> dict:
    if kind == "points+5mm":
        return _shift_pose_points(meas, BAD_POSE, 5.0)
    out = copy.deepcopy(meas)
    out["poses"][BAD_POSE]["q_serial"][2] += 0.05  # elbow reading off by 0.05 rad
    return out


@pytest.mark.parametrize("kind", ["points+5mm", "joint+0.05rad"])
@pytest.mark.parametrize("method", METHODS)
def test_corrupted_pose_is_flagged_not_dropped(noisy_seeds, method, kind):
    for data, _ in noisy_seeds[:3]:
        cal = calibrate(parse_measurements(_corrupt(data.measurements, kind)), method=method)
        j = cal.to_json()
        flagged = [o["pose"] for o in j["outlier_poses"]]
        assert BAD_POSE in flagged
        # A non-robust fit spreads the bad pose's error over the others, so a neighbour may be
        # flagged too; the corrupted pose must stand out as the worst.
        worst = max(j["outlier_poses"], key=lambda o: o["ratio_to_median"])
        assert worst["pose"] == BAD_POSE
        assert j["poses"] == len(data.measurements["poses"])
        assert len(j["residuals"]["after"]) == len(data.measurements["poses"])


@pytest.mark.parametrize("method", METHODS)
def test_clean_data_flags_no_pose(points_ml_fits, paper_fits, method):
    """Without corruption no pose is flagged: the flag's threshold (χ² tail and at least 4× the
    median pose's mean square) is meant to keep a less efficient estimator's bias from flagging
    good poses (calib_core.identification._flag_outlier_poses)."""
    fits = points_ml_fits if method == "points-ml" else paper_fits
    for seed, cal in enumerate(fits[:5], start=100):
        assert cal.outlier_poses == [], f"seed {seed}: clean poses flagged {cal.outlier_poses}"


def test_huber_resists_a_corrupted_pose(noisy_seeds):
    for data, _ in noisy_seeds[:3]:
        ms = parse_measurements(_shift_pose_points(data.measurements, BAD_POSE, 5.0))
        T_a = _truth(data)[0]
        plain = _pose_error(calibrate(ms).T_a, T_a)[0]
        huber = _pose_error(calibrate(ms, robust="huber").T_a, T_a)[0]
        assert huber < plain, (huber, plain)


def test_robust_loss_with_paper_is_input_error(noisy):
    with pytest.raises(InputError):
        calibrate(noisy[1], method="paper", robust="huber")


# ----------------------------------------------------------------------------- 7. unordered poses


UNORDERED = range(0, 30, 3)


def _unordered(meas: dict, rng: np.random.Generator, extra: dict | None = None) -> dict:
    out = copy.deepcopy(meas)
    for i in UNORDERED:
        pts = np.array(out["poses"][i]["points_camera"])
        if extra is not None:
            pts = np.vstack([pts, extra[i]])
        out["poses"][i]["points_camera"] = pts[rng.permutation(len(pts))].tolist()
        out["poses"][i]["ordered"] = False
    return out


@pytest.fixture(scope="module")
def ordered_fit(noisy):
    return calibrate(noisy[1])


def _assert_same_fit(cal, ref, n_corners: int) -> None:
    # Every corner matched (outliers, if any, left out) ...
    assert cal.to_json()["points"] == n_corners
    # ... and the same estimate: a single wrong correspondence (neighbours 10 mm apart) would move
    # T_a by a sizeable fraction of its std; 0.05 σ is far below that and far above rounding.
    d_a = np.abs(cal.xi_a - ref.xi_a) / ref.std[:6]
    d_b = np.abs(cal.xi_b - ref.xi_b) / ref.std[6:]
    assert d_a.max() < 0.05 and d_b.max() < 0.05, (d_a, d_b)


def test_unordered_poses_match_ordered_accuracy(noisy, ordered_fit, robot):
    data, _ = noisy
    meas = _unordered(data.measurements, np.random.default_rng(1))
    cal = calibrate(parse_measurements(meas))
    _assert_same_fit(cal, ordered_fit, len(data.measurements["poses"]) * len(robot.pattern))


def test_unordered_poses_with_extra_outlier_points(noisy, ordered_fit, robot):
    data, _ = noisy
    rng = np.random.default_rng(2)
    extra = {}
    n_extra = round(0.1 * len(robot.pattern))  # 10 % spurious detections per unordered pose
    for i in UNORDERED:
        # On the board plane at square centres (5 mm from every corner): plausible false detections.
        cx, cy = rng.integers(0, 8, n_extra), rng.integers(0, 5, n_extra)
        local = np.c_[(cx - 3.5) * 10.0, (cy - 2.0) * 10.0, np.zeros(n_extra)]
        T = data.T_camera_platform[i]
        extra[i] = local @ T[:3, :3].T + T[:3, 3]
    meas = _unordered(data.measurements, rng, extra)
    cal = calibrate(parse_measurements(meas))
    _assert_same_fit(cal, ordered_fit, len(data.measurements["poses"]) * len(robot.pattern))


def test_unordered_poses_without_nominal_need_one(noisy):
    data, _ = noisy
    meas = _unordered(data.measurements, np.random.default_rng(3))
    del meas["nominal"]
    with pytest.raises(InputError, match="nominal"):
        calibrate(parse_measurements(meas))


# ----------------------------------------------------------------------------- 8. given platform poses


@pytest.mark.parametrize("which", ["all", "every other"])
@pytest.mark.parametrize("method", METHODS)
def test_platform_poses_instead_of_points(clean, method, which):
    data, _ = clean
    meas = copy.deepcopy(data.measurements)
    for i, pose in enumerate(meas["poses"]):
        if which == "all" or i % 2 == 0:
            del pose["points_camera"]
            pose["T_camera_platform"] = data.T_camera_platform[i].tolist()
    cal = calibrate(parse_measurements(meas), method=method)
    _assert_recovers(cal, data, EXACT_MM, EXACT_RAD)


# ----------------------------------------------------------------------------- 9. per-point covariances


def test_points_covariance_is_used(noisy_seeds, points_ml_fits):
    for (data, _), ref in list(zip(noisy_seeds, points_ml_fits, strict=True))[:3]:
        meas = copy.deepcopy(data.measurements)
        for pose in meas["poses"]:
            pose["points_covariance"] = ray_covariance(np.array(pose["points_camera"]), 0.1, 0.3).tolist()
        cal = calibrate(parse_measurements(meas))
        assert cal.noise["source"] == "covariances"
        assert "lateral_mm" not in cal.noise
        # The estimated σ's are within a few % of the true ones, so the std from the true
        # covariances agrees with the estimated-noise fit's to 10 % ...
        ratio = cal.std / ref.std
        assert np.all(np.abs(ratio - 1) < 0.10), ratio.round(3)
        # ... and both fit the same data with nearly the same weights: their estimates differ by a
        # small fraction (< 0.25) of one std, and the accuracy is the same.
        diff = np.abs(np.concatenate([cal.xi_a - ref.xi_a, cal.xi_b - ref.xi_b])) / ref.std
        assert diff.max() < 0.25, diff.round(3)


def test_points_covariance_for_some_poses_only_is_rejected(noisy):
    meas = copy.deepcopy(noisy[0].measurements)
    pose = meas["poses"][0]
    pose["points_covariance"] = ray_covariance(np.array(pose["points_camera"]), 0.1, 0.3).tolist()
    with pytest.raises(InputError, match="points_covariance"):
        calibrate(parse_measurements(meas))


# ----------------------------------------------------------------------------- 10. schemas


@pytest.mark.parametrize("method", METHODS)
def test_result_validates_against_schema(noisy, clean_no_nominal, result_validator, method):
    corrupted = parse_measurements(_shift_pose_points(noisy[0].measurements, BAD_POSE, 5.0))
    for ms in (noisy[1], clean_no_nominal[1], corrupted):
        j = calibrate(ms, method=method).to_json()
        result_validator.validate(j)
        assert j["method"] == method
        assert len(j["residuals"]["after"]) == len(ms.poses)


def test_simulated_measurements_validate_against_schema(noisy, clean_no_nominal, measurements_validator):
    measurements_validator.validate(noisy[0].measurements)
    measurements_validator.validate(clean_no_nominal[0].measurements)


# ----------------------------------------------------------------------------- 11. metrics, Eqs. (11)–(12)


def _twist_by_logm(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(v, w) of T from scipy's matrix logarithm (independent of calib_core.se3)."""
    X = scipy.linalg.logm(T)
    X = np.real_if_close(X, tol=1e6).real
    return X[:3, 3], np.array([X[2, 1], X[0, 2], X[1, 0]])


def _angle(T: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))


def test_residuals_follow_eqs_11_12(noisy, robot):
    data, ms = noisy
    cal = calibrate(ms)
    j = cal.to_json()
    T_a_nom, T_b_nom = (np.array(data.measurements["nominal"][k]) for k in ("T_a", "T_b"))
    checked = 0
    for i, pose in enumerate(data.measurements["poses"]):
        T_m = _kabsch(robot.pattern, np.array(pose["points_camera"]))
        q_s, q_p = np.array(pose["q_serial"]), np.array(pose["q_parallel"])
        T_c = {
            "after": robot.forward(q_s, q_p, cal.T_a, cal.T_b),
            "before": robot.forward(q_s, q_p, T_a_nom, T_b_nom),
        }
        # logm's principal branch is the twist convention |w| ≤ π; stay clear of π.
        if max(_angle(T) for T in (T_m, *T_c.values())) > 2.8:
            continue
        v_m, w_m = _twist_by_logm(T_m)
        for key, T in T_c.items():
            v_c, w_c = _twist_by_logm(T)
            got = j["residuals"][key][i]
            # logm is accurate to ~1e-12 relative on |v| ~ 1e3 mm, and our Kabsch and the core's
            # Umeyama agree to rounding: 1e-6 mm and 1e-9 rad are ample.
            assert got["position_mm"] == pytest.approx(np.linalg.norm(v_c - v_m), abs=1e-6)
            assert got["orientation_rad"] == pytest.approx(np.linalg.norm(w_c - w_m), abs=1e-9)
            assert got["distance_mm"] == pytest.approx(np.linalg.norm(T[:3, 3] - T_m[:3, 3]), abs=1e-6)
            assert got["angle_rad"] == pytest.approx(_pose_error(T, T_m)[1], abs=1e-9)
        checked += 1
        if checked == 4:  # scipy's logm is slow (~50 ms a call): a few poses suffice
            break
    assert checked == 4
    for key in ("before", "after"):
        for metric in ("position_mm", "orientation_rad", "distance_mm"):
            values = np.array([e[metric] for e in j["residuals"][key]])
            assert j["summary"][key][metric]["mean"] == pytest.approx(values.mean(), rel=1e-12)
            assert j["summary"][key][metric]["max"] == pytest.approx(values.max(), rel=1e-12)
