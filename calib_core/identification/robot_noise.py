"""The robot's own pose error as a noise term of ``points-ml`` (contract §8: flange poses).

A robot reports its flange pose to a fraction of a millimetre; a stereo camera measures the board's
corners to ~0.1 mm. Where the robot's error dominates, the camera-only noise model of
:mod:`.points_ml` is wrong twice: it weights poses by the camera's precision alone, and it treats
the corners of one pose as independent when one flange error moves them all together, so its
``std`` is too small. This module adds that error as a per-pose random effect.

Model (frames as in :mod:`.points_ml`): the flange is truly at ``G_i · exp(η_i^)``, with ``G_i``
what the robot reports and ``η_i = (v, w)`` in the flange frame,
``η_i ~ N(0, D)``, ``D = diag(σ_t² I₃, σ_r² I₃)``: an isotropic translation error of the flange
origin (σ_t per axis, mm) and a rotation error about it (σ_r per axis, rad). Every corner of pose i

    y_k = T_a · G_i · exp(η_i^) · T_b · u_k + e_k,      e_k ~ N(0, Σ_k) (the camera, as in points-ml)

so, to first order in η, the corners of pose i share the term ``B_i η_i`` with
``∂ŷ_k/∂η = R_{camera←flange} [I, −hat(T_b u_k)]``: the covariance of pose i's corners is
``Σ_i + B_i D B_iᵀ``, correlated within the pose, independent across poses.

Estimation, by the structure of that covariance: a rigid motion of one pose's corners is all
that ``η_i``, ``T_a`` and ``T_b`` can do to them, so each pose's whitened residual splits into its
projection on the pose's six rigid motions — ``ρ_i`` (6,), the flange pose error the camera
sees, with the camera's covariance ``C_i = N_i⁻¹``, ``N_i = B_iᵀ Σ⁻¹ B_i`` — and the rest, which
is camera noise alone (the chessboard fits' residuals, which estimate ``Σ`` as before). The
likelihood of ``T_a``, ``T_b`` is then, per pose, ``(ρ_i + M_i δθ)ᵀ (C_i + D)⁻¹ (ρ_i + M_i δθ)``
with ``M_i = [Ad(T_a G_i)⁻¹, I]`` (how δ_a, δ_b move the flange frame): generalised least squares
with a per-pose weight ``(C_i + D)⁻¹`` (:func:`fit_with_robot_noise`, Levenberg–Marquardt on
SE(3)); with ``D = 0`` it is exactly the camera-only ``points-ml``. ``σ_t²``, ``σ_r²`` are
estimated by REML on the ``ρ_i`` (:func:`reml_robot_noise`, Fisher scoring, the 12 parameters'
degrees of freedom accounted for), alternating with the fit until the σ's settle.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import gammaincinv

from .. import se3
from ..errors import ConvergenceError
from ..numbers import finite_or_none
from ..se3 import Array
from .points_ml import FitResult, Noise, _predict, whitening_matrices
from .problem import IterationLog, Problem

ROBOT_NOISE_MODES = ("auto", "on", "off")
"""``auto``: the term for flange poses (contract §8), not for joint poses; ``on``: for both;
``off``: the camera-only model."""
PLAUSIBLE_TRANSLATION_MM = 10.0
PLAUSIBLE_ROTATION_RAD = 0.035
"""Robot noise above these (σ per axis: 10 mm, 2°) is no robot's repeatability: it is a wrong
solution (a local minimum) or wrong poses (units, frames, a flange pose of another board)."""
MAX_OUTER = 30
"""At most this many alternations of the fit and the σ's (they settle in 3–6)."""
OUTLIER_FLOOR = 4.0


@dataclass
class RobotNoiseEstimate:
    """σ_t (mm) and σ_r (rad) of the reported flange poses, with their REML standard errors."""

    translation_mm: float
    rotation_rad: float
    translation_se_mm: float = float("nan")
    rotation_se_rad: float = float("nan")

    @property
    def D(self) -> Array:
        """``diag(σ_t² I₃, σ_r² I₃)`` (6, 6), flange frame, ``(v, w)`` order."""
        return flange_covariance((self.translation_mm**2, self.rotation_rad**2))


