"""Inverse kinematics of the 5-axis serial arm, and placing the triglide over a path (issue 12).

What a 5-axis arm can do. The SCORBOT has a base yaw, three parallel pitch joints (shoulder,
elbow, wrist pitch) and a wrist roll. The roll turns the flange about its own axis, the *tool axis*
(the flange's z, along which the triglide and its tool stand): it moves neither a point on that axis
nor the axis. The four other joints give three for the position and one for the tool axis' pitch,
so the tool axis of a reachable pose lies in the vertical plane through the base axis and the
target. A 6-DOF pose is out of the question, and so is an arbitrary tool axis: :func:`solve_ik`
takes a position plus a tool axis ("approach") and refuses, with the nearest achievable one, an
approach off that plane (:class:`~calib_core.errors.ApproachError`) instead of approximating it.

How it solves (:func:`ik_branches`):

1. Closed form on the idealised geometry read from the arm's own joints (seeds): the base yaw
   points the arm's plane at the target (or away from it, reaching back over the base); in that
   plane the approach fixes the sum of the three pitch angles, which places the wrist-pitch
   point; the shoulder and the elbow reach it as a planar 2R chain (elbow up, elbow down).
   Up to four branches.
2. Each seed refined by damped least squares on the product-of-exponentials model itself,
   position first and the approach in the position's null space (task priority), so the same call
   works on identified kinematics whose axes are slightly skew and whose links are a mm off.
3. Each branch is judged: converged on the position, approach within ``approach_tol_rad``,
   every joint within its limits (revolute joints tried at ±2π too). The branches that pass are
   returned nearest ``q_current`` first; when none passes, the error says which test failed
   (:class:`~calib_core.errors.OutOfReachError`, :class:`~calib_core.errors.JointLimitError`,
   :class:`~calib_core.errors.ApproachError`), never a silent best effort.

The roll stays where it is asked (``roll``, default the current one): it does not change the
position or the approach, but it turns the triglide's workspace about the tool axis, which
:func:`place_triglide` uses.

Placement (:func:`place_triglide`): the path (camera frame) must lie inside the triglide's stroke
for one serial configuration; the triglide only translates, so the serial arm is placed such that
the middle of the path's extent sits at the platform's mid-stroke tool point with the asked tool
axis, rolls are tried when the current one does not cover it, and a path that no placement
covers is split into consecutive segments, each covered from one placement (the tool is
re-placed between them).

Frames: the serial arm's IK is in the serial base frame; the placement takes the path and the
approach in the camera frame, with ``T_a = T_camera_serialbase`` and ``T_b =
T_flange_parallelbase`` (contract §1) as arguments. mm, rad.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from . import se3
from .errors import ApproachError, InputError, JointLimitError, OutOfReachError, ReachError
from .robot import HybridRobot
from .se3 import Array
from .serial import SerialArm

#: Joints the IK moves (base, shoulder, elbow, wrist pitch); the roll (4) is given.
_FREE = np.array([0, 1, 2, 3])


@dataclass(frozen=True)
class IKSolution:
    """One inverse-kinematics branch: joint values and how well they meet the target."""

    q: Array  # (5,) rad, within the joint limits
    position_error_mm: float  # |target − point|, serial base frame
    approach_error_rad: float  # angle between the asked approach and the tool axis reached
    branch: str  # "front"/"back" (base yaw towards or away from the target) + "elbow up"/"elbow down"
    iterations: int  # damped least-squares iterations of the refinement


def _unit(v: ArrayLike, what: str) -> Array:
    v = np.asarray(v, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"{what} must be 3 finite numbers, got {np.asarray(v).tolist()}")
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise InputError(f"{what} must not be the zero vector")
    return v / n


def _point(v: ArrayLike, what: str) -> Array:
    v = np.asarray(v, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"{what} must be 3 finite numbers (mm), got {np.asarray(v).tolist()}")
    return v


def _wrap(a: Array) -> Array:
    """Angles into (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def _rot2(a: float) -> Array:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


def _angle(v: Array) -> float:
    return float(np.arctan2(v[1], v[0]))


def _check_structure(arm: SerialArm) -> None:
    """The closed form assumes a SCORBOT-like arm: 5 revolute joints, a vertical base axis, three
    parallel horizontal pitch axes, and a roll axis across them (within 0.1 rad: identified arms
    are slightly skew; the refinement takes the rest)."""
    if arm.dof != 5 or any(j.type != "revolute" for j in arm.joints):
        raise InputError(f"inverse kinematics needs a 5-axis revolute arm (SCORBOT-like), '{arm.name}' is not one")
    ax = np.array([j.axis for j in arm.joints])
    ok = abs(ax[0, 2]) > np.cos(0.1)
    ok &= all(abs(ax[i, 1]) > np.cos(0.1) for i in (1, 2, 3))
    ok &= abs(ax[4, 1]) < np.sin(0.1)
    if not ok:
        raise InputError(
            f"inverse kinematics needs a SCORBOT-like arm (vertical base axis, three parallel pitch axes "
            f"along y at q = 0, a roll axis across them): '{arm.name}' has axes {np.round(ax, 3).tolist()}"
        )


def _closed_form_seeds(
    arm: SerialArm,
    target: Array,
    approach: Array,
    point_f: Array,
    axis_f: Array,
    roll: float,
    *,
    approach_first: bool = False,
) -> list[tuple[str, Array]]:
    """Seeds ``(branch, q (5,))`` from the idealised geometry (see the module docstring).

    In the arm's plane (coordinates ``(r, h)``: along the yaw direction, up) a pitch joint of axis
    ``∓y`` turns vectors by ``±q`` counter-clockwise, so the geometry at q = 0 is rotated by sums
    of signed joint angles. Unreachable seeds are clamped (the refinement then reports the reach)."""
    sign_yaw = float(np.sign(arm.joints[0].axis[2]))
    sign = np.array([-np.sign(arm.joints[i].axis[1]) for i in (1, 2, 3)])
    plane = lambda p: np.array([p[0], p[2]])  # noqa: E731  (r, h) at q = 0, yaw 0
    p2, p3, p4 = (plane(arm.joints[i].point) for i in (1, 2, 3))
    R0, t0 = arm.home[:3, :3], arm.home[:3, 3]
    c0 = plane(R0 @ point_f + t0)
    a0 = plane(R0 @ axis_f)
    u2, u3, u4 = p3 - p2, p4 - p3, c0 - p4
    L2, L3 = float(np.linalg.norm(u2)), float(np.linalg.norm(u3))
    al2, al3 = _angle(u2), _angle(u3)
    psi0 = float(np.arctan2(target[1], target[0])) if np.hypot(target[0], target[1]) > 1e-9 else 0.0
    yaws = [("front", psi0), ("back", psi0 + np.pi)]
    if np.hypot(approach[0], approach[1]) > 1e-3:
        psi_a = float(np.arctan2(approach[1], approach[0]))
        by_approach = [("approach azimuth", psi_a), ("approach azimuth reversed", psi_a + np.pi)]
        if approach_first:  # the tool axis decides the arm's plane; the target is met in it
            yaws = by_approach
        elif abs(_wrap(2 * (psi_a - psi0))) > 0.04:  # not the same plane (mod π), beyond an offset's tilt
            # Near the base axis the target's azimuth says little (an identified arm's offsets
            # decide): the approach's own azimuth seeds two more branches.
            yaws += by_approach
    seeds = []
    for side, psi in yaws:
        e_r = np.array([np.cos(psi), np.sin(psi), 0.0])
        c = np.array([target @ e_r, target[2]])
        a = np.array([approach @ e_r, approach[2]])
        if np.linalg.norm(a) < 1e-9:
            a = np.array([1.0, 0.0])  # a horizontal approach across the plane: refined and judged later
        s = _angle(a) - _angle(a0)  # the pitch sum q2 + q3 + q4 (signed, planar)
        D = c - _rot2(s) @ u4 - p2
        cb = (D @ D - L2**2 - L3**2) / (2 * L2 * L3)
        # Out of the idealised reach (|cos β| > 1): an identified arm may still reach it, bent a
        # little either way: seed both bends (an elbow just off the stretch), the refinement judges.
        beta = float(np.arccos(cb)) if abs(cb) <= 1 else (0.1 if cb > 1 else np.pi - 0.1)
        for elbow, b in (("elbow up", beta), ("elbow down", -beta)):
            g2 = _angle(D) - al2 - np.arctan2(L3 * np.sin(b), L2 + L3 * np.cos(b))
            g3 = b - al3 + al2
            g4 = s - g2 - g3
            q = np.array([psi * sign_yaw, *(np.array([g2, g3, g4]) * sign), roll])
            seeds.append((f"{side}, {elbow}", _wrap(q)))
    return seeds


def _damped_pinv(J: Array, lam: float) -> Array:
    """``Jᵀ (J Jᵀ + λ² I)⁻¹``: the damped least-squares inverse (stays bounded at singularities)."""
    return J.T @ np.linalg.inv(J @ J.T + lam**2 * np.eye(J.shape[0]))


def _tool_point_axis(arm: SerialArm, q: Array, point_f: Array, axis_f: Array) -> tuple[Array, Array]:
    T = arm.forward_kinematics(q)
    return T[:3, :3] @ point_f + T[:3, 3], T[:3, :3] @ axis_f


def _cross3(a: Array, b: Array) -> Array:
    """``a × b`` of two (3,) vectors: np.cross's axis handling costs ~20× the arithmetic here."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _fk_and_jacobian(arm: SerialArm, q: Array) -> tuple[Array, Array]:
    """``F_serial(q)`` (4, 4) and the space Jacobian (6, n) in one pass over the joints (the
    same products :meth:`SerialArm.forward_kinematics` and :meth:`SerialArm.space_jacobian` each
    form; together, and without the adjoint's 6×6 matrix, a third of their time)."""
    T = np.eye(4)
    J = np.empty((6, arm.dof))
    for i, S in enumerate(arm.screws):
        R, t = T[:3, :3], T[:3, 3]
        w = R @ S[3:]
        J[:3, i] = R @ S[:3] + _cross3(t, w)
        J[3:, i] = w
        T = T @ se3.exp_se3(S * q[i])
    return T @ arm.home, J


def _refine(
    arm: SerialArm,
    q: Array,
    target: Array,
    approach: Array,
    point_f: Array,
    axis_f: Array,
    *,
    max_iterations: int,
    approach_first: bool = False,
) -> tuple[Array, int]:
    """Task-priority damped least squares on the POE model: the position's step, then the
    approach's in the position's null space (the one joint motion that leaves the point still);
    or, ``approach_first``, the approach exactly and the position as near as the two joint
    motions left allow (placement: the triglide takes the rest).

    Point velocity ``ẋ = v + ω × x``, axis velocity ``ż = ω × z`` from the space Jacobian's
    ``(v, ω)``. Stops when the step has died out (converged, or stalled out of reach)."""
    I4 = np.eye(len(_FREE))
    w_p, w_d = (1.0, 1e4) if approach_first else (1e4, 1.0)  # the merit's weights: priority first
    radius = 0.3  # rad: a trust region, so far seeds (clamped, unreachable) cannot fling the arm about
    best_q, best_merit, dq = q.copy(), np.inf, np.zeros(len(_FREE))
    history: list[float] = []
    it = 0
    for it in range(1, max_iterations + 1):
        T, J = _fk_and_jacobian(arm, q)
        x, z = T[:3, :3] @ point_f + T[:3, 3], T[:3, :3] @ axis_f
        e_p, e_d = target - x, approach - z
        merit = w_p * (e_p @ e_p) + w_d * 1e4 * (e_d @ e_d)  # mm², with 100 mm per rad
        if merit > best_merit * (1 + 1e-12) + 1e-20:
            # The step made it worse (the linearisation overshot): back, with a smaller region.
            radius *= 0.25
            if radius < 1e-8:
                break
            q = best_q.copy()
            q[_FREE] += dq * min(1.0, radius / max(float(np.max(np.abs(dq))), 1e-300))
            continue
        best_q, best_merit = q.copy(), merit
        history.append(merit)
        # Stalled: under 10 % better over the last 5 accepted steps (converged on a residual, or
        # creeping along a near-singular branch that does not reach: not worth 60 iterations).
        if len(history) > 5 and history[-1] > 0.9 * history[-6]:
            break
        J = J[:, _FREE]
        Jx = J[:3] - se3.hat(x) @ J[3:]
        Jz = -se3.hat(z) @ J[3:]
        (A, a, lam_a), (B, b, lam_b) = ((Jx, e_p, 1e-2), (Jz, e_d, 1e-4))[:: -1 if approach_first else 1]
        A_inv = _damped_pinv(A, lam_a)
        dq = A_inv @ a
        N = I4 - A_inv @ A
        dq = dq + N @ _damped_pinv(B @ N, lam_b) @ (b - B @ dq)
        step = float(np.max(np.abs(dq)))
        if step < 1e-8:
            break
        radius = min(0.3, 4 * radius)
        q = q.copy()
        q[_FREE] += dq * min(1.0, radius / step)
    return best_q, it


def _into_limits(arm: SerialArm, q: Array, q_current: Array) -> Array | None:
    """``q`` with each revolute joint moved by a multiple of 2π into its limits (the one nearest
    ``q_current``), or None when some joint fits no multiple."""
    lim = arm.limits
    out = q.copy()
    for i in range(arm.dof):
        cands = [q[i] + k * 2 * np.pi for k in (-1, 0, 1)]
        cands = [c for c in cands if lim[i, 0] - 1e-9 <= c <= lim[i, 1] + 1e-9]
        if not cands:
            return None
        out[i] = min(cands, key=lambda c: abs(c - q_current[i]))
    return out


def ik_branches(
    arm: SerialArm,
    target_base: ArrayLike,
    approach_base: ArrayLike,
    *,
    q_current: ArrayLike,
    point_in_flange: ArrayLike = (0.0, 0.0, 0.0),
    axis_in_flange: ArrayLike = (0.0, 0.0, 1.0),
    roll: float | None = None,
    tol_mm: float = 1e-3,
    approach_tol_rad: float = 2e-3,
    priority: str = "position",
    max_iterations: int = 60,
) -> list[IKSolution]:
    """Every IK branch within the joint limits that puts ``point_in_flange`` on ``target_base``
    with ``axis_in_flange`` along ``approach_base``, nearest ``q_current`` first.

    Parameters
    ----------
    arm: a SCORBOT-like 5-axis arm (nominal or identified screws).
    target_base: (3,) mm, serial base frame: where the point goes.
    approach_base: (3,) serial base frame: the tool axis' direction (normalised here).
    q_current: (5,) rad: where the arm is (the nearest branch wins; its roll is the default ``roll``).
    point_in_flange, axis_in_flange: (3,) flange frame: the point placed (mm; e.g. the triglide's
        mid-stroke tool point ``T_b · P_mid``) and the tool axis (the flange's z by default).
    roll: the wrist roll (rad), held during the solve; default ``q_current[4]``.
    tol_mm: the largest position error accepted; approach_tol_rad: the largest approach error.
    priority: ``"position"`` (the point exactly, then the approach as near as it goes) or
        ``"approach"`` (the tool axis exactly, then the point as near as it goes: a placement
        whose offset across the arm's plane the triglide takes; give ``tol_mm`` accordingly).

    Raises :class:`OutOfReachError` when no branch reaches the position (with this approach),
    :class:`ApproachError` when the position is reached but the approach is not (the message
    gives the nearest achievable approach), :class:`JointLimitError` when every branch that meets
    the target needs a joint outside its limits (the message names it).
    """
    _check_structure(arm)
    target = _point(target_base, "target")
    approach = _unit(approach_base, "approach")
    point_f = _point(point_in_flange, "point_in_flange")
    axis_f = _unit(axis_in_flange, "axis_in_flange")
    q_cur = np.asarray(q_current, dtype=float)
    if q_cur.shape != (arm.dof,) or not np.all(np.isfinite(q_cur)):
        raise InputError(f"q_current must be {arm.dof} finite joint values (rad)")
    roll = float(q_cur[4] if roll is None else roll)
    if priority not in ("position", "approach"):
        raise InputError(f"priority must be 'position' or 'approach', not {priority!r}")
    approach_first = priority == "approach"
    lim = arm.limits
    if not lim[4, 0] - 1e-9 <= roll <= lim[4, 1] + 1e-9:
        raise JointLimitError(
            f"roll = {roll:.6g} rad is outside the limits [{lim[4, 0]:.6g}, {lim[4, 1]:.6g}] "
            f"of joint '{arm.joints[4].name}'"
        )

    passed: list[IKSolution] = []
    nearest_pos = (np.inf, None)  # (position error, branch) of the best branch when none converges
    approach_miss: list[tuple[float, Array]] = []  # (angle, achieved axis) of positioned branches
    limit_miss: list[tuple[str, Array]] = []
    for branch, seed in _closed_form_seeds(arm, target, approach, point_f, axis_f, roll, approach_first=approach_first):
        q, its = _refine(
            arm, seed, target, approach, point_f, axis_f, max_iterations=max_iterations, approach_first=approach_first
        )
        x, z = _tool_point_axis(arm, q, point_f, axis_f)
        e_p = float(np.linalg.norm(target - x))
        e_a = float(np.arccos(np.clip(z @ approach, -1.0, 1.0)))
        checks = [(e_p > tol_mm, "reach"), (e_a > approach_tol_rad, "approach")][:: -1 if approach_first else 1]
        failed = next((what for bad, what in checks if bad), None)
        if failed == "reach":
            nearest_pos = min(nearest_pos, (e_p, branch), key=lambda t: t[0])
            continue
        if failed == "approach":
            approach_miss.append((e_a, z))
            continue
        q_lim = _into_limits(arm, _wrap(q), q_cur)
        if q_lim is None:
            limit_miss.append((branch, _wrap(q)))
            continue
        passed.append(IKSolution(q_lim, e_p, e_a, branch, its))
    if passed:
        # Distinct branches only (two seeds may converge to the same configuration).
        unique: list[IKSolution] = []
        for s in sorted(passed, key=lambda s: float(np.linalg.norm(s.q - q_cur))):
            if all(np.max(np.abs(s.q - u.q)) > 1e-6 for u in unique):
                unique.append(s)
        return unique
    where = f"target {np.round(target, 3).tolist()} mm (serial base frame)"
    if limit_miss:
        branch, q = limit_miss[0]
        i = int(np.argmax((q < lim[:, 0] - 1e-9) | (q > lim[:, 1] + 1e-9)))
        raise JointLimitError(
            f"{where} needs joint '{arm.joints[i].name}' at {q[i]:.4g} rad ({branch}), outside its limits "
            f"[{lim[i, 0]:.4g}, {lim[i, 1]:.4g}] rad in every branch that reaches it: move the target or the robot"
        )
    if approach_miss:
        e_a, z = min(approach_miss, key=lambda t: t[0])
        raise ApproachError(
            f"{where} is reachable but not with the approach {np.round(approach, 4).tolist()}: a 5-axis arm's tool "
            f"axis must lie in the vertical plane through its base axis and the target; the nearest achievable "
            f"approach is {np.round(z, 4).tolist()} ({np.degrees(e_a):.2f}° off)"
        )
    raise OutOfReachError(
        f"{where} is out of the arm's reach with the approach {np.round(approach, 4).tolist()}: "
        f"the nearest it gets is {nearest_pos[0]:.1f} mm away: move the target or the robot's base"
    )


def solve_ik(arm: SerialArm, target_base: ArrayLike, approach_base: ArrayLike, **kwargs) -> IKSolution:
    """The branch of :func:`ik_branches` nearest ``q_current`` (same arguments, same errors)."""
    return ik_branches(arm, target_base, approach_base, **kwargs)[0]


# ------------------------------------------------------------------------------- placement
@dataclass(frozen=True)
class Segment:
    """A stretch ``path[first..last]`` (inclusive) covered by the triglide from one placement."""

    first: int
    last: int  # the next segment starts here: the tool is re-placed at this point
    ik: IKSolution  # the serial arm's placement (its q is the serial configuration)
    q_parallel: Array  # (last − first + 1, 3) mm: slider values that put the tool on each point

    @property
    def q_serial(self) -> Array:
        return self.ik.q


@dataclass(frozen=True)
class TriglidePlan:
    """The path as resampled, and the segments that cover it (one when no split was needed)."""

    path_camera: Array  # (N, 3) mm, camera frame: the input with no gap longer than max_spacing_mm
    segments: tuple[Segment, ...]

    @property
    def split(self) -> bool:
        return len(self.segments) > 1


def resample_path(points: ArrayLike, max_spacing_mm: float) -> Array:
    """The polyline ``points`` (N, 3) with points inserted so no gap exceeds ``max_spacing_mm``
    (the input's points are kept, in order)."""
    P = np.asarray(points, dtype=float)
    out = [P[0]]
    for a, b in itertools.pairwise(P):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / max_spacing_mm)))
        out.extend(a + (b - a) * (i / k) for i in range(1, k + 1))
    return np.array(out)


