"""Analytic Jacobians of both identification methods against finite differences.

- ``paper.identification_jacobian``: the seed's Eq. (8), ``df f⁻¹ = J dX``, stacked over poses.
  With ``Y = log(T_m T_c⁻¹)`` (Eq. 10) and ``T_c(X + dX) ≈ exp((J dX)^) T_c(X)``,
  ``Y(X + dX) ≈ log(T_m T_c⁻¹ exp(−(J dX)^))``, so where ``T_m = T_c`` (Y = 0) exactly
  ``∂Y/∂X = −J``: the sign with which ``fit_paper``'s step ``X += (JᵀJ)⁻¹ JᵀY`` zeroes Y.
- ``points_ml._normal_equations``: ``H = JᵀJ`` and ``g = Jᵀr`` of the whitened residuals
  ``r = W (y − ŷ)`` under left perturbations ``T_a ← exp(δ_a^) T_a``, ``T_b ← exp(δ_b^) T_b``.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from calib_core import se3
from calib_core.formats import parse_measurements
from calib_core.identification import paper, points_ml
from calib_core.identification.problem import build_problem
from calib_core.simulate import SimulationConfig, ray_covariance, simulate


@pytest.fixture(scope="module")
def noise_free(robot, raw_robot):
    data = simulate(robot, raw_robot, SimulationConfig(seed=21, lateral_mm=0, depth_mm=0))
    ms = parse_measurements(data.measurements)
    return data, ms, build_problem(ms)


@pytest.fixture(scope="module")
def noisy_problem(robot, raw_robot):
    """Noisy data with two unordered poses missing corners, so poses have different point counts."""
    data = simulate(robot, raw_robot, SimulationConfig(seed=22))
    meas = copy.deepcopy(data.measurements)
    rng = np.random.default_rng(0)
    for i, keep in ((3, 40), (10, 47)):
        pts = np.array(meas["poses"][i]["points_camera"])
        meas["poses"][i]["points_camera"] = pts[rng.permutation(len(pts))[:keep]].tolist()
        meas["poses"][i]["ordered"] = False
    prob = build_problem(parse_measurements(meas))
    assert len(set(prob.points_per_pose.tolist())) == 3  # 54, 47 and 40 corners
    return data, prob


def _fd_columns(f, x0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Central-difference Jacobian of f (vector-valued) at x0, one step size per coordinate."""
    cols = []
    for k, h in enumerate(steps):
        e = np.zeros_like(x0)
        e[k] = h
        cols.append((f(x0 + e) - f(x0 - e)) / (2 * h))
    return np.stack(cols, axis=1)


# Steps: 1e-3 mm for translation coordinates, 1e-6 rad for rotation ones, i.e. a similar motion
# (~1e-3 mm) of points ~1 m away. Central differences: truncation ~h² (1e-6 relative or better),
# rounding ~1e-13 · 1e3 mm / h; both well below the 1e-5 relative tolerance used below.
STEPS = np.array([1e-3, 1e-3, 1e-3, 1e-6, 1e-6, 1e-6] * 2)
REL = 1e-5


def _assert_columns_close(got: np.ndarray, expected: np.ndarray) -> None:
    """Each column within REL of the expected column's norm (columns mix mm and rad units)."""
    err = np.linalg.norm(got - expected, axis=0)
    scale = np.linalg.norm(expected, axis=0)
    assert np.all(scale > 0)
    assert np.all(err <= REL * scale), err / scale


def test_paper_jacobian_is_minus_derivative_of_error_twists_at_truth(noise_free):
    data, _, prob = noise_free
    X = np.concatenate([data.truth["xi_a"], data.truth["xi_b"]])
    Y0 = paper.error_twists(prob, X[:6], X[6:])
    assert np.abs(Y0).max() < 1e-9  # noise-free: Y = 0 at the truth, where ∂Y/∂X = −J exactly

    fd = _fd_columns(lambda x: paper.error_twists(prob, x[:6], x[6:]).reshape(-1), X, STEPS)
    J = paper.identification_jacobian(prob, X[:6], X[6:])
    assert J.shape == (6 * prob.n_poses, 12)
    _assert_columns_close(fd, -J)


