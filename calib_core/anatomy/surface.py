"""Surface refinement: points digitised on the bone (camera frame) against its mesh (model frame).

:func:`refine_surface` is a trimmed point-to-plane ICP (Chen & Medioni 1992; trimming after
Chetverikov et al. 2002) run from several starts around a seed ``T_camera_model`` (the paired
fiducials, or ≥ 3 rough landmarks): the seed and the seed turned by ±``spread_deg`` about the
three principal axes of the surface points, through their centroid. Every start is iterated on
the planes of the nearest triangles (one k-d tree query a step); the start with the lowest
trimmed RMS is then finished on exact closest points (keeping the points within 3 robust σ),
which also give the reported point-to-surface RMS and maximum over *all* points (the rejected
ones included: a point that slipped off the bone shows there).

:func:`icp_point_to_point` is the plain ICP (Besl & McKay 1992) the benchmark compares with: the
same seed, the same trimming, exact closest points, a Kabsch fit per step.

Each step of the point-to-plane ICP works in the model frame: with ``G = T_model_camera`` and a
surface point ``p = G s``, nearest-plane point ``c`` and normal ``n``, the left perturbation
``G ← exp(δ^) G`` changes the residual ``nᵀ(p − c)`` by ``[nᵀ, (p × n)ᵀ] δ``; the trimmed
least-squares step solves those rows. Its normal matrix ``H_s`` gives the fit's first-order pose
covariance ``σ_s² H_s⁻¹`` (``σ_s`` from the median absolute plane residual, robust to the
trimmed points), mapped to the camera frame's left perturbation by ``Ad(T_camera_model)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .. import se3
from ..registration import umeyama
from ..se3 import Array
from .mesh import SurfaceIndex
from .paired import transform_points


@dataclass(frozen=True)
class SurfaceFit:
    """Outcome of :func:`refine_surface` or :func:`icp_point_to_point`."""

    T: Array  # (4, 4) T_camera_model
    distances: Array  # (M,) exact point-to-surface distances at T, mm
    inliers: Array  # (M,) bool: kept by the trimming at the last step
    iterations: int  # steps of the chosen start
    covariance: Array | None  # (6, 6) left-perturbation covariance of T (camera frame), point-to-plane only
    starts: int  # starts tried

    @property
    def n_points(self) -> int:
        return len(self.distances)

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.distances**2)))

    @property
    def max_mm(self) -> float:
        return float(self.distances.max())

    @property
    def inlier_rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.distances[self.inliers] ** 2)))

    def to_json(self) -> dict:
        return {
            "rms_mm": self.rms_mm,
            "max_mm": self.max_mm,
            "n_points": self.n_points,
            "inlier_rms_mm": self.inlier_rms_mm,
            "n_inliers": int(self.inliers.sum()),
            "iterations": self.iterations,
            "starts": self.starts,
        }


DEGENERATE_BELOW = 1e-6
"""Smallest over largest eigenvalue of the scale-free point-to-plane normal matrix below which the
surface is taken not to determine the pose (a cylinder's axis, a sphere's rotations): no covariance."""


def _conditioning(P: Array, n: Array) -> float:
    """λ_min/λ_max of the point-to-plane normal matrix of points ``P`` (M, 3) with normals ``n``
    (M, 3), made scale-free: twists about the points' centroid, rotations times their RMS radius
    (so that mm and rad are commensurate). 1 for an ideal spread of normals, 0 when the fit can slide."""
    c = P.mean(axis=0)
    L = max(float(np.sqrt(np.mean(np.sum((P - c) ** 2, axis=1)))), 1e-9)
    J = np.hstack([n, np.cross(P - c, n) / L])
    w = np.linalg.eigvalsh(J.T @ J)
    return float(max(w[0], 0.0) / w[-1]) if w[-1] > 0 else 0.0


def _kept(d: Array, trim: float) -> Array:
    """Mask of the ``1 − trim`` fraction of smallest ``d`` (at least 6 points)."""
    n_keep = max(6, int(np.ceil((1.0 - trim) * len(d))))
    if n_keep >= len(d):
        return np.ones(len(d), dtype=bool)
    keep = np.zeros(len(d), dtype=bool)
    keep[np.argpartition(d, n_keep - 1)[:n_keep]] = True
    return keep


def _plane_rows(P: Array, c: Array, n: Array) -> tuple[Array, Array]:
    """Rows ``[nᵀ, (p × n)ᵀ]`` (M, 6) and signed residuals ``nᵀ(p − c)`` (M,) of point-to-plane terms."""
    return np.hstack([n, np.cross(P, n)]), np.sum(n * (P - c), axis=1)


def _robust_sigma(e: Array) -> float:
    """σ of signed residuals from their median absolute value (1.4826 · MAD about 0)."""
    return 1.4826 * float(np.median(np.abs(e)))


def _inliers(e: Array, trim: float, reject_sigmas: float | None) -> Array:
    """Fixed-fraction trimming, or (``reject_sigmas``) the points within that many robust σ."""
    if reject_sigmas is None:
        return _kept(np.abs(e), trim)
    keep = np.abs(e) <= reject_sigmas * _robust_sigma(e)
    return keep if keep.sum() >= 6 else _kept(np.abs(e), trim)


def _plane_icp(
    index: SurfaceIndex,
    S: Array,
    G: Array,
    *,
    trim: float,
    max_iterations: int,
    exact: bool,
    tol: float,
    reject_sigmas: float | None = None,
) -> tuple[Array, int, Array]:
    """Trimmed point-to-plane ICP on ``G = T_model_camera`` (4, 4) for camera points ``S`` (M, 3).
    Returns ``(G, steps, RMS of the kept residuals of the last step)``."""
    it = 0
    rms = np.inf
    for it in range(1, max_iterations + 1):
        P = transform_points(G, S)
        if exact:
            c, _, f = index.closest(P)
            n = index.normals[f]
        else:
            c, n = index.nearest_planes(P)
        J, e = _plane_rows(P, c, n)
        keep = _inliers(e, trim, reject_sigmas)
        Jk, ek = J[keep], e[keep]
        H = Jk.T @ Jk
        H[np.diag_indices(6)] += 1e-9 * np.trace(H)  # a flat patch leaves a direction free: keep it still
        delta = np.linalg.solve(H, -Jk.T @ ek)
        G = se3.exp_se3(delta) @ G
        rms = float(np.sqrt(np.mean(ek**2)))
        if np.linalg.norm(delta[:3]) < tol and np.linalg.norm(delta[3:]) < tol * 1e-3:
            break
    return G, it, rms


def _starts(T_seed: Array, S: Array, spread_deg: float) -> list[Array]:
    """The seed and the seed turned by ±spread about the principal axes of ``S`` through its centroid."""
    if spread_deg <= 0:
        return [T_seed]
    c = S.mean(axis=0)
    _, V = np.linalg.eigh((S - c).T @ (S - c))
    out = [T_seed]
    for k in range(3):
        for sign in (1, -1):
            R = se3.exp_so3(sign * np.deg2rad(spread_deg) * V[:, k])
            turn = se3.make_transform(R, c - R @ c)  # a rotation about the centroid, camera frame
            out.append(turn @ T_seed)
    return out


def refine_surface(
    index: SurfaceIndex,
    surface_points: ArrayLike,
    T_seed: ArrayLike,
    *,
    trim: float = 0.15,
    spread_deg: float = 10.0,
    coarse_iterations: int = 30,
    fine_iterations: int = 10,
    reject_sigmas: float = 3.0,
    tol_mm: float = 1e-5,
) -> SurfaceFit:
    """Trimmed point-to-plane ICP of camera-frame ``surface_points`` (M ≥ 6, 3) onto the mesh of
    ``index`` (model frame), from several starts around ``T_seed = T_camera_model`` (4, 4).

    ``trim``: the fraction of the largest residuals left out at each step of the starts (outliers:
    points off the bone, a slipped pointer); the finish on exact closest points keeps instead the
    points within ``reject_sigmas`` robust σ (1.4826 · median |residual|): a fixed-fraction trim
    would also drop the good points' tails, costing accuracy (a 15 % trim nearly doubles the pose
    variance of Gaussian data) and making ``σ² H⁻¹`` an underestimate. Returns the refined
    ``T_camera_model`` with its exact point-to-surface distances."""
    S = np.asarray(surface_points, dtype=float)
    T_seed = np.asarray(T_seed, dtype=float)
    candidates = []
    starts = _starts(T_seed, S, spread_deg)
    for T0 in starts:
        G, it, rms = _plane_icp(
            index, S, se3.inverse(T0), trim=trim, max_iterations=coarse_iterations, exact=False, tol=tol_mm
        )
        candidates.append((rms, it, G))
    rms, it0, G = min(candidates, key=lambda c: c[0])
    G, it1, _ = _plane_icp(
        index,
        S,
        G,
        trim=trim,
        max_iterations=fine_iterations,
        exact=True,
        tol=tol_mm,
        reject_sigmas=reject_sigmas,
    )
    # Final residuals and the covariance of the fit, on exact closest points.
    P = transform_points(G, S)
    c, d, f = index.closest(P)
    J, e = _plane_rows(P, c, index.normals[f])
    keep = _inliers(e, trim, reject_sigmas)
    sigma = _robust_sigma(e)
    H = J[keep].T @ J[keep]
    T = se3.inverse(G)
    cov = None
    if _conditioning(P[keep], index.normals[f][keep]) > DEGENERATE_BELOW:
        Ad = se3.adjoint(T)
        cov = Ad @ (sigma**2 * np.linalg.inv(H)) @ Ad.T  # camera-frame perturbation ε = −Ad(T) δ
    return SurfaceFit(T=T, distances=d, inliers=keep, iterations=it0 + it1, covariance=cov, starts=len(starts))


def icp_point_to_point(
    index: SurfaceIndex,
    surface_points: ArrayLike,
    T_seed: ArrayLike,
    *,
    trim: float = 0.15,
    max_iterations: int = 50,
    tol_mm: float = 1e-4,
) -> SurfaceFit:
    """Plain trimmed point-to-point ICP from one seed (the baseline :func:`refine_surface` must beat)."""
    S = np.asarray(surface_points, dtype=float)
    G = se3.inverse(np.asarray(T_seed, dtype=float))
    it = 0
    keep = np.ones(len(S), dtype=bool)
    for it in range(1, max_iterations + 1):
        P = transform_points(G, S)
        c, d, _ = index.closest(P)
        keep = _kept(d, trim)
        G_new = umeyama(S[keep], c[keep])
        step = np.max(np.linalg.norm(transform_points(G_new, S) - P, axis=1))
        G = G_new
        if step < tol_mm:
            break
    _, d, _ = index.closest(transform_points(G, S))
    return SurfaceFit(T=se3.inverse(G), distances=d, inliers=_kept(d, trim), iterations=it, covariance=None, starts=1)