def _cover(
    robot: HybridRobot,
    pts: Array,
    approach_base: Array,
    *,
    T_a: Array,
    T_b: Array,
    q_current: Array,
    rolls: list[float],
    margin_mm: float,
    approach_tol_rad: float,
) -> tuple[IKSolution, Array] | None:
    """A placement from which the triglide reaches every point of ``pts`` (M, 3, camera frame)
    within its stroke shrunk by ``margin_mm``, and the slider values; None when no roll covers them.
    IK errors propagate (the segment's centre is unreachable)."""
    tri = robot.parallel
    lo, hi = tri.stroke
    mid = np.full(3, 0.5 * (lo + hi))
    P_mid = tri.platform_position(mid) + robot.tool_point  # the tool at mid-stroke, parallel base frame
    point_f = T_b[:3, :3] @ P_mid + T_b[:3, 3]
    T_base_cam = se3.inverse(T_a)
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))

    def ik_at(target: Array, roll: float) -> IKSolution:
        # The tool axis exactly, the point as near as the arm's plane allows: the triglide takes the rest.
        return solve_ik(
            robot.serial,
            T_base_cam[:3, :3] @ target + T_base_cam[:3, 3],
            approach_base,
            q_current=q_current,
            point_in_flange=point_f,
            roll=roll,
            approach_tol_rad=approach_tol_rad,
            priority="approach",
            tol_mm=np.inf,  # whatever the offset: the coverage check below decides
        )

    def local(q: Array) -> tuple[Array, Array]:
        """The points in the parallel base frame, and T_camera_parallelbase, at serial q."""
        T_cam_pb = robot.parallel_base_to_camera(q, T_a, T_b)
        T_pb_cam = se3.inverse(T_cam_pb)
        return pts @ T_pb_cam[:3, :3].T + T_pb_cam[:3, 3], T_cam_pb

    def sliders(P_local: Array) -> Array | None:
        qp = []
        for P in P_local:
            try:
                p = tri.inverse_kinematics(P - robot.tool_point)
            except ReachError:
                return None
            if np.any(p < lo + margin_mm) or np.any(p > hi - margin_mm):
                return None
            qp.append(p)
        return np.array(qp)

    # Place the extent's middle at the mid-stroke tool point, then re-centre once in the parallel
    # base frame (the extent's middle there, which the camera-frame box only approximates).
    ik = ik_at(centre, rolls[0])
    P_local, T_cam_pb = local(ik.q)
    shift = 0.5 * (P_local.min(axis=0) + P_local.max(axis=0)) - P_mid
    target = T_cam_pb[:3, :3] @ (P_mid + shift) + T_cam_pb[:3, 3]
    ik = ik_at(target, rolls[0])
    # The roll moves neither the tool axis nor (nearly) a point on it: try each by forward
    # kinematics alone, and solve the IK again only for the roll that covers the stretch.
    for roll in rolls:
        q = ik.q.copy()
        q[4] = roll
        qp = sliders(local(q)[0])
        if qp is None:
            continue
        if roll == ik.q[4]:
            return ik, qp
        ik_roll = ik_at(target, roll)
        qp = sliders(local(ik_roll.q)[0])
        if qp is not None:
            return ik_roll, qp
    return None


