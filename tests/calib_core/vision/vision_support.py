"""Helpers shared by the vision front end's tests (poses, true projections, the CLI).

Conventions as in the code under test: mm, rad; ``T`` (4, 4) is ``T_camera_pattern`` (pattern
coordinates ``pattern_grid(rows, cols, square)`` in the left camera's frame, OpenCV axes). A board
is seen when its z axis points away from the camera, so a frontal view has ``R = I``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from calib_core import se3
from calib_core.robot import pattern_grid
from calib_core.vision.camera import StereoCamera

ROWS, COLS, SQUARE = 6, 9, 10.0  # the shipped robot's board: 7 × 10 squares
PATTERN = pattern_grid(ROWS, COLS, SQUARE)
N_CORNERS = ROWS * COLS

_SCRIPT = Path(sys.executable).with_name("hybridcal")
HYBRIDCAL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "calib_core.cli"]
# One BLAS/OpenMP thread per subprocess: several run side by side on two cores.
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}


def rotvec_pose(z, rx=0.0, ry=0.0, x=0.0, y=0.0, rz=0.0) -> np.ndarray:
    """``T_camera_platform``: rotation vector (rx, ry, rz) rad, translation (x, y, z) mm."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([rx, ry, rz], float))[0]
    T[:3, 3] = [x, y, z]
    return T


def board_pose(x: float, y: float, z: float, *, spin: float = 0.0, tilt: float = 0.0, tilt_axis: float = 0.0):
    """``T_camera_pattern``: the board spun by ``spin`` about its normal, then tilted by ``tilt``
    about the in-plane axis at angle ``tilt_axis`` (rad), its origin at (x, y, z) mm."""
    T = np.eye(4)
    R_tilt = cv2.Rodrigues(np.array([tilt * np.cos(tilt_axis), tilt * np.sin(tilt_axis), 0.0]))[0]
    R_spin = cv2.Rodrigues(np.array([0.0, 0.0, spin]))[0]
    T[:3, :3] = R_tilt @ R_spin
    T[:3, 3] = [x, y, z]
    return T


def corners_in_camera(T: np.ndarray) -> np.ndarray:
    """The true inner corners (N, 3), camera frame, pattern order."""
    return PATTERN @ T[:3, :3].T + T[:3, 3]


def truth_px(camera: StereoCamera, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixels (N, 2) of the true corners in the left and right images, pattern order."""
    return camera.project(corners_in_camera(T))


def in_both(camera: StereoCamera, T: np.ndarray, margin: float = 30.0) -> bool:
    """Every corner at least ``margin`` px inside both images (and in front of both cameras)."""
    X = corners_in_camera(T)
    if (X[:, 2] <= 0).any() or (camera.to_right(X)[:, 2] <= 0).any():
        return False
    left, right = camera.project(X)
    return bool(camera.in_image(left, margin).all() and camera.in_image(right, margin).all())


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation of the board origin mm, rotation angle rad) between two poses."""
    D = np.linalg.inv(T_true) @ T_est
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(np.linalg.norm(se3.log_se3(D)[3:]))


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def run_cli(args: list[str], cwd: Path, timeout: float = 180) -> subprocess.CompletedProcess:
    """The real console script as a subprocess."""
    return subprocess.run(
        [*HYBRIDCAL, *map(str, args)], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout, check=False
    )


def assert_one_line_error(proc: subprocess.CompletedProcess, what: str = "") -> str:
    """Exit non-zero, exactly one line on stderr, no traceback (contract §5); returns that line."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0, f"{what}: exit 0, stderr {proc.stderr!r}"
    assert "Traceback" not in proc.stderr, f"{what}: traceback on stderr:\n{proc.stderr}"
    assert len(lines) == 1, f"{what}: expected one line on stderr, got {len(lines)}:\n{proc.stderr}"
    assert lines[0].startswith("hybridcal: error: "), f"{what}: {lines[0]!r}"
    return lines[0]
