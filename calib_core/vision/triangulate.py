"""Two-view triangulation of matched corners with per-point covariance (camera frame, mm).

Optimal (Hartley–Sturm) triangulation: the undistorted pixel pairs are first moved the least
distance that makes them satisfy the epipolar constraint exactly (:func:`correct_matches`, the
minimiser ``cv2.correctMatches`` finds, by Kanatani's iterated correction), then intersected
(``cv2.triangulatePoints``, exact for consistent pairs). Under isotropic Gaussian pixel noise this
is the maximum-likelihood point. Its first-order covariance is the inverse Fisher
information ``σ² (JᵀJ)⁻¹`` with ``J`` (4, 3) the Jacobian of the point's projection into both
images: depth uncertainty comes out several times the lateral, growing with depth², as a stereo
camera's does.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..se3 import Array
from .camera import StereoCamera


@dataclass(frozen=True)
class Triangulation:
    points: Array  # (N, 3) camera frame, mm
    covariance: Array  # (N, 3, 3) mm²
    epipolar_px: Array  # (N,) distance moved to satisfy the epipolar constraint (Sampson), pixels
    left_ideal: Array  # (N, 2) undistorted left pixels
    right_ideal: Array  # (N, 2) undistorted right pixels
    information: Array | None = None  # (N, 3, 3) mm⁻², the inverse of ``covariance``


def sampson_distance(F: Array, left: Array, right: Array) -> Array:
    """First-order geometric distance (px) of pixel pairs (N, 2) from satisfying ``x_rᵀ F x_l = 0``."""
    left, right = np.asarray(left, dtype=float), np.asarray(right, dtype=float)
    Fx = left @ F[:, :2].T + F[:, 2]  # F x_l, x_l = (u, v, 1)
    Ftx = right @ F[:2] + F[2]  # Fᵀ x_r
    num = np.sum(right * Fx[:, :2], axis=1) + Fx[:, 2]
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


def projection_jacobian(camera: StereoCamera, points: Array) -> Array:
    """``∂(u_l, v_l, u_r, v_r)/∂X`` (N, 4, 3) of the ideal pinhole projections at points (N, 3)."""
    out = np.empty((len(points), 4, 3))
    for k, (M, R, t) in enumerate(((camera.M1, np.eye(3), np.zeros(3)), (camera.M2, camera.R, camera.T))):
        Xc = points @ R.T + t
        x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        # d(f x/z, f y/z)/dXc, with the skew of M included through its first two rows.
        dn = np.zeros((len(points), 2, 3))
        dn[:, 0, 0] = 1 / z
        dn[:, 0, 2] = -x / z**2
        dn[:, 1, 1] = 1 / z
        dn[:, 1, 2] = -y / z**2
        out[:, 2 * k : 2 * k + 2] = M[:2, :2] @ dn @ R
    return out


def correct_matches(
    F: Array, left: Array, right: Array, *, tol_px: float = 1e-6, max_iterations: int = 20
) -> tuple[Array, Array]:
    """The pixel pairs nearest to ``left``, ``right`` (N, 2) that satisfy ``x_rᵀ F x_l = 0`` exactly.

    The same minimiser of ``|Δ_l|² + |Δ_r|²`` as ``cv2.correctMatches`` (Hartley–Sturm), found by
    iterating the first-order (Sampson) correction about the corrected points (K. Kanatani,
    Y. Sugaya, H. Niitsuma, "Triangulation from two views revisited: Hartley–Sturm vs. optimal
    correction", BMVC 2008). It converges quadratically: iterating stops at a step below
    ``tol_px``, which leaves an error of ~``tol_px``² (2 iterations for corrections of a tenth of
    a pixel, 3 for pixels); it agrees with ``correctMatches`` to ~1e-12 px. Hand-written rather than OpenCV's
    because ``correctMatches`` solves a degree-6 polynomial per point (≈ 1.3 ms for the board's 54
    corners, most of a tracked frame's triangulation); this is ≈ 0.05 ms an iteration. Returns
    ``(left_corrected, right_corrected)`` (N, 2), the same (undistorted) pixels as the input.
    """
    # Both pixels of pair k as one column x_k = (x_l, y_l, x_r, y_r) (4, N). The constraint
    # f(x) = x̂_rᵀ F x̂_l is the quadratic ½ xᵀKx + bᵀx + F₂₂, K = [[0, F₂ᵀ], [F₂, 0]] with
    # F₂ = F[:2, :2] and b = (F[2, :2], F[:2, 2]); its gradient is Kx + b. One (4 × 4) product an
    # iteration keeps numpy's per-call overhead (which dominates at 54 points) low.
    x = np.vstack([np.asarray(left, dtype=float).T, np.asarray(right, dtype=float).T])
    K = np.zeros((4, 4))
    K[:2, 2:], K[2:, :2] = F[:2, :2].T, F[:2, :2]
    bias = np.concatenate([F[2, :2], F[:2, 2]])[:, None]
    d = np.zeros_like(x)  # the corrections: corrected = x − d
    for _ in range(max_iterations):
        c = x - d
        grad = K @ c + bias
        value = 0.5 * np.sum(c * (grad + bias), axis=0) + F[2, 2]  # f at the corrected points
        # The constraint linearised about the corrected points, evaluated at the input points, is
        # zero for the least-norm d along the gradient.
        target = value + np.sum(grad * d, axis=0)
        new = grad * (target / np.maximum(np.sum(grad * grad, axis=0), 1e-300))
        step = float(np.max(np.abs(new - d), initial=0.0))
        d = new
        if step < tol_px:
            break
    corrected = (x - d).T
    return corrected[:, :2].copy(), corrected[:, 2:].copy()


def triangulate(camera: StereoCamera, left_px: Array, right_px: Array, *, pixel_sigma: float = 0.1) -> Triangulation:
    """Triangulate matched distorted pixels (N, 2) of the left and right image.

    ``pixel_sigma`` (px) is the corner detector's noise, used for the covariance.
    """
    ul = camera.undistort_pixels(left_px, "left")
    ur = camera.undistort_pixels(right_px, "right")
    return triangulate_ideal(camera, ul, ur, pixel_sigma=pixel_sigma)


def triangulate_ideal(
    camera: StereoCamera,
    left_ideal: Array,
    right_ideal: Array,
    *,
    pixel_sigma: float = 0.1,
    epipolar_px: Array | None = None,
) -> Triangulation:
    """:func:`triangulate` of undistorted pixels (N, 2); ``epipolar_px`` (N,), their Sampson
    distances, when the caller has them already."""
    ul, ur = left_ideal, right_ideal
    F = camera.fundamental_matrix
    epi = sampson_distance(F, ul, ur) if epipolar_px is None else epipolar_px
    cl, cr = correct_matches(F, ul, ur)
    P1, P2 = camera.projection_matrices
    Xh = cv2.triangulatePoints(P1, P2, cl.T, cr.T)
    X = (Xh[:3] / Xh[3]).T
    J = projection_jacobian(camera, X)
    information = (np.swapaxes(J, 1, 2) @ J) / pixel_sigma**2
    return Triangulation(X, np.linalg.inv(information), epi, ul, ur, information)
