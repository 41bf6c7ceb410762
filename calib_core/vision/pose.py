"""Platform pose from a stereo observation of the chessboard (seed §4.2), camera frame.

Two estimates, each better than the last:

1. :func:`pose_from_points`: rigid fit of the pattern to the triangulated corners (Umeyama, the
   core's registration), then Gauss–Newton on the Mahalanobis distances with each corner's 3×3
   covariance, so the poorly known depth direction counts for less.
2. :func:`refine_pose_reprojection`: minimise the reprojection error of the pattern in both
   images over SE(3). Triangulated points carry correlated, depth-dominated errors; the pixels
   are the actual measurements, so this is the maximum-likelihood pose under pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import se3
from ..registration import umeyama
from ..se3 import Array
from .camera import StereoCamera
from .triangulate import projection_jacobian


@dataclass(frozen=True)
class PoseEstimate:
    T: Array  # (4, 4) T_camera_pattern
    covariance: Array  # (6, 6) of a left perturbation (v, w) in the camera frame
    rms: float  # RMS residual: mm (points) or px (reprojection)
    iterations: int


def _gauss_newton(normal_equations, T: Array, max_iterations: int = 20) -> tuple[Array, float, Array, int]:
    """Minimise a sum of squares ``c(T) = |r(T)|²`` over left perturbations ``T ← exp(δ^) T``.

    ``normal_equations(T)`` returns ``(c, H, g)`` with ``H = JᵀJ`` (6, 6) and ``g = Jᵀr`` (6,)
    for the residuals' Jacobian ``J`` w.r.t. ``δ``: the callers form them directly, without the
    residual vector, when that is cheaper. Returns T, c, H (at T) and the iterations.
    """
    c, H, g = normal_equations(T)
    it = 0
    for it in range(1, max_iterations + 1):
        delta = -np.linalg.solve(H, g)
        # δᵀHδ is the decrease of c the step predicts: below 1e-12 (χ² units, or px²) T is the
        # minimum to far below the noise, and the step is not worth another evaluation.
        if delta @ H @ delta < 1e-12:
            break
        T_new = se3.exp_se3(delta) @ T
        c_new, H_new, g_new = normal_equations(T_new)
        if c_new > c:  # at the minimum to rounding
            break
        T, c, H, g = T_new, c_new, H_new, g_new
    return T, c, H, it


def pose_from_points(
    pattern: Array, points: Array, covariance: Array | None = None, *, information: Array | None = None
) -> PoseEstimate:
    """``T_camera_pattern`` from pattern points (N, 3) and their measured positions (N, 3), mm.

    With ``covariance`` (N, 3, 3) the fit is weighted by each corner's inverse covariance and the
    returned covariance is the fit's (6, 6); without it, plain Umeyama and an isotropic estimate.
    ``information`` (N, 3, 3), the inverse covariances, when the caller has them (a triangulation
    does): it saves inverting ``covariance``.
    """
    T0 = umeyama(pattern, points)
    if covariance is None:
        res = points - (pattern @ T0[:3, :3].T + T0[:3, 3])
        sigma2 = np.sum(res**2) / max(3 * len(points) - 6, 1)
        J = np.concatenate([np.broadcast_to(np.eye(3), (len(points), 3, 3)), -se3.hat(points - res)], axis=2)
        cov = sigma2 * np.linalg.inv(np.einsum("kia,kib->ab", J, J))
        return PoseEstimate(T0, cov, float(np.sqrt(np.mean(np.sum(res**2, axis=1)))), 0)
    info = np.linalg.inv(covariance) if information is None else information  # Λ_k = Σ_k⁻¹ (N, 3, 3)
    info_sum = info.sum(axis=0)

    def normal_equations(T):
        # Mahalanobis residuals e_k = y_k − p_k, y_k = T x_k, with ∂y/∂δ = [I, −hat(y)]:
        # c = Σ eᵀΛe, H = Σ [I, −ŷ]ᵀ Λ [I, −ŷ], g = Σ [I, −ŷ]ᵀ Λ e — the whitened residuals'
        # JᵀJ and Jᵀr, summed per corner (3 × 3 blocks) instead of built as a (3N, 6) matrix.
        y = pattern @ T[:3, :3].T + T[:3, 3]
        info_e = np.einsum("kij,kj->ki", info, y - points)
        y_hat = se3.hat(y)
        info_y_hat = info @ y_hat
        H = np.empty((6, 6))
        H[:3, :3] = info_sum
        H[:3, 3:] = -info_y_hat.sum(axis=0)
        H[3:, :3] = H[:3, 3:].T
        H[3:, 3:] = np.einsum("kji,kjl->il", y_hat, info_y_hat)  # Σ ŷᵀ Λ ŷ
        g = np.concatenate([info_e.sum(axis=0), np.einsum("kij,kj->i", y_hat, info_e)])  # −ŷᵀ = ŷ
        return float(np.sum((y - points) * info_e)), H, g

    T, _c, H, it = _gauss_newton(normal_equations, T0)
    res = pattern @ T[:3, :3].T + T[:3, 3] - points
    return PoseEstimate(T, np.linalg.inv(H), float(np.sqrt(np.mean(np.sum(res**2, axis=1)))), it)


def refine_pose_reprojection(
    camera: StereoCamera,
    pattern: Array,
    T_initial: Array,
    left_ideal: Array,
    right_ideal: Array,
    *,
    pixel_sigma: float = 0.1,
) -> PoseEstimate:
    """Pose minimising the reprojection error in both images (undistorted pixels (N, 2) each).

    The Jacobian is exact: ``∂π/∂δ = ∂π/∂X · [I, −hat(X)]`` for ``X = T x`` in the camera frame.
    The covariance assumes isotropic pixel noise ``pixel_sigma``; ``rms`` is in pixels.
    """
    obs = np.concatenate([left_ideal, right_ideal], axis=1)  # (N, 4)
    P1, P2 = camera.projection_matrices

    def normal_equations(T):
        X = pattern @ T[:3, :3].T + T[:3, 3]
        Xh = np.hstack([X, np.ones((len(X), 1))])
        a, b = Xh @ P1.T, Xh @ P2.T
        pred = np.concatenate([a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:]], axis=1)
        dX = np.concatenate([np.broadcast_to(np.eye(3), (len(X), 3, 3)), -se3.hat(X)], axis=2)
        J = (projection_jacobian(camera, X) @ dX).reshape(-1, 6)  # (4N, 6)
        r = (pred - obs).ravel()
        return float(r @ r), J.T @ J, J.T @ r

    T, c, H, it = _gauss_newton(normal_equations, T_initial)
    return PoseEstimate(T, pixel_sigma**2 * np.linalg.inv(H), float(np.sqrt(c / obs.size)), it)
