"""Poses whose chessboard half turn the images could not tell (contract §7), resolved by the kinematics.

A pose with ``"half_turn_ambiguous": true`` has its ``points_camera`` in the pattern order or in
the exact reverse (point k ↔ point N−1−k). Each order has its own rigid fit ``T_m,i`` (seed
§4.2); the two differ by a half turn about the board's normal. The kinematics tell them apart:
the right order's ``T_m,i`` agrees with ``T_a G_i T_b F_parallel(p_i)`` of a solution, the
other is 180° off. (Even when every pose is ambiguous there is no global symmetry: reversing
every pose could be absorbed into ``T_b`` for the rotations, but not for the triglide's
translations ``P_i``, which would have to be mirrored too.)

Trying the 2^P combinations of orders is exponential; instead (:func:`resolve_half_turns`):

1. a first solution ``(T_a, T_b)`` that does not depend on the ambiguous poses' orders: the
   unambiguous poses alone when they determine the problem, else the file's nominal; and if
   neither, or either leads nowhere, a consensus: for a handful of ambiguous poses (≤ 6, spread
   over the file) every combination of their orders (≤ 64) gives a closed-form solution with the
   unambiguous ones, and the one under which all poses fit best (median over poses of the better
   order's corner RMS) is kept;
2. every ambiguous pose takes the order whose rigid fit is nearer in rotation to the solution's
   prediction; all poses are solved again, the orders re-chosen by the corners' residuals under
   the new solution, until no pose changes (at most 5 rounds);
3. the answer must be decisive: under the final solution every ambiguous pose's other order must
   fit its corners at least ``DECISIVE_RATIO`` times worse (RMS), and when every pose was
   ambiguous, the solution with every order reversed must fit clearly worse too. Otherwise the
   calibration is refused with one line (never a coin toss).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .. import se3
from ..errors import HybridCalError, IdentifiabilityError
from ..formats import MIN_POSES, MeasurementSet, Pose
from ..registration import umeyama
from ..se3 import Array
from .initial import robot_world_hand_eye
from .problem import flange_and_platform

DECISIVE_RATIO = 4.0
"""The rejected order of an ambiguous pose must fit its corners at least this many times worse (RMS)."""
PREDICTION_MAX_ANGLE_RAD = np.deg2rad(60.0)
"""A prediction picks an order outright only within this angle of its rigid fit (else step 2 decides)."""
CONSENSUS_POSES = 6
"""Ambiguous poses whose order combinations (2^6 = 64) seed the consensus."""
MAX_ROUNDS = 5


def ambiguous_poses(ms: MeasurementSet) -> list[int]:
    """Indices of the poses flagged ``half_turn_ambiguous``."""
    return [i for i, p in enumerate(ms.poses) if p.half_turn_ambiguous]


def reversed_pose(pose: Pose) -> Pose:
    """The pose with its points (and covariances) in the exact reverse order, no longer flagged."""
    cov = None if pose.points_covariance is None else pose.points_covariance[::-1].copy()
    pts = pose.points_camera[::-1].copy()
    return replace(pose, points_camera=pts, points_covariance=cov, half_turn_ambiguous=False)


def with_orders(ms: MeasurementSet, amb: list[int], flips: Array) -> MeasurementSet:
    """``ms`` with each ambiguous pose ``amb[j]`` reversed where ``flips[j]``, and none flagged."""
    poses = list(ms.poses)
    for i, f in zip(amb, flips, strict=True):
        poses[i] = reversed_pose(poses[i]) if f else replace(poses[i], half_turn_ambiguous=False)
    return replace(ms, poses=tuple(poses))


class _Orders:
    """The ambiguous poses' data for both orders: points, rigid fits, kinematics."""

    def __init__(self, ms: MeasurementSet, amb: list[int]):
        robot = ms.robot
        X = robot.pattern
        self.Y = np.stack([ms.poses[i].points_camera for i in amb])  # (A, N, 3), as given
        self.Y_rev = self.Y[:, ::-1]
        self.T_fit = np.stack([umeyama(X, self.Y), umeyama(X, self.Y_rev)])  # (2, A, 4, 4)
        G, P = flange_and_platform(ms)  # joint poses or reported flange poses (contract §8)
        self.G, self.P = G[amb], P[amb]
        self.X = X
        self.robot = robot

    def predicted(self, T_a: Array, T_b: Array) -> Array:
        """``T_a G_i T_b F_parallel(p_i)`` (A, 4, 4)."""
        return T_a @ self.G @ T_b @ se3.translation(self.P)

    def angles(self, T_a: Array, T_b: Array) -> Array:
        """(A, 2) rotation angle between the prediction and each order's rigid fit, rad."""
        R = self.predicted(T_a, T_b)[:, :3, :3]
        Rf = self.T_fit[..., :3, :3]  # (2, A, 3, 3)
        return se3.rotation_angle(np.swapaxes(R, -1, -2)[None] @ Rf).T

    def rms(self, T_a: Array, T_b: Array) -> Array:
        """(A, 2) corner RMS (mm) of each order against the prediction."""
        pred = self.robot.pattern_in_camera(self.predicted(T_a, T_b))  # (A, N, 3)
        return np.stack(
            [np.sqrt(np.mean(np.sum((Y - pred) ** 2, axis=2), axis=1)) for Y in (self.Y, self.Y_rev)], axis=1
        )


