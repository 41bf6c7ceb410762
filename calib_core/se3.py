"""SO(3) and SE(3): hat/vee, exponential and logarithm, adjoints, and the left Jacobian A(ξ).

Conventions (seed and contract): a twist is ``xi = (v, w)``, translation part first (mm), rotation
part second (rad); ``T = exp(xi^)`` with ``xi^ = [[hat(w), v], [0, 0]]``. Every function accepts a
leading batch shape (``(..., 3)``, ``(..., 6)``, ``(..., 4, 4)``) so that 3000 poses cost one call.

Numerics: the closed-form coefficients of exp, log and of the seed's Eq. (8) are ratios of
differences that cancel as θ → 0 (the θ⁵ denominator of A(ξ) gives garbage below θ ≈ 1e-4). Below
``SERIES_BELOW`` every coefficient is evaluated from its Taylor series instead (truncation error
< 1e-20 there). The logarithm takes its rotation axis from the symmetric part of R when θ is near
π, where the antisymmetric part (sin θ) vanishes: rotations between a camera and a robot base are
often close to a half turn.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

SERIES_BELOW = 0.1
"""θ (rad) below which closed-form coefficients are replaced by their Taylor series."""


def _poly(theta2: Array, coeffs: tuple[float, ...]) -> Array:
    """Σ coeffs[k] · θ^(2k), evaluated by Horner's rule in θ²."""
    out = np.full_like(theta2, coeffs[-1])
    for c in coeffs[-2::-1]:
        out = out * theta2 + c
    return out


def _coefficient(theta: Array, closed_form, series: tuple[float, ...]) -> Array:
    """A θ-dependent coefficient: closed form above ``SERIES_BELOW``, Taylor series below."""
    small = theta < SERIES_BELOW
    safe = np.where(small, 1.0, theta)  # keeps the closed form away from 0/0 where unused
    return np.where(small, _poly(theta * theta, series), closed_form(safe))


# Taylor coefficients (in θ², from θ⁰) of the closed-form ratios used below.
_C_SERIES = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800)
_D_SERIES = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 691 / 1307674368000)
_A1_SERIES = (1 / 2, 0.0, -1 / 720, 1 / 20160, -1 / 1209600, 1 / 119750400)
_A2_SERIES = (1 / 6, 0.0, -1 / 5040, 1 / 181440, -1 / 13305600, 1 / 1556755200)
_A3_SERIES = (1 / 24, -1 / 360, 1 / 13440, -1 / 907200, 1 / 95800320, -1 / 14529715200)
_A4_SERIES = (1 / 120, -1 / 2520, 1 / 120960, -1 / 9979200, 1 / 1245404160, -1 / 217945728000)
_THETA_OVER_SIN_SERIES = (1.0, 1 / 6, 7 / 360, 31 / 15120, 127 / 604800)


# --------------------------------------------------------------------------------------- so(3)
def hat(w: ArrayLike) -> Array:
    """Skew-symmetric matrix of ``w``: ``hat(w) @ x == cross(w, x)``. ``(..., 3) -> (..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def vee(W: ArrayLike) -> Array:
    """Inverse of :func:`hat` (antisymmetric part only). ``(..., 3, 3) -> (..., 3)``."""
    W = np.asarray(W, dtype=float)
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def _rodrigues_coefficients(theta: Array) -> tuple[Array, Array]:
    """``sin θ / θ`` and ``(1 − cos θ) / θ²``, both stable at θ = 0 (written with sinc)."""
    a = np.sinc(theta / np.pi)
    b = 0.5 * np.sinc(theta / (2 * np.pi)) ** 2
    return a, b


def exp_so3(w: ArrayLike) -> Array:
    """Rotation matrix ``exp(hat(w))`` (Rodrigues). ``(..., 3) -> (..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)
    a, b = _rodrigues_coefficients(theta)
    W = hat(w)
    return np.eye(3) + a[..., None, None] * W + b[..., None, None] * (W @ W)


