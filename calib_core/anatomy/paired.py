"""Paired-point rigid registration of the patient's anatomy (model/CT frame → camera frame).

``T = T_camera_model`` maps model points ``X`` (N, 3) onto measured points ``Y`` (N, 3), paired by
index: ``Y ≈ T X``. Two estimators:

- :func:`register_paired`: least squares ``min Σ |T x_i − y_i|²`` (Arun, Huang & Blostein 1987;
  Umeyama 1991), through :func:`calib_core.registration.umeyama`, whose SVD carries the
  ``det`` correction: it never returns a reflection (the reflection guard). When the
  unconstrained SVD optimum *is* a reflection and fits much better than the best rotation, the
  measured set is probably the model's mirror image (left/right swapped, a mirrored CT);
  :func:`mirror_check` says so.
- :func:`register_weighted`: the maximum-likelihood estimate under anisotropic, point-specific
  Gaussian localisation error ``y_i = T x_i + e_i``, ``e_i ~ N(0, Σ_i)`` (the stereo camera's own
  covariance, several times larger along the line of sight): ``min Σ r_iᵀ Σ_i⁻¹ r_i``, by
  Gauss–Newton on SE(3) from the unweighted solution (the generalised total least squares of
  Matei & Meer 1999 with error-free model points). Its normal matrix ``H = Σ A_iᵀ Σ_i⁻¹ A_i``
  is the Fisher information of the pose, so ``H⁻¹`` is its first-order covariance.

Perturbations are on the left, in the camera frame: ``T_true = exp(ε^) T``, ``ε = (v, w)`` (mm,
rad), so a camera point ``p`` moves by ``A(p) ε`` with ``A(p) = [I, −[p]×]`` (3, 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .. import se3
from ..errors import ConvergenceError
from ..registration import umeyama
from ..se3 import Array


def point_jacobian(p: ArrayLike) -> Array:
    """``A(p) = ∂(exp(ε^) p)/∂ε = [I, −[p]×]`` at ε = 0. ``(..., 3) -> (..., 3, 6)``."""
    p = np.asarray(p, dtype=float)
    A = np.zeros(p.shape[:-1] + (3, 6))
    A[..., :, :3] = np.eye(3)
    A[..., :, 3:] = -se3.hat(p)
    return A


def transform_points(T: ArrayLike, X: ArrayLike) -> Array:
    """``T X`` for points (..., N, 3) and transforms (..., 4, 4)."""
    T = np.asarray(T, dtype=float)
    return np.einsum("...ij,...nj->...ni", T[..., :3, :3], X) + T[..., None, :3, 3]


def residuals(T: ArrayLike, X: ArrayLike, Y: ArrayLike) -> Array:
    """Per-fiducial residual lengths ``|T x_i − y_i|`` (mm), (..., N)."""
    return np.linalg.norm(transform_points(T, X) - np.asarray(Y, dtype=float), axis=-1)


def fre(T: ArrayLike, X: ArrayLike, Y: ArrayLike) -> Array:
    """Fiducial registration error: RMS of the residual lengths (mm), (...)."""
    return np.sqrt(np.mean(residuals(T, X, Y) ** 2, axis=-1))


def register_paired(X: ArrayLike, Y: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """``T_camera_model`` (..., 4, 4) minimising ``Σ w_i |T x_i − y_i|²``; never a reflection.

    ``X`` (N, 3) model points, ``Y`` (..., N, 3) measured points (a batch of trials at once),
    ``weights`` (N,) optional scalar weights (``1/σ_i²`` for isotropic point-specific noise).
    """
    return umeyama(X, Y, weights)


@dataclass(frozen=True)
class MirrorCheck:
    """Best proper (rotation) and improper (reflection) fits of a paired set."""

    fre_rotation_mm: float
    fre_reflection_mm: float

    @property
    def mirrored(self) -> bool:
        """The reflection fits clearly better: the measured set looks like the model's mirror image.
        "Clearly": its FRE is below half the rotation's (a planar set fits both equally)."""
        return self.fre_reflection_mm < 0.5 * self.fre_rotation_mm


