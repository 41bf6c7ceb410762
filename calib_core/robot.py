"""The hybrid robot: serial arm, triglide and chessboard, and its forward model (seed Eq. 4).

``T_camera_platform = T_a · F_serial(q) · T_b · F_parallel(p)`` (contract §1), with ``T_a`` the
serial base in the camera frame and ``T_b`` the parallel base in the flange frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from . import se3
from .se3 import Array
from .serial import SerialArm
from .triglide import Triglide

if TYPE_CHECKING:
    from .vision.charuco import CharucoSpec


@dataclass(frozen=True)
class HybridRobot:
    """Serial arm + triglide + the chessboard's inner corners ``pattern`` (N, 3), platform frame.

    ``serial`` and ``parallel`` are None for a robot known only by the flange poses its controller
    reports (contract §8): ``T_camera_platform = T_a · T_base_flange · T_b``."""

    serial: SerialArm | None
    parallel: Triglide | None
    pattern: Array
    pattern_rows: int | None = None
    pattern_cols: int | None = None
    tool_point: Array = field(default_factory=lambda: np.zeros(3))  # platform frame, mm
    charuco: CharucoSpec | None = None  # a ChArUco board (contract §7); None: a chessboard
    printed_face: str = "-z"  # the platform side the board is printed on (contract §7): "-z" or "+z"

    def check(self, q_serial: ArrayLike, q_parallel: ArrayLike) -> None:
        """Raise :class:`~calib_core.errors.ReachError` if any pose is off limits or unreachable."""
        self.serial.check_limits(q_serial)
        self.parallel.platform_position(q_parallel)

    def parallel_base_to_camera(self, q_serial: ArrayLike, T_a: Array, T_b: Array) -> Array:
        """``T_camera_parallelbase = T_a F_serial(q) T_b``, ``(..., n) -> (..., 4, 4)``."""
        return T_a @ self.serial.forward_kinematics(q_serial) @ T_b

    def forward(self, q_serial: ArrayLike, q_parallel: ArrayLike, T_a: Array, T_b: Array) -> Array:
        """``T_0^4 = T_a F_serial(q) T_b F_parallel(p)`` (seed Eq. 4): platform in camera, (..., 4, 4)."""
        return self.parallel_base_to_camera(q_serial, T_a, T_b) @ self.parallel.forward_kinematics(q_parallel)

    def tool_in_camera(self, q_serial: ArrayLike, q_parallel: ArrayLike, T_a: Array, T_b: Array) -> Array:
        """The tool point in the camera frame (..., 3), mm."""
        T = self.forward(q_serial, q_parallel, T_a, T_b)
        return T[..., :3, :3] @ self.tool_point + T[..., :3, 3]

    def pattern_in_camera(self, T_camera_platform: Array) -> Array:
        """The chessboard corners (..., N, 3) in the camera frame for platform poses (..., 4, 4)."""
        R, t = T_camera_platform[..., :3, :3], T_camera_platform[..., :3, 3]
        # A batched matmul, ~3× faster than the equivalent einsum (the capture planner calls
        # this for ~17 000 candidate poses per plan).
        return np.swapaxes(R @ self.pattern.T, -1, -2) + t[..., None, :]


def pattern_grid(rows: int, cols: int, square_mm: float) -> Array:
    """Inner corners (rows·cols, 3) centred on the platform origin, z = 0, row-major, x along columns."""
    x = (np.arange(cols) - (cols - 1) / 2) * square_mm
    y = (np.arange(rows) - (rows - 1) / 2) * square_mm
    X, Y = np.meshgrid(x, y)
    return np.stack([X.ravel(), Y.ravel(), np.zeros(rows * cols)], axis=1)


def twist_of(T: Array) -> Array:
    """Twist coordinates ``(v, w)`` of a pose, as the seed's Table 1 lists them. ``(6,)``."""
    return se3.log_se3(T)