def test_paper_jacobian_far_from_identity(noise_free, robot):
    """Eq. (8) at a general point (large rotations in both twists, far from the data): with the
    measured poses replaced by the model's own prediction there, Y = 0 and again ∂Y/∂X = −J."""
    data, _, prob = noise_free
    X = np.array([300.0, -200.0, 500.0, 1.2, -0.9, 2.1, 20.0, 5.0, -8.0, -0.4, 0.7, 0.3])
    q_s, q_p = data.q_serial, data.q_parallel
    T_c = robot.forward(q_s, q_p, se3.exp_se3(X[:6]), se3.exp_se3(X[6:]))
    prob_here = dataclasses.replace(prob, T_measured=T_c)

    fd = _fd_columns(lambda x: paper.error_twists(prob_here, x[:6], x[6:]).reshape(-1), X, STEPS)
    _assert_columns_close(fd, -paper.identification_jacobian(prob_here, X[:6], X[6:]))


# ----------------------------------------------------------------------------- points-ml


def _perturbed_start(data) -> tuple[np.ndarray, np.ndarray]:
    """Truth moved by a few mm / mrad, so that residuals and gradient are far from zero."""
    T_a = se3.exp_se3(np.array([2.0, -1.5, 3.0, 0.004, -0.003, 0.002])) @ np.array(data.truth["T_a"])
    T_b = se3.exp_se3(np.array([-1.0, 0.5, 0.8, -0.002, 0.003, 0.001])) @ np.array(data.truth["T_b"])
    return T_a, T_b


def _whitened_residuals(prob, W, T_a, T_b, delta: np.ndarray) -> np.ndarray:
    y_hat, _ = points_ml._predict(prob, se3.exp_se3(delta[:6]) @ T_a, se3.exp_se3(delta[6:]) @ T_b)
    return (W @ (prob.y - y_hat)[:, :, None])[:, :, 0]  # (K, 3)


@pytest.mark.parametrize("weights", ["unit", "irls"])
@pytest.mark.parametrize("noise_kind", ["ray", "covariances"])
def test_points_ml_normal_equations_match_finite_differences(noisy_problem, noise_kind, weights):
    data, prob = noisy_problem
    if noise_kind == "ray":
        noise = points_ml.Noise(0.1, 0.3, "file")
    else:
        noise = points_ml.Noise(np.nan, np.nan, "covariances", ray_covariance(prob.y, 0.1, 0.3))
    W = points_ml.whitening_matrices(prob.y, noise)
    T_a, T_b = _perturbed_start(data)
    K = len(prob.y)
    weight = np.ones(K) if weights == "unit" else np.random.default_rng(1).uniform(0.2, 1.0, K)

    r0 = _whitened_residuals(prob, W, T_a, T_b, np.zeros(12))
    J = _fd_columns(lambda d: _whitened_residuals(prob, W, T_a, T_b, d).reshape(-1), np.zeros(12), STEPS)
    w3 = np.repeat(weight, 3)  # the IRLS weight of a corner applies to its 3 residuals
    H_fd = J.T @ (w3[:, None] * J)
    g_fd = J.T @ (w3 * r0.reshape(-1))

    y_hat, T_af = points_ml._predict(prob, T_a, T_b)
    H, g = points_ml._normal_equations(prob, W, y_hat, T_af, r0, weight)

    # Relative to the Cauchy–Schwarz scale of each entry (|H_ij| ≤ √(H_ii H_jj), |g_i| ≤ √H_ii |r|),
    # since entries mix mm and rad and off-diagonal ones may be near zero.
    d = np.sqrt(np.diag(H_fd))
    assert np.all(np.abs(H - H_fd) <= REL * np.outer(d, d)), np.max(np.abs(H - H_fd) / np.outer(d, d))
    r_norm = np.sqrt(np.sum(w3 * r0.reshape(-1) ** 2))
    assert np.all(np.abs(g - g_fd) <= REL * d * r_norm), np.max(np.abs(g - g_fd) / (d * r_norm))
    assert np.linalg.norm(g_fd) > 1e-3 * np.linalg.norm(d) * r_norm  # the gradient is not trivially zero