def mirror_check(X: ArrayLike, Y: ArrayLike) -> MirrorCheck:
    """FRE of the best rotation and of the best reflection mapping ``X`` (N, 3) onto ``Y`` (N, 3)."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    T = umeyama(X, Y)
    F = np.diag([1.0, 1.0, -1.0])
    T_mirror = umeyama(X @ F, Y)  # the best rotation of the mirrored model = the best reflection
    return MirrorCheck(float(fre(T, X, Y)), float(fre(T_mirror, X @ F, Y)))


@dataclass(frozen=True)
class WeightedFit:
    """Outcome of :func:`register_weighted` (leading batch shape ``...`` as the input)."""

    T: Array  # (..., 4, 4) T_camera_model
    information: Array  # (..., 6, 6) H = Σ A_iᵀ Σ_i⁻¹ A_i at the solution, mm⁻² / rad⁻² (camera frame)
    chi2: Array  # (...) Σ r_iᵀ Σ_i⁻¹ r_i at the solution: ~ χ²(3N − 6) when the covariances are right
    iterations: int

    @property
    def covariance(self) -> Array:
        """First-order covariance of the left perturbation ``ε = (v, w)`` of ``T``: ``H⁻¹`` (..., 6, 6)."""
        return np.linalg.inv(self.information)


def register_weighted(
    X: ArrayLike,
    Y: ArrayLike,
    covariances: ArrayLike,
    *,
    initial: ArrayLike | None = None,
    max_iterations: int = 20,
    tolerance: float = 1e-12,
) -> WeightedFit:
    """Maximum-likelihood ``T_camera_model`` under anisotropic per-point noise (Gauss–Newton on SE(3)).

    ``X`` (N, 3) model points (error-free), ``Y`` (..., N, 3) measured points, ``covariances``
    (..., N, 3, 3) their camera-frame covariances (mm²). Minimises ``Σ r_iᵀ Σ_i⁻¹ r_i``,
    ``r_i = y_i − T x_i``; each step solves ``H ε = Σ A_iᵀ Σ_i⁻¹ r_i`` (whitened residuals) and
    sets ``T ← exp(ε^) T``. Starts from ``initial`` or the unweighted fit, which is within the
    noise of the optimum, so a few steps converge quadratically. Raises :class:`ConvergenceError`
    if the step has not fallen below ``tolerance`` (relative to the set's size) after
    ``max_iterations``.
    """
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    S = np.broadcast_to(np.asarray(covariances, dtype=float), Y.shape + (3,))
    W = np.linalg.inv(S)
    T = umeyama(X, Y) if initial is None else np.broadcast_to(np.asarray(initial, float), Y.shape[:-2] + (4, 4))
    scale = max(float(np.sqrt(np.mean(np.sum((X - X.mean(axis=0)) ** 2, axis=1)))), 1.0)
    for it in range(1, max_iterations + 1):
        P = transform_points(T, X)
        A = point_jacobian(P)  # (..., N, 3, 6)
        WA = W @ A
        H = np.einsum("...nki,...nkj->...ij", A, WA)
        g = np.einsum("...nki,...nk->...i", WA, Y - P)
        eps = np.linalg.solve(H, g[..., None])[..., 0]
        T = se3.exp_se3(eps) @ T
        step = np.max(np.abs(eps[..., :3]), initial=0.0) + scale * np.max(np.abs(eps[..., 3:]), initial=0.0)
        if step < tolerance * scale:
            break
    else:
        raise ConvergenceError(f"the weighted registration did not converge in {max_iterations} Gauss–Newton steps")
    P = transform_points(T, X)
    A = point_jacobian(P)
    WA = W @ A
    H = np.einsum("...nki,...nkj->...ij", A, WA)
    r = Y - P
    chi2 = np.einsum("...nk,...nkl,...nl->...", r, W, r)
    return WeightedFit(T=T, information=H, chi2=chi2, iterations=it)


def unweighted_pose_covariance(T: ArrayLike, X: ArrayLike, covariances: ArrayLike) -> Array:
    """First-order covariance (6, 6) of the *unweighted* fit's left perturbation when the measured
    points have covariances (N, 3, 3): the sandwich ``H₀⁻¹ (Σ A_iᵀ Σ_i A_i) H₀⁻¹``,
    ``H₀ = Σ A_iᵀ A_i``. With ``Σ_i = σ² I`` it is ``σ² H₀⁻¹`` (Fitzpatrick's eq. 46 again)."""
    A = point_jacobian(transform_points(T, X))
    H0 = np.einsum("nki,nkj->ij", A, A)
    M = np.einsum("nki,nkl,nlj->ij", A, np.asarray(covariances, float), A)
    H0i = np.linalg.inv(H0)
    return H0i @ M @ H0i


def common_error_pose_covariance(
    T: ArrayLike, X: ArrayLike, rotations: ArrayLike, offset_covariance: ArrayLike, covariances: ArrayLike | None = None
) -> Array:
    """Pose covariance (6, 6) added by an error every measured point shares: ``y_i += R_i δ`` with
    one ``δ ~ N(0, Σ_δ)`` for the whole set, such as a tracked pointer's tip-offset error from its
    pivot calibration (``R_i`` the pointer's orientation when it touched point ``i``).

    Unlike the per-point noise it does not average out over the fiducials: with similar ``R_i`` it
    is nearly a common translation, which moves the whole registration. The fit's perturbation is
    ``ε = H⁻¹ Σ A_iᵀ W_i (e_i + R_i δ)``, so the term is ``H⁻¹ G Σ_δ Gᵀ H⁻¹`` with
    ``G = Σ A_iᵀ W_i R_i`` (6, 3); ``W_i = Σ_i⁻¹`` for the weighted fit (``covariances`` (N, 3, 3)),
    ``I`` for the unweighted one. ``X`` (N, 3) model points, ``rotations`` (N, 3, 3), mm.
    """
    A = point_jacobian(transform_points(T, X))  # (N, 3, 6)
    R = np.asarray(rotations, dtype=float)
    WA = A if covariances is None else np.linalg.inv(np.asarray(covariances, dtype=float)) @ A
    H = np.einsum("nki,nkj->ij", A, WA)
    G = np.einsum("nki,nkj->ij", WA, R)  # Σ A_iᵀ W_i R_i (W symmetric)
    Hi = np.linalg.inv(H)
    return Hi @ G @ np.asarray(offset_covariance, dtype=float) @ G.T @ Hi
