"""What the three parts share: the board, poses and their errors, and the statistics of timed calls.

Units: mm and rad, image coordinates in px. ``T`` (4, 4) is the board's (the platform's) frame in the
left camera's frame, its origin at the board's centre.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from calib_core import se3
from calib_core.robot import pattern_grid
from calib_core.vision.camera import StereoCamera

import common  # benchmarks/common.py (the entry point's folder is on sys.path)

Array = np.ndarray
Log = Callable[[str], None]  # where the parts report their progress (stderr)

ROWS, COLS, SQUARE = 6, 9, 10.0  # the shipped robot's board: 7 × 10 squares of 10 mm
PATTERN = pattern_grid(ROWS, COLS, SQUARE)
TAU = 2 * np.pi


def ms_stats(seconds: list[float]) -> dict:
    """Median, 10/90 % quantiles and mean (ms) of wall times (s), and the fps of the median."""
    if not seconds:  # an empty set has no mean_ms key (as the results have always recorded it)
        return {"n": 0, "median_ms": float("nan"), "p10_ms": float("nan"), "p90_ms": float("nan"), "fps": 0.0}
    st = common.summary(seconds, ("n", "median", "p10", "p90", "mean"), scale=1e3)
    return st | {"fps": 1e3 / st["median_ms"]}


def rms(values: Array | list[float]) -> float:
    """Root mean square (in the values' unit); NaN when there are none."""
    a = np.asarray(values, float)
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def pose(rvec: Array | list[float], t: Array | list[float]) -> Array:
    """``T`` (4, 4) from a rotation vector (rad) and a translation (mm)."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = t
    return T


def pose_error(T_est: Array, T_true: Array) -> tuple[float, float]:
    """Translation error (mm, of the platform origin = board centre) and rotation angle (rad)."""
    trans = float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))
    rot = float(se3.rotation_angle(T_est[:3, :3] @ T_true[:3, :3].T))
    return trans, rot


def corners_in_camera(T: Array) -> Array:
    """The board's corners (N, 3) in the camera frame (mm) at pose ``T``."""
    return PATTERN @ T[:3, :3].T + T[:3, 3]


def image_margin(camera: StereoCamera, T: Array) -> float:
    """Smallest distance (px) of a projected corner from an image border, over both images."""
    left, right = camera.project(corners_in_camera(T))
    w, h = camera.image_size
    p = np.vstack([left, right])
    return float(min(p[:, 0].min(), p[:, 1].min(), (w - 1 - p[:, 0]).min(), (h - 1 - p[:, 1]).min()))


def random_visible_pose(camera: StereoCamera, rng: np.random.Generator, margin_px: float = 30.0) -> Array:
    """Board 700–1300 mm deep, tilted ≤ 45° from its line of sight, any spin, whole in both images."""
    while True:
        z = rng.uniform(700.0, 1300.0)
        t = np.array([rng.uniform(-150.0, 350.0) * z / 1000, rng.uniform(-250.0, 250.0) * z / 1000, z])
        los = t / np.linalg.norm(t)
        axis = np.cross([0.0, 0.0, 1.0], los)
        R_face = cv2.Rodrigues(axis / max(np.linalg.norm(axis), 1e-12) * np.arccos(los[2]))[0]
        tilt, phi, spin = rng.uniform(0, np.radians(45.0)), rng.uniform(0, TAU), rng.uniform(-np.pi, np.pi)
        R = R_face @ cv2.Rodrigues(tilt * np.array([np.cos(phi), np.sin(phi), 0.0]))[0]
        R = R @ cv2.Rodrigues(np.array([0.0, 0.0, spin]))[0]
        T = se3.make_transform(R, t)
        if image_margin(camera, T) >= margin_px:
            return T
