"""Where the robot can show the chessboard to the camera: view limits, visibility, pose sampling.

One home for what the simulator, the data generator and the service's capture planner share:

- :class:`ViewLimits` — the board is *visible* when every corner is inside a field of view and a
  depth range, the board faces the camera within a tilt, and (with a stereo camera) every corner
  projects into both images a margin away from their borders;
- :func:`visible` — that test for many platform poses at once;
- :func:`sample_poses` — joint values drawn uniformly within the joint limits and the triglide's
  stroke, kept when the board is visible;
- :func:`path_in_view` — whether the board stays visible along straight joint-space paths (the
  path the robot takes to a planned pose);
- :data:`TRACKABLE_VIEW` — the limits for a robot that moves on its own while tracked (capture
  planning, the simulator's home pose).

Frames and units as everywhere: platform poses ``T_camera_platform`` (…, 4, 4) in the camera
frame, mm and rad.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .robot import HybridRobot
from .se3 import Array

if TYPE_CHECKING:  # only for the annotation: keep OpenCV out of the import of this module
    from .vision.camera import StereoCamera


@dataclass(frozen=True)
class ViewLimits:
    """When the camera sees the whole board. Lengths in mm, angles as the names say."""

    field_of_view: tuple[float, float] = (0.5, 0.4)  # max |x/z|, |y/z| of every corner
    depth_range_mm: tuple[float, float] = (300.0, 2000.0)
    max_tilt_deg: float = 60.0  # between the board's normal and the line of sight
    stereo: StereoCamera | None = None  # if set, every corner must also be inside both of its images
    image_margin_px: float = 20.0  # … at least this far from the border (room for a corner detector)

    def seen_by(self, stereo: StereoCamera | None) -> ViewLimits:
        """The same limits for the images of ``stereo``."""
        return replace(self, stereo=stereo)


TRACKABLE_VIEW = ViewLimits(image_margin_px=80.0, depth_range_mm=(500.0, 1300.0), max_tilt_deg=40.0)
"""Where the robot keeps the board when it moves on its own (home, planned poses and the paths to
them): well inside both images (the estimate of ``T_a``, ``T_b`` may be ~100 mm off before the
first solve), near enough and frontal enough for squares of ≳ 8 px, which the tracker finds
reliably (tilted 50° at 1.5 m, squares of ~5 px failed about 1 frame in 400). Combine with the
camera: ``TRACKABLE_VIEW.seen_by(stereo)``."""

IN_IMAGES = ViewLimits(image_margin_px=5.0)
"""The board anywhere inside both images (the simulated camera draws it only then)."""


def visible(robot: HybridRobot, T_camera_platform: Array, view: ViewLimits) -> Array:
    """Whether each platform pose (P, 4, 4) shows the whole board to the camera, facing it; (P,)."""
    pts = robot.pattern_in_camera(T_camera_platform)  # (P, N, 3)
    z = pts[..., 2]
    fx, fy = view.field_of_view
    in_view = (
        (z > view.depth_range_mm[0]).all(-1)
        & (z < view.depth_range_mm[1]).all(-1)
        & (np.abs(pts[..., 0] / z) < fx).all(-1)
        & (np.abs(pts[..., 1] / z) < fy).all(-1)
    )
    # OpenCV's pattern convention: the printed side faces the platform's −z, so a camera sees the
    # board when the platform's z axis points away from it (T_camera_platform ≈ I when frontal);
    # a board printed on the +z face (contract §7) is seen when it points towards the camera.
    normal = T_camera_platform[:, :3, 2] * (1.0 if robot.printed_face == "-z" else -1.0)
    line_of_sight = T_camera_platform[:, :3, 3] / np.linalg.norm(T_camera_platform[:, :3, 3], axis=1, keepdims=True)
    facing = np.sum(normal * line_of_sight, axis=1) > np.cos(np.deg2rad(view.max_tilt_deg))
    ok = in_view & facing
    if view.stereo is not None:
        ok &= _in_both_images(pts, ok, view.stereo, view.image_margin_px)
    return ok


def _in_both_images(pts: Array, candidates: Array, stereo: StereoCamera, margin: float) -> Array:
    """Whether all corners (P, N, 3) project (with distortion) inside both images, ``margin`` px in.

    Only ``candidates`` (P,) are projected: they are in front of the left camera, and
    ``projectPoints`` of a point behind a camera returns a meaningless pixel. The right camera's
    depth is checked too, for rigs with a large baseline or toe-in.
    """
    out = np.zeros(len(pts), dtype=bool)
    idx = np.flatnonzero(candidates)
    if idx.size == 0:
        return out
    X = pts[idx].reshape(-1, 3)
    left, right = stereo.project(X)
    inside = stereo.in_image(left, margin) & stereo.in_image(right, margin) & (stereo.to_right(X)[:, 2] > 0)
    out[idx] = inside.reshape(len(idx), -1).all(axis=1)
    return out


def sample_poses(
    robot: HybridRobot, n: int, *, view: ViewLimits, T_a: Array, T_b: Array, rng: np.random.Generator
) -> tuple[Array, Array]:
    """``n`` visible joint configurations ``(q_serial (n, dof), q_parallel (n, 3))``, drawn uniformly
    within the joint limits and the stroke; :class:`InputError` if too few can be found."""
    lim = robot.serial.limits
    lo, hi = robot.parallel.stroke
    qs, qp = [], []
    have = 0
    for _ in range(1000):
        batch = 512
        q = rng.uniform(lim[:, 0], lim[:, 1], size=(batch, len(lim)))
        p = rng.uniform(lo, hi, size=(batch, 3))
        ok = visible(robot, robot.forward(q, p, T_a, T_b), view)
        qs.append(q[ok])
        qp.append(p[ok])
        have += int(ok.sum())
        if have >= n:
            break
    if have < n:
        raise InputError("could not find enough poses that show the chessboard to the camera")
    return np.concatenate(qs)[:n], np.concatenate(qp)[:n]


def path_in_view(
    robot: HybridRobot,
    current: tuple[ArrayLike, ArrayLike],
    q_serial: Array,
    q_parallel: Array,
    *,
    view: ViewLimits,
    T_a: Array,
    T_b: Array,
    steps: int = 12,
) -> Array:
    """Whether the board stays visible along each straight joint path ``current → (q_serial[i],
    q_parallel[i])`` (C, dof), (C, 3), checked at ``steps − 1`` points between the ends; (C,)."""
    q0, p0 = (np.asarray(v, float) for v in current)
    ok = np.ones(len(q_serial), bool)
    for f in np.linspace(0.0, 1.0, steps + 1)[1:-1]:
        q, p = q0 + f * (q_serial - q0), p0 + f * (q_parallel - p0)
        ok &= visible(robot, robot.forward(q, p, T_a, T_b), view)
    return ok