def log_so3(R: ArrayLike) -> Array:
    """Rotation vector ``w`` with ``exp_so3(w) == R`` and ``|w| <= π``. ``(..., 3, 3) -> (..., 3)``.

    Away from π the axis comes from the antisymmetric part ``(R − Rᵀ)/2 = sin θ · hat(a)``; near π
    (cos θ < 0) from the symmetric part ``(R + Rᵀ)/2 − cos θ · I = (1 − cos θ) a aᵀ``, with the
    sign of ``a`` taken from the antisymmetric part.
    """
    R = np.asarray(R, dtype=float)
    cos_t = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    s_vec = vee(R)  # sin θ · a
    sin_t = np.linalg.norm(s_vec, axis=-1)
    theta = np.arctan2(sin_t, cos_t)

    # Branch 1 (θ < π/2): w = θ / sin θ · s_vec.
    ratio = np.where(
        theta < SERIES_BELOW,
        _poly(theta * theta, _THETA_OVER_SIN_SERIES),
        theta / np.where(sin_t > 0, sin_t, 1.0),
    )
    w_small = ratio[..., None] * s_vec

    # Branch 2 (θ ≥ π/2): axis from the largest column of the symmetric part.
    B = 0.5 * (R + np.swapaxes(R, -1, -2)) - cos_t[..., None, None] * np.eye(3)
    k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
    col = np.take_along_axis(B, np.broadcast_to(k[..., None, None], B.shape[:-1] + (1,)), axis=-1)[..., 0]
    axis = col / np.maximum(np.linalg.norm(col, axis=-1, keepdims=True), 1e-300)
    sign = np.where(np.sum(axis * s_vec, axis=-1) < 0, -1.0, 1.0)
    w_large = (sign * theta)[..., None] * axis

    return np.where((cos_t < 0)[..., None], w_large, w_small)


def left_jacobian_so3(w: ArrayLike) -> Array:
    """``J_l(w) = I + (1−cos θ)/θ² W + (θ−sin θ)/θ³ W²``, also the V of ``exp_se3``. ``(..., 3, 3)``."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)
    _, b = _rodrigues_coefficients(theta)
    c = _coefficient(theta, lambda t: (t - np.sin(t)) / t**3, _C_SERIES)
    W = hat(w)
    return np.eye(3) + b[..., None, None] * W + c[..., None, None] * (W @ W)


def left_jacobian_so3_inv(w: ArrayLike) -> Array:
    """``J_l(w)⁻¹ = I − W/2 + (1 − θ sin θ / (2(1 − cos θ)))/θ² W²`` for ``|w| <= π``."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)
    d = _coefficient(theta, lambda t: (1.0 - t * np.sin(t) / (2.0 * (1.0 - np.cos(t)))) / t**2, _D_SERIES)
    W = hat(w)
    return np.eye(3) - 0.5 * W + d[..., None, None] * (W @ W)


