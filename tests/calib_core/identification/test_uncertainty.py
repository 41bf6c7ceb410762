"""The calibration's uncertainty at the tool tip (the dashboard's "predicted error at the tool tip")."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from calib_core.identification.uncertainty import point_uncertainty

Q = np.array([0.2, -0.4, 0.6, -0.3, 0.5])
P = np.array([40.0, 45.0, 50.0])
TIP = np.array([3.0, -2.0, 25.0])


def _tip(robot, xi):
    T = robot.forward(Q, P, scipy.linalg.expm(_hat(xi[:6])), scipy.linalg.expm(_hat(xi[6:])))
    return T[:3, :3] @ TIP + T[:3, 3]


def _hat(x):
    """4×4 se(3) matrix of a (v, w) twist, written out here (the test's own, not calib_core's)."""
    v, w = x[:3], x[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(5)
    xi = np.array([22.0, 19.8, 750.6, 0.02, -0.01, 0.3, 1.7, 0.06, 9.5, 0.0, 0.001, 0.001])
    A = rng.normal(size=(12, 12)) * np.r_[[0.03] * 3, [3e-5] * 3, [0.03] * 3, [2e-4] * 3]
    return xi, A @ A.T + np.diag(np.r_[[1e-4] * 3, [1e-10] * 3, [1e-4] * 3, [1e-9] * 3])


def test_matches_monte_carlo(robot, case):
    xi, cov = case
    u = point_uncertainty(robot, Q, P, xi[:6], xi[6:], cov, TIP)
    assert np.allclose(u.position_mm, _tip(robot, xi), atol=1e-9)
    rng = np.random.default_rng(9)
    samples = np.array([_tip(robot, x) for x in rng.multivariate_normal(xi, cov, size=3000)])
    mc = np.cov(samples.T)
    # 3000 samples: each variance to about ±2.6 % (one σ); the linearisation is exact to far less.
    assert np.allclose(np.diag(u.covariance_mm2), np.diag(mc), rtol=0.12)
    assert u.rms_mm == pytest.approx(np.sqrt(np.mean(np.sum((samples - samples.mean(0)) ** 2, 1))), rel=0.06)
    inside = np.linalg.norm(samples - u.position_mm, axis=1) <= u.bound_mm(0.95)
    assert inside.mean() >= 0.94  # a conservative 95 % sphere


def test_no_uncertainty_no_error(robot, case):
    xi, _ = case
    u = point_uncertainty(robot, Q, P, xi[:6], xi[6:], np.zeros((12, 12)), TIP)
    assert u.rms_mm == 0 and u.bound_mm() == 0


def test_translation_part_of_t_a_moves_every_point_alike(robot, case):
    """Only ξ_a's v uncertain: T_a's rotation is fixed and its translation is V(w) v (V the left
    Jacobian of SO(3)), so every point, near or far, moves by V δv: Σ = V Σ_v Vᵀ."""
    xi, _ = case
    cov = np.zeros((12, 12))
    cov[:3, :3] = np.diag([0.04, 0.01, 0.09])
    w = xi[3:6]
    th = np.linalg.norm(w)
    K = _hat(np.r_[0, 0, 0, w])[:3, :3]
    V = np.eye(3) + (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K
    for tip in (TIP, TIP + [0, 0, 200.0]):
        u = point_uncertainty(robot, Q, P, xi[:6], xi[6:], cov, tip)
        assert np.allclose(u.covariance_mm2, V @ cov[:3, :3] @ V.T, rtol=1e-6, atol=1e-12)
