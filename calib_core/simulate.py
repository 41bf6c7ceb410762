"""Simulated calibration data with known truth (seed §5 set-up).

The true ``T_a``, ``T_b`` are the seed's identified values of Table 1 and the nominal its nominal
values, so a simulated data set reproduces the seed's situation: a camera placed "arbitrarily"
(~150 mm off in depth from the nominal) and a triglide mounted with millimetre errors. The seed's
``T_a`` has no rotation: the camera's axes are parallel to the serial base's, 750 mm along its z
axis, so the camera looks along the base's +z. The chessboard frame follows OpenCV's pattern
convention (z into the board, away from a camera that sees it), so the platform's z axis points
away from the camera in every visible pose and ``T_camera_platform`` is near the identity for a
frontal view, as in the seed's Fig. 6 (where the errors of Eqs. 11–12 are small).

Poses are drawn uniformly within the joint limits and the triglide's stroke and kept only when
the whole chessboard is in the camera's view (:mod:`calib_core.workspace`). Corner noise is
Gaussian with ``σ_lateral`` across and ``σ_depth`` along the viewing ray, as a stereo camera's is.

:func:`simulate_flange` makes the data of another robot (contract §8): a generic UR5-like arm whose
poses carry the flange pose it reports (``T_base_flange``, with the robot's own noise) instead of
joint values, for a robot description that has only the pattern.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from . import se3
from .errors import InputError
from .formats import TRUTH_FORMAT, NoiseModel, measurements_to_json
from .robot import HybridRobot, pattern_grid
from .se3 import Array
from .serial import Joint, SerialArm
from .workspace import ViewLimits, sample_poses, visible

TABLE1_NOMINAL_XI_A = np.array([0.0, 0.0, 600.0, 0.0, 0.0, 0.0])
TABLE1_NOMINAL_XI_B = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
TABLE1_IDENTIFIED_XI_A = np.array([22.004, 19.846, 750.650, 0.002, 0.002, 0.0])
TABLE1_IDENTIFIED_XI_B = np.array([1.693, 0.063, 9.529, 0.0, 0.001, 0.001])


@dataclass
class SimulationConfig:
    """What to simulate. Lengths in mm, angles in rad unless the name says otherwise."""

    n_poses: int = 30
    seed: int = 0
    lateral_mm: float = 0.1
    depth_mm: float = 0.3
    T_a: Array = field(default_factory=lambda: se3.exp_se3(TABLE1_IDENTIFIED_XI_A))
    T_b: Array = field(default_factory=lambda: se3.exp_se3(TABLE1_IDENTIFIED_XI_B))
    nominal: tuple[Array, Array] | None = field(
        default_factory=lambda: (se3.exp_se3(TABLE1_NOMINAL_XI_A), se3.exp_se3(TABLE1_NOMINAL_XI_B))
    )
    view: ViewLimits = field(default_factory=ViewLimits)  # where poses are drawn (calib_core.workspace)
    write_noise_model: bool = False  # put the true σ's into the file (else the solver estimates them)
    occlusion: float = 0.0  # ChArUco boards: probability that a pose's board is partly covered (a "hand")


@dataclass
class SimulatedData:
    measurements: dict  # a measurement file (contract §2), JSON-ready
    truth: dict  # the truth file, JSON-ready
    q_serial: Array  # (P, n)
    q_parallel: Array  # (P, 3)
    T_camera_platform: Array  # (P, 4, 4), true
    points_true: Array  # (P, N, 3), camera frame
    occluders: list = field(default_factory=list)  # per pose: an occluder polygon (K, 2) board mm, or None


def ray_noise(points: Array, lateral_mm: float, depth_mm: float, rng: np.random.Generator) -> Array:
    """Gaussian noise (…, 3) for camera-frame points: σ_lateral across, σ_depth along the ray."""
    r = points / np.linalg.norm(points, axis=-1, keepdims=True)
    e = rng.normal(size=points.shape) * lateral_mm
    along = np.sum(e * r, axis=-1, keepdims=True)
    depth = rng.normal(size=points.shape[:-1] + (1,)) * depth_mm
    return e - along * r + depth * r


def ray_covariance(points: Array, lateral_mm: float, depth_mm: float) -> Array:
    """The covariance (…, 3, 3) that :func:`ray_noise` draws from."""
    r = points / np.linalg.norm(points, axis=-1, keepdims=True)
    rr = r[..., :, None] * r[..., None, :]
    return lateral_mm**2 * (np.eye(3) - rr) + depth_mm**2 * rr


def simulate(robot: HybridRobot, raw_robot: dict, cfg: SimulationConfig) -> SimulatedData:
    """A measurement file and its truth for ``robot`` (``raw_robot`` is its JSON description)."""
    if cfg.n_poses < 1:
        raise InputError(f"--poses must be at least 1, got {cfg.n_poses}")
    if cfg.lateral_mm < 0 or cfg.depth_mm < 0:
        raise InputError("noise sigmas must be non-negative")
    rng = np.random.default_rng(cfg.seed)
    q_s, q_p = sample_poses(robot, cfg.n_poses, view=cfg.view, T_a=cfg.T_a, T_b=cfg.T_b, rng=rng)
    T = robot.forward(q_s, q_p, cfg.T_a, cfg.T_b)
    pts = robot.pattern_in_camera(T)
    noisy = pts + ray_noise(pts, cfg.lateral_mm, cfg.depth_mm, rng)
    poses = [
        {"q_serial": a.tolist(), "q_parallel": b.tolist(), "points_camera": c.tolist()}
        for a, b, c in zip(q_s, q_p, noisy, strict=True)
    ]
    occluders: list = [None] * len(poses)
    if cfg.occlusion > 0:
        occluders = _occlude(robot, poses, noisy, cfg)
    noise = NoiseModel(cfg.lateral_mm, cfg.depth_mm)
    meas = measurements_to_json(
        raw_robot,
        poses,
        nominal=cfg.nominal,
        noise=noise if cfg.write_noise_model and min(cfg.lateral_mm, cfg.depth_mm) > 0 else None,
    )
    truth = {
        "format": TRUTH_FORMAT,
        "T_a": cfg.T_a.tolist(),
        "T_b": cfg.T_b.tolist(),
        "xi_a": se3.log_se3(cfg.T_a).tolist(),
        "xi_b": se3.log_se3(cfg.T_b).tolist(),
        "noise": {"lateral_mm": cfg.lateral_mm, "depth_mm": cfg.depth_mm, "model": "ray"},
        "seed": cfg.seed,
        "T_camera_platform": T.tolist(),
    }
    if any(o is not None for o in occluders):
        truth["occluders"] = [None if o is None else o.tolist() for o in occluders]
    return SimulatedData(meas, truth, q_s, q_p, T, pts, occluders)


# --------------------------------------------------------------- a real arm's kinematic errors
ARM_ERROR_SEED = 12  # the simulator's true arm (app.hardware): one fixed draw
JOINT_OFFSET_DEG = 0.5  # issue 12's magnitudes at scale 1
LINK_MM = 1.0
AXIS_TILT_DEG = 0.2  # ~1 mm over a ~250 mm link


def _unit_perpendicular(axis: Array, rng: np.random.Generator) -> Array:
    """A random unit vector (3,) perpendicular to the unit ``axis`` (3,)."""
    v = rng.normal(size=3)
    v -= (v @ axis) * axis
    return v / np.linalg.norm(v)


def perturbed_arm(
    arm: SerialArm,
    rng: np.random.Generator,
    *,
    joint_offset_deg: float = JOINT_OFFSET_DEG,
    link_mm: float = LINK_MM,
    axis_tilt_deg: float = AXIS_TILT_DEG,
    scale: float = 1.0,
) -> SerialArm:
    """A *true* arm that differs from the nominal ``arm`` as a built one does (issue 12's simulator).

    Each magnitude is exact, its sign or direction drawn from ``rng`` (every magnitude times
    ``scale``; ``scale = 0`` gives the nominal arm back, with the same draws consumed):

    - every axis tilted by ``axis_tilt_deg`` about a random direction perpendicular to it;
    - every axis point (revolute) shifted by ``link_mm`` perpendicular to its axis, and the flange
      (``home``, position) by ``link_mm`` in a random direction: the link lengths' errors;
    - every joint's zero off by ``joint_offset_deg`` (random sign; mm for a prismatic joint, as
      ``link_mm``): ``F_true(q) = Π exp(S'_i (q_i + δ_i)) M'``, written again as a plain POE arm
      (screws ``Ad(E_{i−1}) S'_i`` with ``E_i = Π_{j≤i} exp(S'_j δ_j)``, home ``E_n M'``) so that it
      reads the same encoder values ``q`` as the nominal one, within the same limits.

    Frames: the serial base frame at the zero configuration; lengths mm, angles as named.
    """
    tilt, shift = np.deg2rad(axis_tilt_deg) * scale, link_mm * scale
    geometry = []  # (axis, point) of the built arm, before the zero offsets
    for j in arm.joints:
        axis = np.asarray(j.axis, float)
        axis = se3.exp_so3(tilt * _unit_perpendicular(axis, rng)) @ axis
        point = np.asarray(j.point, float) + shift * _unit_perpendicular(axis, rng)
        geometry.append((axis, point))
    home = np.array(arm.home, float)
    d = rng.normal(size=3)
    home[:3, 3] += shift * d / np.linalg.norm(d)
    signs = rng.choice([-1.0, 1.0], size=arm.dof)
    E = np.eye(4)
    joints = []
    for j, (axis, point), sign in zip(arm.joints, geometry, signs, strict=True):
        built = Joint(j.name, j.type, axis, point, j.limits)
        offset = sign * scale * (link_mm if j.type == "prismatic" else np.deg2rad(joint_offset_deg))
        # The screw of this joint seen after the earlier joints' offsets: axis and point moved by E.
        joints.append(Joint(j.name, j.type, E[:3, :3] @ axis, E[:3, :3] @ point + E[:3, 3], j.limits))
        E = E @ se3.exp_se3(built.screw * offset)
    return SerialArm(arm.name, tuple(joints), E @ home)


def true_robot(robot: HybridRobot, scale: float, *, seed: int = ARM_ERROR_SEED) -> HybridRobot:
    """``robot`` with its serial arm replaced by :func:`perturbed_arm` at ``scale`` (drawn from
    ``seed``): the simulator's true robot; ``scale = 0`` is ``robot`` itself."""
    from dataclasses import replace

    if scale == 0:
        return robot
    return replace(robot, serial=perturbed_arm(robot.serial, np.random.default_rng(seed), scale=scale))


# --------------------------------------------------------------- a generic arm's flange poses
GENERIC_ARM_DH = np.array(
    [  # UR5-like standard Denavit–Hartenberg rows (d mm, a mm, α rad), θ = q
        [89.159, 0.0, np.pi / 2],
        [0.0, -425.0, 0.0],
        [0.0, -392.25, 0.0],
        [109.15, 0.0, np.pi / 2],
        [94.65, 0.0, -np.pi / 2],
        [82.3, 0.0, 0.0],
    ]
)
"""The generic 6-DOF arm of :func:`simulate_flange`: only a source of plausible flange poses (the
calibration never sees its kinematics, only the flange poses it reports; contract §8)."""
GENERIC_ARM_HOME = np.array([0.0, -1.2, 1.4, -0.2, 1.57, 0.0])  # rad: the board shown to the camera
GENERIC_ARM_SPREAD = np.array([0.35, 0.25, 0.3, 0.5, 0.5, 0.8])  # rad: ± around the home, uniform
GENERIC_T_B_XI = np.array([12.0, -7.0, 65.0, 0.08, -0.05, 0.6])  # board on the flange, (v mm, w rad)
GENERIC_CAMERA_XI = np.array([-30.0, 20.0, 800.0, 0.05, -0.08, 0.02])  # board at home, in the camera


def generic_arm_forward(q: ArrayLike) -> Array:
    """``T_base_flange`` (..., 4, 4) of the generic arm at joints ``q`` (..., 6) rad (standard DH)."""
    q = np.asarray(q, float)
    T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
    for i, (d, a, alpha) in enumerate(GENERIC_ARM_DH):
        c, s = np.cos(q[..., i]), np.sin(q[..., i])
        ca, sa = np.cos(alpha), np.sin(alpha)
        A = np.zeros(q.shape[:-1] + (4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 2], A[..., 0, 3] = c, -s * ca, s * sa, a * c
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2], A[..., 1, 3] = s, c * ca, -c * sa, a * s
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, d
        A[..., 3, 3] = 1.0
        T = T @ A
    return T


@dataclass
class FlangeSimulationConfig:
    """A generic arm that reports its flange pose (contract §8), with known truth.

    The reported flange pose is ``G_true · exp(−η^)``, ``η = (v, w)`` in the flange frame with
    ``σ`` per axis ``robot_translation_mm`` and ``robot_rotation_rad`` (default 0.5 mm, 0.02°):
    what :mod:`calib_core.identification.robot_noise` estimates. Camera noise as
    :class:`SimulationConfig`'s."""

    n_poses: int = 30
    seed: int = 0
    lateral_mm: float = 0.1
    depth_mm: float = 0.3
    robot_translation_mm: float = 0.5
    robot_rotation_rad: float = float(np.deg2rad(0.02))
    rows: int = 6
    cols: int = 9
    square_mm: float = 20.0
    T_b: Array = field(default_factory=lambda: se3.exp_se3(GENERIC_T_B_XI))
    view: ViewLimits = field(default_factory=ViewLimits)


@dataclass
class FlangeSimulatedData:
    measurements: dict  # a measurement file with T_base_flange poses, JSON-ready
    truth: dict
    q: Array  # (P, 6) the arm's joints, rad
    T_base_flange_true: Array  # (P, 4, 4)
    T_base_flange_reported: Array  # (P, 4, 4), what the file holds
    T_camera_platform: Array  # (P, 4, 4), true
    T_a: Array
    T_b: Array


def simulate_flange(cfg: FlangeSimulationConfig) -> FlangeSimulatedData:
    """Flange poses of the generic arm with the board in the camera's view, reported with the
    robot's noise; corners with the camera's. The camera is placed so that it sees the board
    frontally at the arm's home pose; poses are drawn uniformly within ± the spread around it."""
    if cfg.n_poses < 1:
        raise InputError(f"--poses must be at least 1, got {cfg.n_poses}")
    if min(cfg.lateral_mm, cfg.depth_mm, cfg.robot_translation_mm, cfg.robot_rotation_rad) < 0:
        raise InputError("noise sigmas must be non-negative")
    rng = np.random.default_rng(cfg.seed)
    raw_robot = {"pattern": {"rows": cfg.rows, "cols": cfg.cols, "square_mm": cfg.square_mm}}
    pattern = pattern_grid(cfg.rows, cfg.cols, cfg.square_mm)
    board = HybridRobot(None, None, pattern, cfg.rows, cfg.cols)
    T_a = se3.exp_se3(GENERIC_CAMERA_XI) @ se3.inverse(generic_arm_forward(GENERIC_ARM_HOME) @ cfg.T_b)
    qs, have = [], 0
    for _ in range(200):
        q = GENERIC_ARM_HOME + rng.uniform(-1, 1, size=(512, 6)) * GENERIC_ARM_SPREAD
        ok = visible(board, T_a @ generic_arm_forward(q) @ cfg.T_b, cfg.view)
        qs.append(q[ok])
        have += int(ok.sum())
        if have >= cfg.n_poses:
            break
    if have < cfg.n_poses:
        raise InputError("could not find enough poses that show the chessboard to the camera")
    q = np.concatenate(qs)[: cfg.n_poses]
    G_true = generic_arm_forward(q)
    T = T_a @ G_true @ cfg.T_b
    pts = board.pattern_in_camera(T)
    noisy = pts + ray_noise(pts, cfg.lateral_mm, cfg.depth_mm, rng)
    eta = rng.normal(size=(len(q), 6)) * np.repeat([cfg.robot_translation_mm, cfg.robot_rotation_rad], 3)
    G_reported = G_true @ se3.exp_se3(-eta)
    poses = [{"T_base_flange": G.tolist(), "points_camera": c.tolist()} for G, c in zip(G_reported, noisy, strict=True)]
    meas = measurements_to_json(raw_robot, poses)
    truth = {
        "format": TRUTH_FORMAT,
        "T_a": T_a.tolist(),
        "T_b": cfg.T_b.tolist(),
        "xi_a": se3.log_se3(T_a).tolist(),
        "xi_b": se3.log_se3(cfg.T_b).tolist(),
        "noise": {
            "lateral_mm": cfg.lateral_mm,
            "depth_mm": cfg.depth_mm,
            "model": "ray+robot",
            "robot_translation_mm": cfg.robot_translation_mm,
            "robot_rotation_rad": cfg.robot_rotation_rad,
        },
        "robot": "generic 6-DOF arm (UR5-like DH), flange poses reported with noise",
        "seed": cfg.seed,
        "q": q.tolist(),
        "T_base_flange": G_true.tolist(),
        "T_camera_platform": T.tolist(),
    }
    return FlangeSimulatedData(meas, truth, q, G_true, G_reported, T, T_a, cfg.T_b)


def occluder_polygon(spec, rng: np.random.Generator) -> Array:
    """A "hand" over a ChArUco board (:class:`calib_core.vision.charuco.CharucoSpec`): a quadrilateral
    (4, 2) in board mm (platform frame, z = 0) reaching in from one random edge over 15–40 % of the
    board, its inner edge slanted; it extends past the board's outline."""
    hx, hy = spec.cols * spec.square_mm / 2, spec.rows * spec.square_mm / 2
    side = int(rng.integers(4))
    along, across = (hx, hy) if side < 2 else (hy, hx)  # half extents along and across the edge
    depth = 2 * across * rng.uniform(0.15, 0.4, size=2)  # how far in, at either end of the edge
    ends = np.array([-along - 5, along + 5])
    inner = -across - 5 + np.array([depth[0] + 5, depth[1] + 5])
    quad = np.array([[ends[0], -across - 5], [ends[1], -across - 5], [ends[1], inner[1]], [ends[0], inner[0]]])
    if side % 2 == 1:  # from the +y (or +x) edge instead
        quad[:, 1] *= -1
    return quad if side < 2 else quad[:, ::-1].copy()


def hidden_by(spec, polygon: Array, margin_mm: float) -> Array:
    """(N,) bool: the board's corners inside ``polygon`` or within ``margin_mm`` of it (board mm)."""
    import cv2

    pts = spec.points()[:, :2]
    poly = np.asarray(polygon, np.float32).reshape(-1, 1, 2)
    d = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in pts])
    return d > -margin_mm