def _consensus(ms: MeasurementSet, amb: list[int], orders: _Orders) -> Array | None:
    """Flips from the best closed-form solution over the order combinations of a few ambiguous poses."""
    robot = ms.robot
    known = [i for i, p in enumerate(ms.poses) if not p.half_turn_ambiguous and p.ordered]
    k = min(CONSENSUS_POSES, len(amb))
    seeds = np.unique(np.linspace(0, len(amb) - 1, k).round().astype(int))
    if known:
        T_known = np.stack(
            [
                ms.poses[i].T_camera_platform
                if ms.poses[i].points_camera is None
                else umeyama(robot.pattern, ms.poses[i].points_camera)
                for i in known
            ]
        )
        G_all, P_all = flange_and_platform(ms)
        M_known = T_known @ se3.translation(-P_all[known])
        G_known = G_all[known]
    else:
        M_known, G_known = np.empty((0, 4, 4)), np.empty((0, 4, 4))
    best, best_score = None, np.inf
    for combo in itertools.product((0, 1), repeat=len(seeds)):
        T_m = orders.T_fit[np.array(combo), seeds]
        M = np.concatenate([M_known, T_m @ se3.translation(-orders.P[seeds])])
        G = np.concatenate([G_known, orders.G[seeds]])
        try:
            T_a, T_b = robot_world_hand_eye(M, G)
        except HybridCalError:
            continue
        rms = orders.rms(T_a, T_b)
        score = float(np.median(rms.min(axis=1)))
        if score < best_score:
            best, best_score = rms.argmin(axis=1).astype(bool), score
    return best


def resolve_half_turns(
    ms: MeasurementSet, solve: Callable[[MeasurementSet], object]
) -> tuple[object, MeasurementSet, list[int]]:
    """Resolve every ambiguous pose of ``ms``: ``(result, resolved set, reversed pose indices)``.

    ``solve(ms)`` identifies ``T_a``, ``T_b`` from a set without ambiguous poses (its result has
    ``T_a``, ``T_b``) and raises a :class:`HybridCalError` when it cannot. Raises
    :class:`IdentifiabilityError` when the orders cannot be decided.
    """
    amb = ambiguous_poses(ms)
    orders = _Orders(ms, amb)
    known = [i for i in range(len(ms.poses)) if i not in set(amb)]

    def starts():
        """Initial flips, one source after the other (evaluated lazily)."""
        if len(known) >= MIN_POSES:
            try:
                r = solve(replace(ms, poses=tuple(ms.poses[i] for i in known)))
            except HybridCalError:
                pass
            else:
                yield "the unambiguous poses", orders.angles(r.T_a, r.T_b).argmin(axis=1).astype(bool)
        if ms.nominal is not None:
            yield "the nominal", orders.angles(*ms.nominal).argmin(axis=1).astype(bool)
        flips = _consensus(ms, amb, orders)
        if flips is not None:
            yield "a consensus of the poses", flips

    last_error = "no starting point could be found"
    for _source, flips in starts():
        try:
            result, flips, rms = _iterate(ms, amb, orders, flips, solve)
        except HybridCalError as exc:
            last_error = str(exc)
            continue
        chosen = rms[np.arange(len(amb)), flips.astype(int)]
        other = rms[np.arange(len(amb)), 1 - flips.astype(int)]
        undecided = np.flatnonzero(other < DECISIVE_RATIO * np.maximum(chosen, 1e-9))
        if undecided.size:
            last_error = (
                f"pose {amb[int(undecided[0])]}'s two corner orders fit the kinematics almost equally well "
                f"({other[undecided[0]]:.2f} vs {chosen[undecided[0]]:.2f} mm RMS)"
            )
            continue
        if not known and not _flipped_is_worse(ms, amb, orders, flips, chosen, solve):
            last_error = (
                "every pose is half-turn ambiguous and reversing all of them fits about as well (the "
                "platform's translations do not tell them apart)"
            )
            continue
        resolved = with_orders(ms, amb, flips)
        return result, resolved, [amb[j] for j in np.flatnonzero(flips)]
    raise IdentifiabilityError(
        f"the half turn of the {len(amb)} ambiguous pose(s) cannot be decided: {last_error}; add poses "
        "whose board orientation the images tell (a board with one even and one odd square count, "
        "its corner squares visible) or give a nominal T_a, T_b"
    )


def _iterate(ms, amb, orders: _Orders, flips: Array, solve) -> tuple[object, Array, Array]:
    """Solve with ``flips``, re-choose each pose's order by its residual, until none changes."""
    for _ in range(MAX_ROUNDS):
        result = solve(with_orders(ms, amb, flips))
        rms = orders.rms(result.T_a, result.T_b)
        new = rms.argmin(axis=1).astype(bool)
        if np.array_equal(new, flips):
            return result, flips, rms
        flips = new
    raise IdentifiabilityError("the ambiguous poses' orders kept changing between solutions")


def _flipped_is_worse(ms, amb, orders: _Orders, flips: Array, chosen: Array, solve) -> bool:
    """Whether the solution with every ambiguous order reversed fits clearly worse than ``chosen``."""
    try:
        alt = solve(with_orders(ms, amb, ~flips))
    except HybridCalError:
        return True  # it does not even explain the data
    alt_rms = orders.rms(alt.T_a, alt.T_b)[np.arange(len(amb)), (~flips).astype(int)]
    return float(np.median(alt_rms)) > DECISIVE_RATIO * max(float(np.median(chosen)), 1e-6)