@pytest.mark.parametrize("noise_kind", ["ray", "covariances"])
def test_whitening_matrices_invert_the_covariance(noisy_problem, noise_kind):
    _, prob = noisy_problem
    y = prob.y[::17]
    cov = ray_covariance(y, 0.1, 0.3)  # what the stereo noise model draws from (calib_core.simulate)
    if noise_kind == "ray":
        noise = points_ml.Noise(0.1, 0.3, "file")
    else:
        # A general (not ray-shaped) SPD covariance exercises the Cholesky path.
        A = np.random.default_rng(2).normal(size=(len(y), 3, 3)) * 0.05
        cov = cov + A @ np.swapaxes(A, 1, 2)
        noise = points_ml.Noise(np.nan, np.nan, "covariances", cov)
    W = points_ml.whitening_matrices(y, noise)
    WtW = np.swapaxes(W, 1, 2) @ W
    # W Σ Wᵀ = I ⇔ WᵀW = Σ⁻¹; entries O(1), rounding ~1e-15 · cond(Σ) ≈ 1e-14.
    np.testing.assert_allclose(W @ cov @ np.swapaxes(W, 1, 2), np.broadcast_to(np.eye(3), cov.shape), atol=1e-9)
    np.testing.assert_allclose(WtW, np.linalg.inv(cov), rtol=1e-9, atol=1e-9 * np.abs(np.linalg.inv(cov)).max())


def test_design_point_jacobians_match_finite_differences(robot, raw_robot):
    """``design.point_jacobians`` (the D-optimal capture planner's) against central differences of
    the forward model under left perturbations, far from identity (random T_a, T_b) and at many poses."""
    from calib_core.identification.design import point_jacobians

    data = simulate(robot, raw_robot, SimulationConfig(seed=23, n_poses=8))
    ms = parse_measurements(data.measurements)
    q = np.stack([p.q_serial for p in ms.poses])
    p = np.stack([p.q_parallel for p in ms.poses])
    rng = np.random.default_rng(5)
    T_a = se3.exp_se3(np.r_[rng.normal(0, 300, 3), rng.normal(0, 1.0, 3)])
    T_b = se3.exp_se3(np.r_[rng.normal(0, 50, 3), rng.normal(0, 1.0, 3)])

    def points(delta: np.ndarray) -> np.ndarray:
        Ta, Tb = se3.exp_se3(delta[:6]) @ T_a, se3.exp_se3(delta[6:]) @ T_b
        return robot.pattern_in_camera(robot.forward(q, p, Ta, Tb)).reshape(-1)

    steps = np.r_[np.full(3, 1e-3), np.full(3, 1e-6), np.full(3, 1e-3), np.full(3, 1e-6)]
    expected = _fd_columns(points, np.zeros(12), steps)
    _assert_columns_close(point_jacobians(robot, q, p, T_a, T_b).reshape(-1, 12), expected)


def test_flange_pose_information_matches_finite_differences(robot):
    """``flange_pose_information`` (a flange session's observability, contract §8) is JᵀΣ⁻¹J with J
    the central-difference Jacobian of ``T_a G T_b x`` under left perturbations of T_a and T_b."""
    from calib_core.identification.design import flange_pose_information

    rng = np.random.default_rng(7)
    G = np.stack([se3.exp_se3(np.r_[rng.normal(0, 200, 3), rng.normal(0, 0.8, 3)]) for _ in range(4)])
    T_a = se3.exp_se3(np.r_[10.0, -20.0, 900.0, 0.3, -0.2, 0.1])
    T_b = se3.exp_se3(np.r_[5.0, 3.0, 60.0, 0.1, 0.2, -0.3])
    X = robot.pattern

    def points(delta: np.ndarray) -> np.ndarray:
        T = se3.exp_se3(delta[:6]) @ T_a @ G @ se3.exp_se3(delta[6:]) @ T_b
        return (np.einsum("pij,nj->pni", T[:, :3, :3], X) + T[:, None, :3, 3]).reshape(-1)

    J = _fd_columns(points, np.zeros(12), STEPS).reshape(len(G), -1, 12)
    pts = points(np.zeros(12)).reshape(len(G), -1, 3)
    W = np.linalg.inv(ray_covariance(pts, 0.1, 0.3))  # (P, N, 3, 3)
    Jp = J.reshape(len(G), -1, 3, 12)
    expected = np.einsum("pnai,pnab,pnbj->pij", Jp, W, Jp)
    got = flange_pose_information(X, G, T_a, T_b)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9 * np.abs(expected).max())
