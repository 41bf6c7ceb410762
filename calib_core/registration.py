"""Pose from points (seed §4.2, Eqs. 1–2): Umeyama/Kabsch for ordered points, rigid CPD for unordered.

Both return ``T`` with ``Y ≈ T · X``: ``X`` are model points (the chessboard in the platform frame),
``Y`` the measured points (camera frame), so ``T = T_camera_platform``.

Why a CPD of our own: pycpd's PyPI release always estimates a scale, and probreg's fixed-scale σ²
update drops the model-spread term; with an outlier weight ``w > 0`` CPD also needs normalised
coordinates, or the uniform component's density depends on the unit of length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from . import se3
from .errors import InputError
from .se3 import Array


def umeyama(X: ArrayLike, Y: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Least-squares rigid transform ``T`` (no scale, no reflection) minimising ``Σ w |T X − Y|²``.

    ``X`` (N, 3) model points, ``Y`` (..., N, 3) measured points (a batch of poses at once),
    ``weights`` (N,) or (..., N) optional. Returns ``(..., 4, 4)``. Umeyama (1991), Kabsch (1976).
    """
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if weights is None and Y.ndim == 2:
        return _kabsch(X, Y)
    w = np.ones(Y.shape[:-1]) if weights is None else np.broadcast_to(np.asarray(weights, float), Y.shape[:-1])
    wsum = w.sum(axis=-1, keepdims=True)
    mx = np.einsum("...n,...ni->...i", w, np.broadcast_to(X, Y.shape)) / wsum
    my = np.einsum("...n,...ni->...i", w, Y) / wsum
    H = np.einsum("...n,...ni,...nj->...ij", w, Y - my[..., None, :], X - mx[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(H.shape)
    D[..., 0, 0] = D[..., 1, 1] = 1.0
    D[..., 2, 2] = np.where(d == 0, 1.0, d)
    R = U @ D @ Vt
    t = my - np.einsum("...ij,...j->...i", R, mx)
    return se3.make_transform(R, t)


def _kabsch(X: Array, Y: Array) -> Array:
    """:func:`umeyama` of one unweighted pose, (N, 3) each: the same transform with plain matrix
    products (half the time of the batched einsums; every tracked frame starts its fit here)."""
    n = len(X)
    mx, my = X.sum(axis=0) / n, Y.sum(axis=0) / n
    U, _, Vt = np.linalg.svd((Y - my).T @ (X - mx))
    R = U @ Vt
    if np.linalg.det(R) < 0:  # a reflection: flip the axis of the smallest singular value
        U[:, 2] = -U[:, 2]
        R = U @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, my - R @ mx
    return T


@dataclass(frozen=True)
class CPDResult:
    """Outcome of :func:`rigid_cpd`."""

    T: Array  # (4, 4), Y ≈ T X
    correspondence: Array  # (M,) int: model index of each measured point, −1 for an outlier
    sigma2: float  # final GMM variance, mm²
    iterations: int


def rigid_cpd(
    X: ArrayLike,
    Y: ArrayLike,
    *,
    w: float = 0.1,
    initial: Array | None = None,
    max_iterations: int = 200,
    tolerance: float = 1e-4,
    outlier_sigmas: float = 4.0,
) -> CPDResult:
    """Rigid Coherent Point Drift with fixed scale (Myronenko & Song 2010, Fig. 2 with s = 1).

    The model points ``X`` (N, 3) are the centroids of a Gaussian mixture fitted to the measured
    points ``Y`` (M, 3), in any order, with a uniform outlier component of weight ``w`` ∈ [0, 1).
    ``initial`` (4, 4) is a starting guess of ``T`` (e.g. the robot-predicted platform pose): a
    chessboard grid is symmetric under a half turn, so without one the answer is only determined
    up to that symmetry. After EM converges the points are matched one-to-one (Hungarian
    assignment on the aligned distances, where leaving a point unmatched costs ``outlier_sigmas``
    robust standard deviations), unmatched points are outliers, and ``T`` is refined by
    :func:`umeyama` on the inliers, so on ordered, outlier-free data the result equals Umeyama's.
    """
    from scipy.optimize import linear_sum_assignment  # imported here: 0.2 s that ordered data never need

    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    if not 0 <= w < 1:
        raise InputError(f"CPD outlier weight w must be in [0, 1), got {w}")
    if len(X) < 3 or len(Y) < 3:
        raise InputError("CPD needs at least 3 model and 3 measured points")
    T0 = np.eye(4) if initial is None else np.asarray(initial, dtype=float)

    # Normalise: start from the initial guess, centre both sets, one common scale (a rigid
    # transform must keep lengths, so the two sets cannot be scaled separately).
    Xi = X @ T0[:3, :3].T + T0[:3, 3]
    cx, cy = Xi.mean(axis=0), Y.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum((Xi - cx) ** 2, axis=1)))
    Xn, Yn = (Xi - cx) / scale, (Y - cy) / scale
    N, M, D = len(Xn), len(Yn), 3

    R, t = np.eye(3), np.zeros(3)
    y2 = np.sum(Yn**2, axis=1)
    x2 = np.sum(Xn**2, axis=1)  # rotation keeps |R x|²; |R x + t|² is expanded below
    sigma2 = (N * y2.sum() + M * x2.sum() - 2 * Yn.sum(axis=0) @ Xn.sum(axis=0)) / (D * N * M)
    log_c = np.log(w / (1 - w) * N / M) + D / 2 * np.log(2 * np.pi) if w > 0 else -np.inf
    it = 0
    for it in range(1, max_iterations + 1):
        TX = Xn @ R.T + t
        d2 = y2[:, None] + np.sum(TX**2, axis=1)[None, :] - 2 * Yn @ TX.T  # (M, N), one matmul
        log_num = -np.maximum(d2, 0.0) / (2 * sigma2)
        peak = log_num.max(axis=1)  # log-sum-exp by hand: scipy's costs more than this whole step
        log_sum = peak + np.log(np.exp(log_num - peak[:, None]).sum(axis=1))
        log_den = np.logaddexp(log_sum, log_c + D / 2 * np.log(sigma2))
        P = np.exp(log_num - log_den[:, None])  # (M, N): posterior of centroid n for point m
        Py, Px = P.sum(axis=1), P.sum(axis=0)
        Np = Py.sum()
        if Np < 1e-12:
            break
        mu_y, mu_x = Py @ Yn / Np, Px @ Xn / Np
        Yh, Xh = Yn - mu_y, Xn - mu_x
        A = Yh.T @ P @ Xh  # (3, 3)
        U, _, Vt = np.linalg.svd(A)
        C = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
        R = U @ C @ Vt
        t = mu_y - R @ mu_x
        # Fixed-scale σ² update: both spreads stay (probreg drops the model's).
        sigma2_new = (Py @ np.sum(Yh**2, axis=1) - 2 * np.trace(A.T @ R) + Px @ np.sum(Xh**2, axis=1)) / (Np * D)
        converged = abs(sigma2 - sigma2_new) < tolerance * sigma2
        sigma2 = max(sigma2_new, 1e-16)
        # EM only has to settle the correspondences: the one-to-one matching and the exact fit
        # below give the final pose, so a loose relative tolerance loses nothing.
        if converged or sigma2 <= 1e-16:
            break

    # Back to the original coordinates: Y = cy + scale·(R (Xi − cx)/scale + t) with Xi = T0 X.
    T_norm = se3.make_transform(R, cy + scale * t - R @ cx)
    T = T_norm @ T0

    # One-to-one matching with an "unmatched" option per measured point, costing the outlier
    # cut-off: without it an outlier next to a hidden corner would push true corners onto their
    # neighbours in a chain. The cut-off comes from the nearest-model distances (robust σ).
    TX = X @ T[:3, :3].T + T[:3, 3]
    d2 = np.sum((Y[:, None, :] - TX[None, :, :]) ** 2, axis=2)
    robust_sigma = max(1.4826 * np.median(np.sqrt(d2.min(axis=1))), 1e-9 * scale)
    cutoff2 = (outlier_sigmas * robust_sigma) ** 2
    rows, cols = linear_sum_assignment(np.hstack([d2, np.full((M, M), cutoff2)]))
    inlier = cols < N
    corr = -np.ones(M, dtype=int)
    corr[rows[inlier]] = cols[inlier]
    if inlier.sum() >= 3:
        T = umeyama(X[cols[inlier]], Y[rows[inlier]])
    return CPDResult(T=T, correspondence=corr, sigma2=float(sigma2 * scale**2), iterations=it)