def _uncoverable(
    robot: HybridRobot, path: Array, i: int, approach_base: Array, T_a: Array, T_b: Array, q: Array, margin: float
) -> ReachError:
    """Why no placement covers path points i, i + 1: how far point i lies from where the tool's
    mid-stroke point can be put with this tool axis. A 5-axis arm with a fixed tool axis keeps it in
    one vertical plane: an offset across that plane is the stroke's to take (ReachError), one
    within it is beyond the arm's reach (OutOfReachError)."""
    tri = robot.parallel
    P_mid = tri.platform_position(np.full(3, 0.5 * sum(tri.stroke))) + robot.tool_point
    T_base_cam = se3.inverse(T_a)
    target = T_base_cam[:3, :3] @ path[i] + T_base_cam[:3, 3]
    point_f = T_b[:3, :3] @ P_mid + T_b[:3, 3]
    ik = solve_ik(
        robot.serial,
        target,
        approach_base,
        q_current=q,
        point_in_flange=point_f,
        priority="approach",
        tol_mm=np.inf,
    )
    T = robot.serial.forward_kinematics(ik.q)
    offset = target - (T[:3, :3] @ point_f + T[:3, 3])
    h = np.array([approach_base[0], approach_base[1], 0.0])
    normal = np.cross([0.0, 0.0, 1.0], h / np.linalg.norm(h)) if np.linalg.norm(h) > 1e-6 else np.zeros(3)
    across = abs(float(offset @ normal))
    where = f"path point {i} {np.round(path[i], 2).tolist()} mm (camera frame)"
    if np.linalg.norm(offset - (offset @ normal) * normal) > across:
        return OutOfReachError(
            f"{where} is {np.linalg.norm(offset):.1f} mm beyond where the arm can put the triglide's mid-stroke "
            "point with this tool axis: move the patient, the robot or the task"
        )
    return ReachError(
        f"{where} lies {across:.1f} mm off where the arm can put the triglide's mid-stroke point with this tool "
        f"axis (a 5-axis arm keeps it in one vertical plane), more than the stroke (less {margin:g} mm at each "
        "end) takes: split the task or change its approach"
    )


