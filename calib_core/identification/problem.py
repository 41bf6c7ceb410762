"""The identification problem as arrays: kinematics evaluated once, observations flattened.

Everything a solver needs is computed here once per data set — the serial forward kinematics
``G_i = F_serial(q_i)``, the triglide translations ``P_i``, the measured platform poses ``T_m,i``
(seed §4.2) and, for the point-based estimator, every chessboard corner as one row — so that the
solvers' inner loops are a handful of vectorised numpy calls whatever the number of poses.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .. import se3
from ..errors import IdentifiabilityError, InputError
from ..formats import MeasurementSet
from ..registration import rigid_cpd, umeyama
from ..se3 import Array


@dataclass
class IterationLog:
    """A Levenberg–Marquardt's accepted steps (the result's ``convergence``: iteration 0 is the
    start), each passed on to ``on_iteration`` as it is taken (the service streams them)."""

    on_iteration: Callable[[dict], None] | None = None
    steps: list[dict] = field(default_factory=list)

    def record(self, iteration: int, cost: float, damping: float) -> None:
        self.steps.append({"iteration": iteration, "cost": cost, "damping": damping})
        if self.on_iteration is not None:
            self.on_iteration(self.steps[-1])


@dataclass
class Problem:
    """Arrays of one identification problem (P poses, K point observations)."""

    G: Array  # (P, 4, 4) T_serialbase_flange
    P_platform: Array  # (P, 3) platform origin in the parallel base frame, mm
    T_measured: Array  # (P, 4, 4) T_camera_platform from the points (or given)
    pose_of: Array  # (K,) int, pose index of each observation
    u: Array  # (K, 3) observed corner in the parallel base frame (pattern point + P_i), mm
    y: Array  # (K, 3) measured corner in the camera frame, mm
    covariance: Array | None  # (K, 3, 3) mm², camera frame, when the file gives it
    points_per_pose: Array  # (P,) int
    unordered: Array  # (P,) bool: correspondences were found by CPD
    matched_fraction: Array  # (P,) fraction of measured points matched to the pattern
    virtual: Array  # (K,) bool: corners made from a given T_camera_platform, not measured
    _slots: Array | None = None
    _fit_residuals: Array | None = None

    @property
    def pose_slots(self) -> Array:
        """(P, n_max) observation indices pose by pose, padded with K (one past the last)."""
        if self._slots is None:
            n_max = int(self.points_per_pose.max())
            starts = np.concatenate([[0], np.cumsum(self.points_per_pose)[:-1]])
            j = np.arange(n_max)
            self._slots = np.where(j < self.points_per_pose[:, None], starts[:, None] + j, len(self.pose_of))
        return self._slots

    @property
    def fit_residuals(self) -> Array:
        """``y − T_m,i x`` (K, 3): corners against their own pose's rigid fit, camera frame, mm.

        Model-free: they show the camera's noise whatever the robot model's error (zero for the
        virtual corners of given poses).
        """
        if self._fit_residuals is None:
            x = self.u - self.P_platform[self.pose_of]  # corner in the platform frame
            T = self.T_measured
            if self.uniform:
                fitted = self.per_pose(x) @ np.swapaxes(T[:, :3, :3], 1, 2) + T[:, None, :3, 3]
                fitted = fitted.reshape(-1, 3)
            else:
                fitted = np.einsum("kij,kj->ki", T[self.pose_of, :3, :3], x) + T[self.pose_of, :3, 3]
            self._fit_residuals = self.y - fitted
        return self._fit_residuals

    @property
    def uniform(self) -> bool:
        """Every pose has the same number of observations (the usual case: all corners seen)."""
        return bool(np.all(self.points_per_pose == self.points_per_pose[0]))

    def per_pose(self, a: Array) -> Array:
        """Observation-wise ``a`` (K, ...) laid out pose by pose, (P, n_max, ...), zero-padded.

        A reshape (no copy) when :attr:`uniform`; otherwise a gather with zero rows as padding.
        """
        if self.uniform:
            return a.reshape(self.n_poses, -1, *a.shape[1:])
        padded = np.concatenate([a, np.zeros((1, *a.shape[1:]))])
        return padded[self.pose_slots]

    @property
    def n_poses(self) -> int:
        return len(self.G)

    @property
    def parallel_base_measured(self) -> Array:
        """``T_camera_parallelbase`` per pose, ``T_m,i F_parallel(p_i)⁻¹`` (P, 4, 4)."""
        return self.T_measured @ se3.translation(-self.P_platform)


def flange_and_platform(ms: MeasurementSet) -> tuple[Array, Array]:
    """``G_i`` (P, 4, 4) and the platform origins ``P_i`` (P, 3) of the poses.

    Joint poses: the serial arm's forward kinematics and the triglide's. Flange poses (contract
    §8): ``G_i = T_base_flange,i`` as the robot reports it, and no triglide (``P_i = 0``), so the
    model is ``T_a · T_base_flange · T_b``.
    """
    if ms.poses and ms.poses[0].is_flange_pose:
        G = np.stack([p.T_base_flange for p in ms.poses])
        return G, np.zeros((len(G), 3))
    q_s = np.stack([p.q_serial for p in ms.poses])
    q_p = np.stack([p.q_parallel for p in ms.poses])
    return ms.robot.serial.forward_kinematics(q_s), ms.robot.parallel.platform_position(q_p)


def build_problem(ms: MeasurementSet, *, prior: tuple[Array, Array] | None = None) -> Problem:
    """Evaluate kinematics, fit the measured platform poses and flatten the observations.

    Unordered poses (``"ordered": false``) are registered with rigid CPD started from the pose the
    robot model predicts with ``prior`` (or the file's nominal); the grid's half-turn symmetry makes
    them undeterminable without such a prediction, so at least one of those must exist.
    """
    robot = ms.robot
    G, P_platform = flange_and_platform(ms)
    X = robot.pattern
    n = len(ms.poses)

    guess = prior or ms.nominal
    if guess is None and any(p.points_camera is not None and not p.ordered for p in ms.poses):
        raise InputError(
            "unordered poses need a nominal T_a, T_b: the chessboard grid is symmetric under a half "
            "turn, so its pose cannot be told from unordered points alone"
        )

    if all(p.points_camera is not None and p.ordered and p.ids is None for p in ms.poses):
        return _build_ordered(ms, G, P_platform)

    T_measured = np.empty((n, 4, 4))
    pose_of, us, ys, covs, virtual = [], [], [], [], []
    counts = np.zeros(n, dtype=int)
    unordered = np.zeros(n, dtype=bool)
    matched = np.ones(n)
    ordered_idx = [i for i, p in enumerate(ms.poses) if p.points_camera is not None and p.ordered and p.ids is None]
    if ordered_idx:  # one batched Umeyama for all ordered poses
        Y = np.stack([ms.poses[i].points_camera for i in ordered_idx])
        T_measured[ordered_idx] = umeyama(X, Y)
    any_cov = any(p.points_covariance is not None for p in ms.poses)
    for i, pose in enumerate(ms.poses):
        if pose.points_camera is None:
            T_measured[i] = pose.T_camera_platform
            idx = np.arange(len(X))  # a measured pose stands for its virtual corners
            y = X @ pose.T_camera_platform[:3, :3].T + pose.T_camera_platform[:3, 3]
            cov = None
        elif pose.ids is not None:  # the corners seen of a partly hidden board (ChArUco, contract §7)
            idx, y, cov = pose.ids, pose.points_camera, pose.points_covariance
            T_measured[i] = umeyama(X[idx], y)
        elif pose.ordered:
            idx, y, cov = np.arange(len(X)), pose.points_camera, pose.points_covariance
        else:
            predicted = guess[0] @ G[i] @ guess[1] @ se3.translation(P_platform[i])
            res = rigid_cpd(X, pose.points_camera, initial=predicted)
            T_measured[i] = res.T
            keep = res.correspondence >= 0
            idx, y = res.correspondence[keep], pose.points_camera[keep]
            cov = None if pose.points_covariance is None else pose.points_covariance[keep]
            unordered[i] = True
            matched[i] = keep.mean()
        pose_of.append(np.full(len(idx), i))
        virtual.append(np.full(len(idx), pose.points_camera is None))
        us.append(X[idx] + P_platform[i])
        ys.append(y)
        counts[i] = len(idx)
        if any_cov:
            covs.append(cov if cov is not None else np.full((len(idx), 3, 3), np.nan))
    covariance = None
    if any_cov:
        covariance = np.concatenate(covs)
        if np.isnan(covariance).any():
            raise InputError("points_covariance is given for some poses but not all: give it for every pose or none")
    return Problem(
        G=G,
        P_platform=P_platform,
        T_measured=T_measured,
        pose_of=np.concatenate(pose_of),
        u=np.concatenate(us),
        y=np.concatenate(ys),
        covariance=covariance,
        points_per_pose=counts,
        unordered=unordered,
        matched_fraction=matched,
        virtual=np.concatenate(virtual),
    )


def _build_ordered(ms: MeasurementSet, G: Array, P_platform: Array) -> Problem:
    """The common case, every pose with all corners in pattern order: no per-pose loop."""
    X = ms.robot.pattern
    n, N = len(ms.poses), len(X)
    Y = np.stack([p.points_camera for p in ms.poses])  # (P, N, 3)
    covariance = None
    if any(p.points_covariance is not None for p in ms.poses):
        if any(p.points_covariance is None for p in ms.poses):
            raise InputError("points_covariance is given for some poses but not all: give it for every pose or none")
        covariance = np.concatenate([p.points_covariance for p in ms.poses])
    return Problem(
        G=G,
        P_platform=P_platform,
        T_measured=umeyama(X, Y),
        pose_of=np.repeat(np.arange(n), N),
        u=(X[None, :, :] + P_platform[:, None, :]).reshape(-1, 3),
        y=Y.reshape(-1, 3),
        covariance=covariance,
        points_per_pose=np.full(n, N),
        unordered=np.zeros(n, dtype=bool),
        matched_fraction=np.ones(n),
        virtual=np.zeros(n * N, dtype=bool),
    )


def check_motion(G: Array) -> None:
    """Refuse pose sets whose flange rotations cannot separate ``T_a`` from ``T_b``.

    ``T_a G_i T_b`` determines both only if the flange rotates, between poses, about at least two
    non-parallel axes (the AX = ZB condition): with no rotation the product ``T_a T_b`` is all the
    data shows; with rotations about one direction only, the rotation about that direction and the
    shift along it can move between ``T_a`` and ``T_b``.
    """
    R = G[:, :3, :3]
    rel = se3.log_so3(R[1:] @ np.swapaxes(R[:1], -1, -2))  # rotation vectors relative to pose 0
    s = np.linalg.svd(rel, compute_uv=False) if len(rel) else np.zeros(3)
    tol = 1e-6  # rad: far below any deliberate motion, far above rounding
    if s.size == 0 or s[0] < tol:
        raise IdentifiabilityError(
            "the flange never rotates between poses, so T_a and T_b cannot be told apart: move the "
            "serial arm's joints so that the flange rotates about at least two non-parallel axes"
        )
    if len(s) < 2 or s[1] < tol * max(1.0, s[0]):
        _, _, Vt = np.linalg.svd(rel)
        axis = np.round(Vt[0] / np.linalg.norm(Vt[0]), 3).tolist()
        raise IdentifiabilityError(
            f"the flange only rotates about one direction ({axis} in the serial base frame), so the "
            "rotation about it and the shift along it are shared between T_a and T_b: add poses that "
            "rotate the flange about a second, non-parallel axis (e.g. move the base or wrist-roll joint)"
        )
