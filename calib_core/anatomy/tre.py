"""Registration error statistics: FLE from FRE, Fitzpatrick's predicted TRE, TRE covariance.

Terms (Fitzpatrick, West & Maurer, IEEE TMI 17(5), 1998): the fiducial localisation
error FLE is the error of one localised fiducial, here always its 3-D RMS, ``FLE² = E|e|²``
(= 3σ² for isotropic noise of σ per axis); the fiducial registration error FRE is the RMS
residual after the fit; the target registration error TRE(r) is the displacement of a point
``r`` that was not used in the fit.

Eq. (46), derived to first order (isotropic, independent FLE; ``x_i`` the model fiducials relative
to their centroid, ``r`` the target relative to the same centroid, both in the principal frame
of the fiducials, N of them). The least-squares fit's error is a left perturbation ``(δt, δθ)``
about the centroid; the translation and rotation decouple there, with
``Cov(δt) = σ²/N · I`` and ``Cov(δθ) = σ² M⁻¹``, ``M = Σ_i ([x_i]×)ᵀ[x_i]× = Σ_i (|x_i|² I − x_i x_iᵀ)``
(the fiducials' inertia tensor). In the principal frame ``M`` is diagonal and
``M_kk = Σ_i (|x_i|² − x_ik²) = N f_k²``: ``f_k`` is the RMS *distance of the fiducials from
principal axis k* (not their spread along it). The target moves by ``δt + δθ × r``, so

    ⟨TRE²(r)⟩ = 3σ²/N + σ² Σ_k (|r|² − r_k²) / (N f_k²) = FLE²/N · (1 + ⅓ Σ_k d_k²/f_k²),

with ``d_k² = |r|² − r_k²`` the squared *distance of the target from principal axis k* (the
cross terms vanish about the centroid). Both ratios are squared distances from the axes — using
the coordinates ``r_k`` along the axes, or unsquared ``d_k/f_k``, are the usual mistakes.

The same paper's expected FRE: ``⟨FRE²⟩ ≈ (1 − 2/N) FLE²`` (3N measured coordinates, 6 fitted
parameters), so ``FLE ≈ FRE · √(N / (N − 2))``, unbiased in the square.

With anisotropic, point-specific noise there is no closed form; the first-order TRE covariance at
a target ``q = T r`` (camera frame) is ``A(q) C A(q)ᵀ`` with ``C`` the 6×6 pose covariance
(:mod:`calib_core.anatomy.paired`) and ``A(q) = [I, −[q]×]``; for ``Σ_i = σ² I`` and the
unweighted fit it reduces to eq. (46) exactly (the tests check this).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..se3 import Array
from .paired import point_jacobian, transform_points


def fle_from_fre(fre_mm: float, n: int) -> float:
    """FLE (3-D RMS, mm) estimated from the FRE of ``n`` ≥ 3 fiducials: ``FRE · √(N/(N−2))``
    (Fitzpatrick et al. 1998, ⟨FRE²⟩ ≈ (1 − 2/N) FLE² inverted; unbiased for FLE², first order)."""
    if n < 3:
        raise ValueError("at least 3 fiducials are needed to estimate the FLE")
    return float(fre_mm) * float(np.sqrt(n / (n - 2)))


def expected_fre(fle_mm: float, n: int) -> float:
    """RMS FRE expected for FLE ``fle_mm`` and ``n`` fiducials: ``FLE · √(1 − 2/N)`` (Fitzpatrick et al. 1998)."""
    return float(fle_mm) * float(np.sqrt(1 - 2 / n))


@dataclass(frozen=True)
class PrincipalAxes:
    """Principal frame of a fiducial configuration (model frame)."""

    centroid: Array  # (3,)
    axes: Array  # (3, 3): column k is axis k, by decreasing spread along it
    spread: Array  # (3,) eigenvalues of the scatter Σ x xᵀ / N (mm²), decreasing
    f2: Array  # (3,) mean squared distance of the fiducials from each axis: f_k² (mm²)


def principal_axes(X: ArrayLike) -> PrincipalAxes:
    """Principal axes of fiducials ``X`` (N, 3) and their RMS distances from each axis."""
    X = np.asarray(X, dtype=float)
    c = X.mean(axis=0)
    Xc = X - c
    lam, V = np.linalg.eigh(Xc.T @ Xc / len(X))
    lam, V = lam[::-1], V[:, ::-1]
    f2 = lam.sum() - lam  # mean over i of |x_i|² − (x_i·v_k)²
    return PrincipalAxes(c, V, lam, f2)


def tre_growth(X: ArrayLike, targets: ArrayLike) -> Array:
    """``1 + ⅓ Σ_k d_k²/f_k²`` of eq. (46) for targets (M, 3) in the frame of ``X`` (N, 3): the
    factor by which ⟨TRE²⟩ exceeds its value FLE²/N at the fiducials' centroid, (M,)."""
    pa = principal_axes(X)
    r = (np.atleast_2d(np.asarray(targets, dtype=float)) - pa.centroid) @ pa.axes  # principal coordinates
    d2 = np.sum(r**2, axis=1, keepdims=True) - r**2  # squared distance from each axis, (M, 3)
    return 1 + np.sum(d2 / pa.f2, axis=1) / 3


def fitzpatrick_tre(X: ArrayLike, targets: ArrayLike, fle_mm: float) -> Array:
    """Predicted RMS TRE (mm) at targets (M, 3), model frame, for fiducials ``X`` (N, 3) and an
    isotropic FLE ``fle_mm`` (3-D RMS): ``√(FLE²/N · (1 + ⅓ Σ_k d_k²/f_k²))``, eq. (46). (M,)"""
    n = len(np.asarray(X))
    return np.sqrt(float(fle_mm) ** 2 / n * tre_growth(X, targets))


def target_covariance(T: ArrayLike, pose_covariance: ArrayLike, targets: ArrayLike) -> Array:
    """First-order covariance (M, 3, 3) (mm², camera frame) of targets (M, 3) given in the model
    frame, mapped by ``T`` (4, 4) whose left perturbation has covariance (6, 6): ``A C Aᵀ``."""
    A = point_jacobian(transform_points(T, np.atleast_2d(np.asarray(targets, dtype=float))))
    return A @ np.asarray(pose_covariance, dtype=float) @ np.swapaxes(A, -1, -2)


def rms_from_covariance(C: ArrayLike) -> Array:
    """RMS length ``√tr C`` of a zero-mean error with covariance ``C`` (..., 3, 3)."""
    return np.sqrt(np.trace(np.asarray(C, dtype=float), axis1=-2, axis2=-1))