def _occlude(robot: HybridRobot, poses: list[dict], noisy: Array, cfg: SimulationConfig) -> list:
    """Cover part of the board in a fraction ``cfg.occlusion`` of the poses: their points become the
    corners left visible, with ``ids`` (contract §7). Its own random stream: the rest of the data set
    is the one without occlusion."""
    from .vision.charuco import corner_set_problem

    spec = robot.charuco
    if spec is None:
        raise InputError("occlusion needs a ChArUco board (its corners are identified by id)")
    if not 0 <= cfg.occlusion <= 1:
        raise InputError(f"occlusion is a probability, got {cfg.occlusion}")
    rng = np.random.default_rng([cfg.seed, 0x0CC1])
    out: list = []
    for i, pose in enumerate(poses):
        if rng.uniform() >= cfg.occlusion:
            out.append(None)
            continue
        poly = occluder_polygon(spec, rng)
        # A corner next to the occluder loses its marker neighbours: count it hidden (half a square).
        keep = np.flatnonzero(~hidden_by(spec, poly, 0.5 * spec.square_mm))
        if corner_set_problem(spec, keep):
            out.append(None)
            continue
        pose["points_camera"] = noisy[i][keep].tolist()
        pose["ids"] = keep.tolist()
        out.append(poly)
    return out