# --------------------------------------------------------------------------------------- SE(3)
def make_transform(R: ArrayLike, t: ArrayLike) -> Array:
    """Homogeneous matrix from rotation ``(..., 3, 3)`` and translation ``(..., 3)``."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    T = np.zeros(np.broadcast_shapes(R.shape[:-2], t.shape[:-1]) + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def translation(t: ArrayLike) -> Array:
    """Pure translation ``(..., 3) -> (..., 4, 4)``."""
    t = np.asarray(t, dtype=float)
    T = np.zeros(t.shape[:-1] + (4, 4))
    T[..., 0, 0] = T[..., 1, 1] = T[..., 2, 2] = T[..., 3, 3] = 1.0
    T[..., :3, 3] = t
    return T


def inverse(T: ArrayLike) -> Array:
    """Inverse of a rigid transform ``(..., 4, 4)`` without a general matrix inverse."""
    T = np.asarray(T, dtype=float)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def twist_hat(xi: ArrayLike) -> Array:
    """``xi^ = [[hat(w), v], [0, 0]]`` for ``xi = (v, w)``. ``(..., 6) -> (..., 4, 4)``."""
    xi = np.asarray(xi, dtype=float)
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = hat(xi[..., 3:])
    out[..., :3, 3] = xi[..., :3]
    return out


def twist_vee(X: ArrayLike) -> Array:
    """Inverse of :func:`twist_hat`. ``(..., 4, 4) -> (..., 6)`` as ``(v, w)``."""
    X = np.asarray(X, dtype=float)
    return np.concatenate([X[..., :3, 3], vee(X[..., :3, :3])], axis=-1)


def _exp_se3_single(xi: Array) -> Array:
    """:func:`exp_se3` of one twist with scalar arithmetic: ~20× faster than the batched path for
    the solvers' per-iteration updates and single-pose kinematics, where numpy's per-call
    overhead would dominate (one array is built, from Python floats)."""
    vx, vy, vz, wx, wy, wz = (float(v) for v in xi)
    t2 = wx * wx + wy * wy + wz * wz
    theta = math.sqrt(t2)
    if theta < SERIES_BELOW:
        a = 1.0 - t2 / 6.0 * (1.0 - t2 / 20.0 * (1.0 - t2 / 42.0 * (1.0 - t2 / 72.0)))
        b = 0.5 * (1.0 - t2 / 12.0 * (1.0 - t2 / 30.0 * (1.0 - t2 / 56.0 * (1.0 - t2 / 90.0))))
        c = 0.0
        for k in _C_SERIES[::-1]:  # Horner in θ², as _poly
            c = c * t2 + k
    else:
        a = math.sin(theta) / theta
        h = math.sin(theta / 2) / (theta / 2)
        b = 0.5 * h * h
        c = (theta - math.sin(theta)) / (t2 * theta)
    # R = I + a W + b W², V = I + b W + c W² with W = hat(w), W² = w wᵀ − |w|² I; p = V v.
    xx, yy, zz, xy, xz, yz = wx * wx, wy * wy, wz * wz, wx * wy, wx * wz, wy * wz
    d0, d1, d2 = -(yy + zz), -(xx + zz), -(xx + yy)  # diagonal of W²
    bxy, bxz, byz = b * xy, b * xz, b * yz
    awx, awy, awz = a * wx, a * wy, a * wz
    cxy, cxz, cyz = c * xy, c * xz, c * yz
    bwx, bwy, bwz = b * wx, b * wy, b * wz
    px = (1.0 + c * d0) * vx + (cxy - bwz) * vy + (cxz + bwy) * vz
    py = (cxy + bwz) * vx + (1.0 + c * d1) * vy + (cyz - bwx) * vz
    pz = (cxz - bwy) * vx + (cyz + bwx) * vy + (1.0 + c * d2) * vz
    return np.array(
        [
            [1.0 + b * d0, bxy - awz, bxz + awy, px],
            [bxy + awz, 1.0 + b * d1, byz - awx, py],
            [bxz - awy, byz + awx, 1.0 + b * d2, pz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def exp_se3(xi: ArrayLike) -> Array:
    """``exp(xi^)`` = ``[[exp(hat w), J_l(w) v], [0, 1]]`` (seed Eq. 3). ``(..., 6) -> (..., 4, 4)``."""
    xi = np.asarray(xi, dtype=float)
    if xi.shape == (6,):
        return _exp_se3_single(xi)
    v, w = xi[..., :3], xi[..., 3:]
    t = np.einsum("...ij,...j->...i", left_jacobian_so3(w), v)
    return make_transform(exp_so3(w), t)


def log_se3(T: ArrayLike) -> Array:
    """Twist ``(v, w)`` with ``exp_se3(xi) == T`` and ``|w| <= π``. ``(..., 4, 4) -> (..., 6)``."""
    T = np.asarray(T, dtype=float)
    w = log_so3(T[..., :3, :3])
    v = np.einsum("...ij,...j->...i", left_jacobian_so3_inv(w), T[..., :3, 3])
    return np.concatenate([v, w], axis=-1)


def adjoint(T: ArrayLike) -> Array:
    """``Ad(T)`` acting on twists ``(v, w)``: ``[[R, hat(t) R], [0, R]]``. ``(..., 4, 4) -> (..., 6, 6)``.

    ``(T xi^ T⁻¹)ˇ = Ad(T) xi``: it moves a twist from frame y into frame x for ``T = T_x_y``.
    """
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros(T.shape[:-2] + (6, 6))
    out[..., :3, :3] = R
    out[..., :3, 3:] = hat(t) @ R
    out[..., 3:, 3:] = R
    return out


def ad(xi: ArrayLike) -> Array:
    """Lie bracket matrix ``ad(xi) = [[hat(w), hat(v)], [0, hat(w)]]`` (the seed's Ω). ``(..., 6, 6)``."""
    xi = np.asarray(xi, dtype=float)
    out = np.zeros(xi.shape[:-1] + (6, 6))
    W = hat(xi[..., 3:])
    out[..., :3, :3] = W
    out[..., :3, 3:] = hat(xi[..., :3])
    out[..., 3:, 3:] = W
    return out


def left_jacobian_se3(xi: ArrayLike) -> Array:
    """The seed's matrix ``A(ξ)`` of Eq. (8): the left Jacobian of SE(3). ``(..., 6) -> (..., 6, 6)``.

    ``d(e^ξ^) e^−ξ^ = (A(ξ) dξ)^``, i.e. ``exp(ξ + dξ) ≈ exp((A(ξ) dξ)^) exp(ξ)``, with

        A = I + a₁ Ω + a₂ Ω² + a₃ Ω³ + a₄ Ω⁴,  Ω = ad(ξ),  θ = |w|,
        a₁ = (4 − θ sin θ − 4 cos θ) / (2θ²),    a₂ = (4θ − 5 sin θ + θ cos θ) / (2θ³),
        a₃ = (2 − θ sin θ − 2 cos θ) / (2θ⁴),    a₄ = (2θ − 3 sin θ + θ cos θ) / (2θ⁵),

    which at θ → 0 tend to 1/2, 1/6, 1/24, 1/120 (the series Σ Ωᵏ/(k+1)!).
    """
    xi = np.asarray(xi, dtype=float)
    theta = np.linalg.norm(xi[..., 3:], axis=-1)
    a1 = _coefficient(theta, lambda t: (4 - t * np.sin(t) - 4 * np.cos(t)) / (2 * t**2), _A1_SERIES)
    a2 = _coefficient(theta, lambda t: (4 * t - 5 * np.sin(t) + t * np.cos(t)) / (2 * t**3), _A2_SERIES)
    a3 = _coefficient(theta, lambda t: (2 - t * np.sin(t) - 2 * np.cos(t)) / (2 * t**4), _A3_SERIES)
    a4 = _coefficient(theta, lambda t: (2 * t - 3 * np.sin(t) + t * np.cos(t)) / (2 * t**5), _A4_SERIES)
    O1 = ad(xi)
    O2 = O1 @ O1
    O3 = O2 @ O1
    O4 = O2 @ O2
    return (
        np.eye(6)
        + a1[..., None, None] * O1
        + a2[..., None, None] * O2
        + a3[..., None, None] * O3
        + a4[..., None, None] * O4
    )


def rotation_angle(R: ArrayLike) -> Array:
    """Angle (rad) of a rotation matrix, accurate at 0 and π. ``(..., 3, 3) -> (...)``."""
    return np.linalg.norm(log_so3(R), axis=-1)


def is_rigid(T: ArrayLike, tol: float = 1e-6) -> bool:
    """Whether ``T`` (4, 4) is a rigid transform: orthonormal rotation, det +1, last row 0 0 0 1."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (
        np.allclose(R.T @ R, np.eye(3), atol=tol) and np.linalg.det(R) > 0 and np.allclose(T[3], [0, 0, 0, 1], atol=tol)
    )


def project_to_so3(R: ArrayLike) -> Array:
    """Nearest rotation matrix (SVD), for matrices that are rotations up to rounding. ``(3, 3)``."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt
