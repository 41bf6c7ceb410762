"""SO(3)/SE(3) numerics of calib_core.se3: exp/log, Jacobians, adjoints.

Conventions: twists are ``xi = (v, w)``, translation first (mm), rotation second (rad).
"""

from __future__ import annotations

from math import factorial

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from calib_core import se3

# θ grid: log-spaced from 1e-9 to π − 1e-6, plus a dense approach to π (where the log switches to
# the symmetric part of R) and the two sides of the series/closed-form switch at θ = 0.1.
THETAS = np.unique(
    np.concatenate(
        [
            np.logspace(-9, np.log10(np.pi - 1e-6), 50),
            np.pi - np.logspace(-6, -1, 11),
            [1e-9, 1e-6, 1e-4, 1e-2, 0.0999, 0.1001, 1.0, 3.0, np.pi - 1e-6],
        ]
    )
)
JAC_THETAS = [0.0, 1e-9, 1e-6, 1e-4, 1e-2, 0.0999, 0.1001, 1.0, 3.0, np.pi - 1e-6]


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _twists(rng: np.random.Generator, thetas, v_max: float = 1000.0) -> np.ndarray:
    thetas = np.asarray(thetas, dtype=float)
    w = _unit_vectors(rng, len(thetas)) * thetas[:, None]
    v = rng.uniform(-v_max, v_max, size=(len(thetas), 3))
    return np.concatenate([v, w], axis=1)


