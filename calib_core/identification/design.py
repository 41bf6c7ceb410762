"""Choosing the next calibration pose: D-optimal experiment design over reachable candidates.

Each pose contributes Fisher information ``Jᵢᵀ Σᵢ⁻¹ Jᵢ`` about the 12 parameters (left
perturbations ``δ_a``, ``δ_b`` of ``T_a``, ``T_b``), ``Jᵢ`` the (3N × 12) Jacobian of its
chessboard points in the camera frame, ``Σᵢ`` their ray covariance (σ_lateral across, σ_depth
along the line of sight, as :func:`calib_core.simulate.ray_covariance`). The next pose is the
candidate that most increases ``log det`` of the total information (D-optimality: it shrinks the
volume of the confidence ellipsoid the most). The "observability" shown while capturing is the
condition number of the equilibrated information, as :func:`calib_core.identification.calibrate`
reports it for the Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import se3
from ..robot import HybridRobot
from ..se3 import Array
from ..simulate import ray_covariance


def point_jacobians(robot: HybridRobot, q_serial: Array, q_parallel: Array, T_a: Array, T_b: Array) -> Array:
    """∂(pattern points in the camera frame)/∂(δ_a, δ_b), (P, 3N, 12), analytic.

    ``q_serial`` (P, n), ``q_parallel`` (P, 3). Left perturbations ``T_a ← exp(δ_a^) T_a``,
    ``T_b ← exp(δ_b^) T_b``, twist order (v, w). A corner ``y = T_a G T_b z`` (``z`` the corner
    in the parallel base frame, ``G = F_serial(q)``) moves by ``v_a + w_a × y`` under ``δ_a`` and
    by ``R_aG (v_b + w_b × T_b z)`` under ``δ_b``. (Central differences did the same with 24
    forward evaluations: ~60 % of a capture plan's time over 400 candidates.)
    """
    q_serial, q_parallel = np.atleast_2d(q_serial), np.atleast_2d(q_parallel)
    A = T_a @ robot.serial.forward_kinematics(q_serial)  # (P, 4, 4) T_camera_flange
    flange = robot.pattern_in_camera(T_b @ robot.parallel.forward_kinematics(q_parallel))  # (P, N, 3)
    return _jacobians(A, flange)


def _jacobians(T_camera_flange: Array, flange: Array) -> Array:
    """``point_jacobians`` from ``T_a G`` (P, 4, 4) and the corners in the flange frame (P, N, 3)."""
    A = T_camera_flange
    y = np.einsum("pij,pnj->pni", A[:, :3, :3], flange) + A[:, None, :3, 3]  # (P, N, 3) camera frame
    P, N = y.shape[:2]
    R = A[:, None, :3, :3]  # (P, 1, 3, 3)
    J = np.empty((P, N, 3, 12))
    J[..., 0:3] = np.eye(3)
    J[..., 3:6] = -se3.hat(y.reshape(-1, 3)).reshape(P, N, 3, 3)
    J[..., 6:9] = R
    J[..., 9:12] = -R @ se3.hat(flange.reshape(-1, 3)).reshape(P, N, 3, 3)
    return J.reshape(P, 3 * N, 12)


def pose_information(
    robot: HybridRobot,
    q_serial: Array,
    q_parallel: Array,
    T_a: Array,
    T_b: Array,
    *,
    lateral_mm: float = 0.1,
    depth_mm: float = 0.3,
) -> Array:
    """Fisher information (P, 12, 12) of each pose about (δ_a, δ_b), mm⁻² / rad⁻² units."""
    q_serial, q_parallel = np.atleast_2d(q_serial), np.atleast_2d(q_parallel)
    J = point_jacobians(robot, q_serial, q_parallel, T_a, T_b)
    pts = robot.pattern_in_camera(robot.forward(q_serial, q_parallel, T_a, T_b))  # (P, N, 3)
    return _information(J, pts, lateral_mm, depth_mm)


def flange_pose_information(
    pattern: Array, T_base_flange: Array, T_a: Array, T_b: Array, *, lateral_mm: float = 0.1, depth_mm: float = 0.3
) -> Array:
    """:func:`pose_information` for flange poses (contract §8), ``T_camera_platform = T_a G T_b``:
    ``pattern`` (N, 3) platform frame, ``T_base_flange`` (P, 4, 4); (P, 12, 12)."""
    G = np.asarray(T_base_flange, float).reshape(-1, 4, 4)

    A = T_a @ G  # (P, 4, 4) T_camera_flange
    flange = np.broadcast_to(pattern @ T_b[:3, :3].T + T_b[:3, 3], (len(G), *np.shape(pattern)))
    pts = np.einsum("pij,pnj->pni", A[:, :3, :3], flange) + A[:, None, :3, 3]
    return _information(_jacobians(A, flange), pts, lateral_mm, depth_mm)


def _information(J: Array, pts: Array, lateral_mm: float, depth_mm: float) -> Array:
    """Per-pose Fisher information (P, 12, 12) from point Jacobians (P, 3N, 12) at points (P, N, 3)."""
    # Whiten each point's rows with L⁻¹ (Σ = L Lᵀ); then I = Σₙ (L⁻¹J)ᵀ(L⁻¹J) as one batched
    # matmul. (A three-operand einsum did the same in one long call that held the GIL ~0.1 s.)
    L = np.linalg.cholesky(ray_covariance(pts, lateral_mm, depth_mm))  # (P, N, 3, 3)
    P, N = pts.shape[:2]
    Jw = np.linalg.solve(L, J.reshape(P, N, 3, 12)).reshape(P, 3 * N, 12)
    return np.swapaxes(Jw, 1, 2) @ Jw


def condition_number(information: Array) -> float:
    """Condition number of the equilibrated information's square root (∞ when singular)."""
    d = np.sqrt(np.clip(np.diag(information), 1e-300, None))
    A = information / np.outer(d, d)
    ev = np.linalg.eigvalsh(0.5 * (A + A.T))
    return float(np.sqrt(ev[-1] / ev[0])) if ev[0] > 1e-12 * ev[-1] else float("inf")


@dataclass(frozen=True)
class NextPose:
    index: int  # into the candidates
    gain: float  # increase of log det(information) it brings
    condition_before: float
    condition_after: float


def next_best_pose(info_now: Array, info_candidates: Array) -> NextPose:
    """The candidate (of ``info_candidates`` (C, 12, 12)) that maximises log det(info_now + Iᵢ).

    A tiny ridge (1e-9 of the mean diagonal) keeps log det finite before the parameters are
    determined (the first few poses).
    """
    base = np.asarray(info_now, float)
    scale = max(float(np.mean(np.diag(base))), float(np.mean(np.einsum("cii->c", info_candidates))) / 12, 1e-12)
    ridge = 1e-9 * scale * np.eye(12)
    _, logdet0 = np.linalg.slogdet(base + ridge)
    _, logdets = np.linalg.slogdet(base[None] + info_candidates + ridge[None])
    best = int(np.argmax(logdets))
    return NextPose(
        best, float(logdets[best] - logdet0), condition_number(base), condition_number(base + info_candidates[best])
    )
