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
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import se3
from .errors import InputError
from .formats import TRUTH_FORMAT, NoiseModel, measurements_to_json
from .robot import HybridRobot
from .se3 import Array
from .workspace import ViewLimits, sample_poses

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