@dataclass
class RobotNoiseFit:
    """A ``points-ml`` fit with the robot-noise term."""

    fit: FitResult  # T_a, T_b, normal_matrix = Σ Mᵀ (C + D)⁻¹ M, the camera noise, the history
    robot: RobotNoiseEstimate
    outer_iterations: int
    corner_variance_mm2: dict  # mean expected corner variance: {"robot": ..., "camera": ...}
    terms: _PoseTerms  # the per-pose quantities at the solution
    phi: Array  # (2,) (σ_t², σ_r²)
    pose_dof: Array  # (P,) 3 × corners per pose
    pose_rms_mm: Array  # (P,) each pose's corner residual RMS, camera frame
    history: list[dict] = field(default_factory=list)

    def noise_json(self) -> dict:
        """The result's ``noise`` (camera and robot, and the residual's shares)."""
        cam = self.fit.noise
        var = self.corner_variance_mm2
        total = var["robot"] + var["camera"]
        out = {"model": "ray+robot", "source": cam.source}
        if cam.source != "covariances":
            out |= {
                "lateral_mm": cam.lateral_mm,
                "depth_mm": cam.depth_mm,
                "camera_lateral_mm": cam.lateral_mm,
                "camera_depth_mm": cam.depth_mm,
            }
        return out | {
            "robot_model": "flange-pose",
            "robot_source": "estimated",
            "robot_translation_mm": self.robot.translation_mm,
            "robot_rotation_rad": self.robot.rotation_rad,
            "robot_translation_se_mm": finite_or_none(self.robot.translation_se_mm),
            "robot_rotation_se_rad": finite_or_none(self.robot.rotation_se_rad),
            "corner_rms_mm": {"robot": float(np.sqrt(var["robot"])), "camera": float(np.sqrt(var["camera"]))},
            "residual_share": {
                "robot": float(var["robot"] / total) if total > 0 else 0.0,
                "camera": float(var["camera"] / total) if total > 0 else 1.0,
            },
            "outer_iterations": self.outer_iterations,
        }

    def check_plausible(self) -> None:
        """Refuse a solution that needs the robot to be implausibly wrong (see the limits)."""
        r = self.robot
        if r.translation_mm > PLAUSIBLE_TRANSLATION_MM or r.rotation_rad > PLAUSIBLE_ROTATION_RAD:
            raise ConvergenceError(
                "the solution does not explain the measurements: it needs the robot's reported flange "
                f"poses to be off by σ {r.translation_mm:.3g} mm and {np.rad2deg(r.rotation_rad):.3g}° per "
                "axis, which no robot is; check that T_base_flange is in mm and is the flange in the robot's "
                "base frame, and that the board is fixed to the flange (or try --init best)"
            )

    def outlier_poses(self) -> list[dict]:
        """Poses far outside the full model, flagged, never dropped; two tests at the 1 − 1e-4 level.

        - ``corners``: the part of the pose's whitened residual no rigid motion explains (camera
          noise only, ≈ χ²_{3n−6}) relative to the median pose's, as points-ml flags (and ≥ 4×);
        - ``flange``: its flange error's ``d² = ρᵀ(C + D)⁻¹ρ`` (≈ χ²₆), with ``D`` estimated again
          without the poses flagged so far (a few rounds), so that one wrong flange pose, which
          inflates the estimated robot noise, does not hide itself behind it.
        """
        t, P = self.terms, len(self.terms.rho)
        dof = np.maximum(self.pose_dof - 6, 1)
        per = t.within / dof
        ref = np.median(per)
        corners = np.zeros(P, bool)
        if ref > 0:
            corners = per / ref > np.maximum(2 * gammaincinv(dof / 2, 1 - 1e-4) / dof, OUTLIER_FLOOR)
        limit6 = 2 * gammaincinv(3.0, 1 - 1e-4)  # χ²₆ quantile
        phi, keep = self.phi, ~corners
        for _ in range(5):
            d2 = _mahalanobis(t.rho, t.C, phi)
            new_keep = ~corners & (d2 <= limit6)
            if np.array_equal(new_keep, keep) or new_keep.sum() < max(3, P // 2):
                break
            keep = new_keep
            phi = reml_robot_noise(t.rho[keep], t.C[keep], t.M[keep], phi)[0]
        flange = ~corners & (d2 > limit6)
        d2_ref = max(float(np.median(d2)), 1e-300)
        err = np.sqrt(np.sum(t.rho[:, :3] ** 2, axis=1))
        return [
            {
                "pose": int(i),
                "rms_mm": float(self.pose_rms_mm[i]),
                "ratio_to_median": float(per[i] / ref if corners[i] else d2[i] / d2_ref),
                "test": "corners" if corners[i] else "flange",
                "flange_error_mm": float(err[i]),
            }
            for i in np.flatnonzero(corners | flange)
        ]


def _mahalanobis(rho: Array, C: Array, phi: Array) -> Array:
    """``ρᵢᵀ (Cᵢ + D(φ))⁻¹ ρᵢ`` per pose, (P,)."""
    D = flange_covariance(phi)
    return np.einsum("pi,pi->p", rho, np.linalg.solve(C + D, rho[:, :, None])[:, :, 0])


@dataclass
class _PoseTerms:
    """Per-pose quantities of the linearised model at one ``(T_a, T_b)``."""

    cost: float
    rho: Array  # (P, 6) projection coefficients of the whitened residual on the pose's rigid motions
    C: Array  # (P, 6, 6) camera covariance of ρ (flange frame)
    M: Array  # (P, 6, 12) ∂(flange error)/∂(δ_a, δ_b)
    within: Array  # (P,) |r⊥|²: the part of the whitened residual no rigid motion explains
    H: Array  # (12, 12) Σ Mᵀ Q M
    g: Array  # (12,) Σ Mᵀ Q ρ
    Q: Array  # (P, 6, 6) (C + D)⁻¹


def _pose_terms(prob: Problem, W: Array, T_a: Array, T_b: Array, D: Array) -> _PoseTerms:
    y_hat, T_af = _predict(prob, T_a, T_b)
    r = (W @ (prob.y - y_hat)[:, :, None])[:, :, 0]  # (K, 3) whitened
    z = prob.u @ T_b[:3, :3].T + T_b[:3, 3]  # corners in the flange frame
    WR = W @ T_af[prob.pose_of, :3, :3]  # (K, 3, 3)
    B = np.empty((len(r), 3, 6))  # ∂r/∂η = −W R [I, −hat(z)]
    B[:, :, :3] = -WR
    B[:, :, 3:] = WR @ se3.hat(z)
    P = prob.n_poses
    Bp = prob.per_pose(B).reshape(P, -1, 6)
    rp = prob.per_pose(r).reshape(P, -1)
    BpT = np.swapaxes(Bp, 1, 2)
    N = BpT @ Bp  # (P, 6, 6)
    b = (BpT @ rp[:, :, None])[:, :, 0]
    rho = np.linalg.solve(N, b[:, :, None])[:, :, 0]
    C = np.linalg.inv(N)
    Q = np.linalg.inv(C + D)
    within = np.sum(rp**2, axis=1) - np.einsum("pi,pi->p", b, rho)
    M = np.zeros((P, 6, 12))
    M[:, :, :6] = se3.adjoint(se3.inverse(T_af))
    M[:, :, 6:] = np.eye(6)
    MT = np.swapaxes(M, 1, 2)
    QM = Q @ M
    H = (MT @ QM).sum(axis=0)
    g = (MT @ (Q @ rho[:, :, None]))[:, :, 0].sum(axis=0)
    cost = 0.5 * float(np.sum(within) + np.einsum("pi,pij,pj->", rho, Q, rho))
    return _PoseTerms(cost, rho, C, M, within, H, g, Q)


def _levenberg_marquardt(
    prob: Problem,
    W: Array,
    T_a: Array,
    T_b: Array,
    D: Array,
    log: IterationLog,
    start: int,
    *,
    max_iterations: int = 50,
) -> tuple[Array, Array, _PoseTerms, int, bool]:
    """Minimise Σ ½(|r⊥|² + ρᵀ(C + D)⁻¹ρ) over (T_a, T_b) at fixed ``D``, as points-ml's LM does."""
    lam = 1e-4
    terms = _pose_terms(prob, W, T_a, T_b, D)
    it, converged = 0, False
    for it in range(1, max_iterations + 1):
        H, g = terms.H, terms.g
        Dg = np.diag(np.diag(H))
        gauss_newton = np.linalg.lstsq(H, -g, rcond=None)[0]
        if float(gauss_newton @ H @ gauss_newton) < 1e-8:  # (1e-4 σ)²: far below what the data resolve
            converged = True
            break
        while True:
            delta = -np.linalg.solve(H + lam * Dg, g)
            Ta_new, Tb_new = se3.exp_se3(delta[:6]) @ T_a, se3.exp_se3(delta[6:]) @ T_b
            new = _pose_terms(prob, W, Ta_new, Tb_new, D)
            if new.cost <= terms.cost or lam > 1e12:
                break
            lam *= 10
        if new.cost > terms.cost:
            converged = True
            break
        T_a, T_b, terms = Ta_new, Tb_new, new
        log.record(start + it, terms.cost, lam)
        lam = max(lam / 10, 1e-12)
    return T_a, T_b, terms, it, converged


_SELECT = (np.diag([1.0, 1, 1, 0, 0, 0]), np.diag([0.0, 0, 0, 1, 1, 1]))


def flange_covariance(phi: Array) -> Array:
    """``D = diag(σ_t² I₃, σ_r² I₃)`` (6, 6) of ``phi = (σ_t², σ_r²)``: flange frame, ``(v, w)`` order."""
    return phi[0] * _SELECT[0] + phi[1] * _SELECT[1]


def reml_robot_noise(rho: Array, C: Array, M: Array, phi: Array, *, iterations: int = 20) -> tuple[Array, Array]:
    """REML estimate of ``φ = (σ_t², σ_r²)`` from per-pose flange errors by Fisher scoring.

    ``ρ_i = M_i δθ + ν_i``, ``ν_i ~ N(0, C_i + D(φ))`` with δθ (12) the fitted parameters'
    error: REML integrates it out, so the σ's are not biased low by the 12 degrees of freedom
    the fit absorbs. ``rho`` (P, 6), ``C`` (P, 6, 6), ``M`` (P, 6, 12); ``phi`` the start. Returns
    ``φ`` (clamped at 0) and its covariance (2, 2) from the inverse REML information.
    """
    phi = np.maximum(np.asarray(phi, float), 0.0)
    info = np.eye(2)
    for _ in range(iterations):
        D = flange_covariance(phi)
        A = np.linalg.inv(C + D)  # (P, 6, 6)
        L = A @ M  # (P, 6, 12)
        F = (np.swapaxes(M, 1, 2) @ L).sum(axis=0)
        Finv = _inverse(F)
        h = Finv @ np.einsum("pia,pi->a", L, rho)
        Prho = (A @ rho[:, :, None])[:, :, 0] - L @ h  # (P, 6): P ρ
        score, trPE, AE, LEL = np.zeros(2), np.zeros(2), [], []
        for c, E in enumerate(_SELECT):
            AE.append(A @ E)
            LEL.append(np.einsum("pia,ij,pjb->ab", L, E, L, optimize=True))
            trPE[c] = np.trace(AE[c], axis1=1, axis2=2).sum() - np.trace(Finv @ LEL[c])
            score[c] = -0.5 * trPE[c] + 0.5 * np.einsum("pi,ij,pj->", Prho, E, Prho)
        for c in range(2):
            for d in range(c, 2):
                t1 = np.einsum("pij,pji->", AE[c], AE[d])
                cross = np.einsum("pia,ij,pjk,kl,plb->ab", L, _SELECT[d], A, _SELECT[c], L, optimize=True)
                t2 = np.trace(Finv @ cross) + np.trace(Finv @ cross.T)
                t3 = np.trace(Finv @ LEL[c] @ Finv @ LEL[d])
                info[c, d] = info[d, c] = 0.5 * (t1 - t2 + t3)
        step = _inverse(info) @ score
        new = np.maximum(phi + step, 0.0)
        done = np.all(np.abs(new - phi) <= 1e-6 * np.maximum(new, 1e-300) + 1e-30)
        phi = new
        if done:
            break
    cov = _inverse(info)
    return phi, cov


def _inverse(A: Array) -> Array:
    """Inverse of a symmetric positive (semi-)definite matrix whose entries span many orders of
    magnitude (mm² against rad²): equilibrated first, pseudo-inverse if singular."""
    d = np.sqrt(np.clip(np.diag(A), 1e-300, None))
    return np.linalg.pinv(A / np.outer(d, d), rcond=1e-12, hermitian=True) / np.outer(d, d)


def _moment_start(rho: Array, C: Array) -> Array:
    """``(σ_t², σ_r²)`` by moments: the flange errors' mean square less the camera's share."""
    P = len(rho)
    f = P / max(P - 2, 1)  # the 12 fitted parameters take 12 of the 6P degrees of freedom
    t = np.mean(np.sum(rho[:, :3] ** 2, 1) - np.trace(C[:, :3, :3], axis1=1, axis2=2)) / 3 * f
    w = np.mean(np.sum(rho[:, 3:] ** 2, 1) - np.trace(C[:, 3:, 3:], axis1=1, axis2=2)) / 3 * f
    return np.maximum([t, w], 0.0)


def _corner_variances(prob: Problem, T_b: Array, noise: Noise, robot: RobotNoiseEstimate) -> dict:
    """Mean expected squared corner error (mm²) from each source, before any fit: the camera's
    ``tr Σ_k`` and the robot's ``tr(B D Bᵀ) = 3σ_t² + 2|z_k|²σ_r²`` (z_k the corner in the flange frame)."""
    z = prob.u @ T_b[:3, :3].T + T_b[:3, 3]
    real = ~prob.virtual
    robot_var = 3 * robot.translation_mm**2 + 2 * np.mean(np.sum(z[real] ** 2, axis=1)) * robot.rotation_rad**2
    if noise.covariance is not None:
        cam = float(np.mean(np.trace(noise.covariance[real], axis1=1, axis2=2)))
    else:
        cam = 2 * noise.lateral_mm**2 + noise.depth_mm**2
    return {"robot": float(robot_var), "camera": float(cam)}


def fit_with_robot_noise(prob: Problem, camera_fit: FitResult, *, on_iteration=None) -> RobotNoiseFit:
    """``points-ml`` with the robot-noise term, from a camera-only fit (its ``T_a``, ``T_b`` and
    camera noise): alternate the GLS fit at fixed σ_t, σ_r and their REML update until they settle."""
    W = whitening_matrices(prob.y, camera_fit.noise)
    T_a, T_b = camera_fit.T_a, camera_fit.T_b
    log = IterationLog(on_iteration)
    terms = _pose_terms(prob, W, T_a, T_b, np.zeros((6, 6)))
    log.record(0, terms.cost, 0.0)
    phi = _moment_start(terms.rho, terms.C)
    cov_phi = np.full((2, 2), np.nan)
    total_it, converged, outer = 0, True, 0
    for outer in range(1, MAX_OUTER + 1):
        D = flange_covariance(phi)
        T_a, T_b, terms, it, converged = _levenberg_marquardt(prob, W, T_a, T_b, D, log, total_it)
        total_it += it
        new, cov_phi = reml_robot_noise(terms.rho, terms.C, terms.M, phi)
        settled = np.all(np.abs(np.sqrt(new) - np.sqrt(phi)) <= 1e-3 * np.sqrt(np.maximum(new, phi)) + 1e-12)
        phi = new
        if settled:
            break
    D = flange_covariance(phi)
    terms = _pose_terms(prob, W, T_a, T_b, D)
    sigma = np.sqrt(phi)
    se = np.sqrt(np.clip(np.diag(cov_phi), 0, None)) / np.maximum(2 * sigma, 1e-300)
    se = np.where(sigma > 0, se, np.nan)
    robot = RobotNoiseEstimate(float(sigma[0]), float(sigma[1]), float(se[0]), float(se[1]))
    res2 = np.sum((prob.y - _predict(prob, T_a, T_b)[0]) ** 2, axis=1)
    pose_rms = np.sqrt(np.bincount(prob.pose_of, res2, prob.n_poses) / np.maximum(prob.points_per_pose, 1))
    fit = FitResult(T_a, T_b, total_it, converged, terms.cost, terms.H, np.zeros((0, 3)), camera_fit.noise, log.steps)
    return RobotNoiseFit(
        fit=fit,
        robot=robot,
        outer_iterations=outer,
        corner_variance_mm2=_corner_variances(prob, T_b, camera_fit.noise, robot),
        terms=terms,
        phi=phi,
        pose_dof=3.0 * prob.points_per_pose,
        pose_rms_mm=pose_rms,
        history=log.steps,
    )