def place_triglide(
    robot: HybridRobot,
    path_points_camera: ArrayLike,
    approach_camera: ArrayLike,
    *,
    T_a: Array,
    T_b: Array,
    q_current: ArrayLike,
    max_spacing_mm: float = 1.0,
    stroke_margin_mm: float = 2.0,
    approach_tol_rad: float = 2e-3,
    roll_candidates: int = 8,
) -> TriglidePlan:
    """Serial configurations from which the triglide's stroke covers the path (seed §2: the serial
    arm positions roughly, the triglide moves finely), splitting it where one placement cannot.

    Parameters
    ----------
    robot: serial arm + triglide (+ tool point on the platform).
    path_points_camera: (N, 3) mm, camera frame: the tool-tip path, in order.
    approach_camera: (3,) camera frame: the tool axis (the flange's z) during the task.
    T_a, T_b: (4, 4): serial base in camera, parallel base on the flange (the calibration in force).
    q_current: (5,) rad: the arm now (each placement's IK branch is the one nearest the previous).
    max_spacing_mm: the path is resampled to this spacing, the finest place a split can fall.
    stroke_margin_mm: stroke kept free at both ends of every slider (room for the closed loop to
        correct the serial arm's error, several mm at the tool).
    roll_candidates: wrist rolls tried (besides the current one) when the current roll's
        workspace does not cover a stretch.

    Greedy: from the first uncovered point, the longest stretch one placement covers (the whole
    rest first, then a bisection), the next stretch starting at its last point. Raises the IK's
    error (:class:`OutOfReachError`, :class:`ApproachError`, :class:`JointLimitError`) when the
    arm cannot be placed at a stretch, :class:`ReachError` when even two neighbouring points
    (``max_spacing_mm`` apart) exceed the stroke.
    """
    pts = np.asarray(path_points_camera, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise InputError("path_points_camera must be N ≥ 1 points of 3 finite numbers (mm, camera frame)")
    if not max_spacing_mm > 0:
        raise InputError("max_spacing_mm must be positive")
    approach_base = T_a[:3, :3].T @ _unit(approach_camera, "approach")
    q_cur = np.asarray(q_current, dtype=float)
    lo, hi = robot.parallel.stroke
    if not 0 <= stroke_margin_mm < 0.5 * (hi - lo):
        raise InputError(f"stroke_margin_mm must be in [0, {0.5 * (hi - lo):g}) mm (half the stroke)")
    path = resample_path(pts, max_spacing_mm)
    rlim = robot.serial.limits[4]
    extra = np.linspace(rlim[0], rlim[1], roll_candidates) if roll_candidates else np.array([])

    def cover(i: int, j: int, q_from: Array):
        rolls = [float(q_from[4])] + sorted(extra.tolist(), key=lambda r: abs(r - q_from[4]))
        return _cover(
            robot,
            path[i : j + 1],
            approach_base,
            T_a=T_a,
            T_b=T_b,
            q_current=q_from,
            rolls=rolls,
            margin_mm=stroke_margin_mm,
            approach_tol_rad=approach_tol_rad,
        )

    segments: list[Segment] = []
    i, q_from, n = 0, q_cur, len(path)
    while True:
        # The whole rest first; else bisect on the stretch's end (from a single point, for n = 1).
        j_best = n - 1
        found = cover(i, j_best, q_from)
        if found is None and j_best > i:
            good, bad = i, j_best
            while bad - good > 1:
                m = (good + bad) // 2
                f = cover(i, m, q_from)
                if f is not None:
                    good, found = m, f
                else:
                    bad = m
            j_best = good
        if found is None:
            raise _uncoverable(robot, path, i, approach_base, T_a, T_b, q_from, stroke_margin_mm)
        ik, qp = found
        segments.append(Segment(i, j_best, ik, qp))
        q_from = ik.q
        if j_best >= n - 1:
            return TriglidePlan(path, tuple(segments))
        i = j_best