def _random_transforms(rng: np.random.Generator, n: int) -> np.ndarray:
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = rng.uniform(-1000, 1000, size=(n, 3))
    T = np.zeros((n, 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
    return T


def _series_A(xi: np.ndarray, terms: int = 20) -> np.ndarray:
    """Σ_{k=0}^{terms} ad(xi)^k / (k+1)!, independent of the closed-form coefficients."""
    O = se3.ad(xi)
    out, P = np.zeros((6, 6)), np.eye(6)
    for k in range(terms + 1):
        out += P / factorial(k + 1)
        P = P @ O
    return out


def _numerical_A(xi: np.ndarray, h: float) -> np.ndarray:
    """Column k ≈ log(exp(xi + h e_k) exp(xi − h e_k)⁻¹) / (2h) (central difference)."""
    A = np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        A[:, k] = se3.log_se3(se3.exp_se3(xi + e) @ se3.inverse(se3.exp_se3(xi - e))) / (2 * h)
    return A


# ------------------------------------------------------------------------------ hat / references
def test_hat_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(10)
    w, x = rng.normal(size=(2, 50, 3))
    # Exact up to rounding of products of O(1) numbers.
    np.testing.assert_allclose(np.einsum("nij,nj->ni", se3.hat(w), x), np.cross(w, x), atol=1e-14)
    np.testing.assert_allclose(se3.vee(se3.hat(w)), w, atol=0)


def test_exp_so3_matches_scipy_rotvec():
    rng = np.random.default_rng(11)
    w = _unit_vectors(rng, len(THETAS)) * THETAS[:, None]
    # Rodrigues vs scipy's quaternion route: both accurate to a few ulps of O(1) entries.
    np.testing.assert_allclose(se3.exp_so3(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-14)


def test_exp_se3_matches_matrix_exponential():
    rng = np.random.default_rng(12)
    xi = _twists(rng, THETAS[::4])
    for x in xi:
        # scipy's Padé expm on the 4×4 xi^ is an independent reference; entries up to ~1e3 mm,
        # so 1e-12 relative (≈ 1e-9 mm) is a few thousand ulps of slack for expm's scaling/squaring.
        np.testing.assert_allclose(se3.exp_se3(x), expm(se3.twist_hat(x)), rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------ round trips
def test_log_exp_so3_round_trip():
    rng = np.random.default_rng(1)
    w = _unit_vectors(rng, len(THETAS)) * THETAS[:, None]
    # |w| ≤ π so log is the exact inverse; ~10 ulps of π.
    np.testing.assert_allclose(se3.log_so3(se3.exp_so3(w)), w, rtol=0, atol=5e-15)


def test_exp_log_so3_round_trip():
    rng = np.random.default_rng(2)
    R = se3.exp_so3(_unit_vectors(rng, len(THETAS)) * THETAS[:, None])
    R = np.concatenate([R, Rotation.random(50, random_state=rng).as_matrix()])
    # Entries O(1): a few ulps.
    np.testing.assert_allclose(se3.exp_so3(se3.log_so3(R)), R, rtol=0, atol=5e-15)
    assert np.all(np.linalg.norm(se3.log_so3(R), axis=-1) <= np.pi + 1e-15)


def test_log_exp_se3_round_trip():
    rng = np.random.default_rng(3)
    xi = _twists(rng, THETAS)
    back = se3.log_se3(se3.exp_se3(xi))
    # Rotation part: ~10 ulps of π. Translation part up to ~1000 mm (v can grow to ~|t|·π/2 near
    # θ = π): 1e-11 mm is ~100 ulps of 1000.
    np.testing.assert_allclose(back[:, 3:], xi[:, 3:], rtol=0, atol=5e-15)
    np.testing.assert_allclose(back[:, :3], xi[:, :3], rtol=0, atol=1e-11)


def test_exp_log_se3_round_trip():
    rng = np.random.default_rng(4)
    T = se3.exp_se3(_twists(rng, THETAS))
    T = np.concatenate([T, _random_transforms(rng, 50)])
    back = se3.exp_se3(se3.log_se3(T))
    # Same budget as above: a few ulps on rotations, ~100 ulps of 1000 mm on translations.
    np.testing.assert_allclose(back[:, :3, :3], T[:, :3, :3], rtol=0, atol=5e-15)
    np.testing.assert_allclose(back[:, :3, 3], T[:, :3, 3], rtol=0, atol=1e-11)
    np.testing.assert_array_equal(back[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(T), 1)))


@pytest.mark.parametrize(
    "R",
    [
        np.diag([1.0, -1.0, -1.0]),
        np.diag([-1.0, 1.0, -1.0]),
        np.diag([-1.0, -1.0, 1.0]),
        # Half turns about oblique axes a: R = 2 a aᵀ − I.
        2 * np.outer([1, 1, 0], [1, 1, 0]) / 2 - np.eye(3),
        2 * np.outer([1, -2, 3], [1, -2, 3]) / 14 - np.eye(3),
    ],
)
def test_log_so3_exactly_pi(R):
    w = se3.log_so3(R)
    # |w| = π and exp(w) = R to a few ulps (the axis comes from the symmetric part here).
    assert abs(np.linalg.norm(w) - np.pi) < 1e-14
    np.testing.assert_allclose(se3.exp_so3(w), R, rtol=0, atol=1e-14)


def test_batch_shapes_equal_per_element_calls():
    rng = np.random.default_rng(5)
    # Mix tiny, series-range, moderate and near-π angles inside one batch so every np.where branch
    # is exercised in the same call.
    thetas = rng.choice(np.concatenate([THETAS, [0.0]]), size=20)
    xi = _twists(rng, thetas).reshape(4, 5, 6)
    T = se3.exp_se3(xi)
    assert T.shape == (4, 5, 4, 4)
    logs = se3.log_se3(T)
    assert logs.shape == (4, 5, 6)
    A = se3.left_jacobian_se3(xi)
    assert A.shape == (4, 5, 6, 6)
    Ad = se3.adjoint(T)
    assert Ad.shape == (4, 5, 6, 6)
    R = se3.exp_so3(xi[..., 3:])
    assert R.shape == (4, 5, 3, 3)
    for i in range(4):
        for j in range(5):
            # Vectorised and scalar paths may round differently in the last bits only.
            np.testing.assert_allclose(T[i, j], se3.exp_se3(xi[i, j]), rtol=1e-13, atol=1e-12)
            np.testing.assert_allclose(logs[i, j], se3.log_se3(T[i, j]), rtol=1e-13, atol=1e-12)
            np.testing.assert_allclose(A[i, j], se3.left_jacobian_se3(xi[i, j]), rtol=1e-13, atol=1e-12)
            np.testing.assert_allclose(Ad[i, j], se3.adjoint(T[i, j]), rtol=1e-13, atol=1e-12)
            np.testing.assert_allclose(R[i, j], se3.exp_so3(xi[i, j, 3:]), rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(se3.log_so3(R)[i, j], se3.log_so3(R[i, j]), rtol=1e-13, atol=1e-15)


# ------------------------------------------------------------------------------ A(ξ), seed Eq. 8
@pytest.mark.parametrize("theta", JAC_THETAS)
def test_left_jacobian_se3_matches_finite_differences(theta):
    rng = np.random.default_rng(int(theta * 1e6) % 2**31)
    for _ in range(3):
        xi = _twists(rng, [theta], v_max=300.0)[0]
        A = se3.left_jacobian_se3(xi)
        N = _numerical_A(xi, h=1e-5)
        # Central difference, h = 1e-5: truncation O(h²)·|A'''| ~ 1e-10·|A| and rounding
        # ε·|T|/h ~ 1e-16·1e3/1e-5 = 1e-8 absolute on entries up to ~|v| = 300; 1e-7 relative to
        # max(1, |A|) is a 10× margin while any wrong coefficient shows up at the 1e-3 level.
        scale = max(1.0, np.abs(A).max())
        assert np.abs(A - N).max() <= 1e-7 * scale, (theta, np.abs(A - N).max())


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-5, 0.05, 0.0999, 0.1001, 0.3, 1.0, 2.0])
def test_left_jacobian_se3_matches_truncated_series(theta):
    rng = np.random.default_rng(100 + int(theta * 1e4))
    xi = _twists(rng, [theta], v_max=300.0)[0]
    A = se3.left_jacobian_se3(xi)
    # The series' remainder is ≤ θ^20·|v|·21/21! ~ 1e-13 at θ = 2; the closed form loses
    # ~ε/θ⁵·θ³|v| ~ 1e-12 just above the θ = 0.1 switch. 1e-10 relative covers both.
    scale = max(1.0, np.abs(A).max())
    assert np.abs(A - _series_A(xi)).max() <= 1e-10 * scale


def test_left_jacobian_se3_series_is_needed_below_switch():
    """The closed-form a₄ = (2θ − 3 sin θ + θ cos θ)/(2θ⁵) cancels catastrophically at small θ."""
    t = 1e-5
    a4_closed = (2 * t - 3 * np.sin(t) + t * np.cos(t)) / (2 * t**5)
    # Its true value is 1/120 − θ²/2520 + … ≈ 1/120; the θ⁵ denominator amplifies ~1e-21 of
    # rounding to O(1e3): wildly off.
    assert abs(a4_closed - 1 / 120) > 1.0
    rng = np.random.default_rng(7)
    xi = _twists(rng, [t], v_max=300.0)[0]
    A = se3.left_jacobian_se3(xi)
    # ... while the library's A stays at the series value (relative 1e-12, a few ulps).
    np.testing.assert_allclose(A, _series_A(xi), rtol=0, atol=1e-12 * max(1.0, np.abs(A).max()))


# ------------------------------------------------------------------------------ adjoints
def test_adjoint_conjugates_twists():
    rng = np.random.default_rng(8)
    T = _random_transforms(rng, 40)
    xi = _twists(rng, rng.uniform(0, np.pi, 40))
    lhs = np.einsum("nij,nj->ni", se3.adjoint(T), xi)
    rhs = se3.twist_vee(T @ se3.twist_hat(xi) @ se3.inverse(T))
    # Products of ~1e3 mm translations and ~1e3 mm twist parts: entries up to ~1e6, ulp ~1e-10.
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-8)


def test_ad_is_lie_bracket():
    rng = np.random.default_rng(9)
    x = _twists(rng, rng.uniform(0, np.pi, 40))
    y = _twists(rng, rng.uniform(0, np.pi, 40))
    X, Y = se3.twist_hat(x), se3.twist_hat(y)
    lhs = np.einsum("nij,nj->ni", se3.ad(x), y)
    rhs = se3.twist_vee(X @ Y - Y @ X)
    # Entries up to ~|v|·|w| ~ 3e3; rounding ~1e-12.
    np.testing.assert_allclose(lhs, rhs, rtol=1e-12, atol=1e-9)


def test_left_jacobian_so3_inv_inverts_left_jacobian_so3():
    rng = np.random.default_rng(13)
    thetas = np.concatenate([[0.0], THETAS])
    w = _unit_vectors(rng, len(thetas)) * thetas[:, None]
    prod = se3.left_jacobian_so3_inv(w) @ se3.left_jacobian_so3(w)
    # J_l is well conditioned for |w| ≤ π (cond ≤ ~π/2·…); a few tens of ulps.
    np.testing.assert_allclose(prod, np.broadcast_to(np.eye(3), prod.shape), rtol=0, atol=1e-13)


def test_left_jacobian_so3_is_derivative_of_exp_so3():
    """d(exp w) exp(w)⁻¹ = hat(J_l(w) dw): an independent check of J_l (the V of exp_se3)."""
    rng = np.random.default_rng(14)
    h = 1e-6
    for theta in JAC_THETAS:
        w = _unit_vectors(rng, 1)[0] * theta
        J = se3.left_jacobian_so3(w)
        N = np.zeros((3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            N[:, k] = se3.log_so3(se3.exp_so3(w + e) @ se3.exp_so3(w - e).T) / (2 * h)
        # Central difference with h = 1e-6: rounding ε/h ~ 1e-10, truncation h² ~ 1e-12.
        np.testing.assert_allclose(J, N, rtol=0, atol=1e-8)
