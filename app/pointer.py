"""The simulated tracked pointer: a stylus carrying a ChArUco board, seen by the simulated stereo rig.

:class:`SimulatedPointer` holds the pointer's true pose ``T_camera_pointer`` (the board's pattern
frame in the camera frame, :mod:`calib_core.anatomy.pointer`) and its true tip offset (the
nominal one of the tool's drawing plus a small manufacturing error, which only a pivot
calibration finds). It renders stereo pairs of the board through the project's renderer with the
simulated camera's optics and sensor noise (:class:`calib_core.vision.render.LiveRenderer`, as
the platform's images are rendered, with fresh noise over the board in every frame so that
frames are independent as a real sensor's are), so the pointer is measured by the real ChArUco
front end on real pixels. The pointer's board is rendered alone (the platform's images and the
tracking worker are untouched): the two boards use different ArUco dictionaries anyway.
"""

from __future__ import annotations

import threading

import numpy as np

from calib_core import se3
from calib_core.anatomy.pointer import PointerTool, default_pointer_tool
from calib_core.se3 import Array
from calib_core.vision.camera import StereoCamera
from calib_core.vision.render import LiveRenderer, charuco_texture

TIP_ERROR_MM = np.array([-0.8, 0.35, 1.6])
"""The simulated pointer's true tip minus the drawing's (pointer frame, mm): a bent or
re-seated tip. Digitising with the nominal offset would be off by about this much."""

TOUCH_TILT_DEG = 30.0  # largest tilt of the board away from facing the camera when touching
PIVOT_CONE_DEG = 25.0  # largest swing of the shaft about the pivot
VISIBLE_MARGIN_PX = 20.0  # every corner this far inside both images counts as in view
SHAFT_MARGIN_PX = 160.0  # the board held this far inside the images leaves room to tilt and pivot


class _FreshNoiseRenderer(LiveRenderer):
    """:class:`LiveRenderer` drawing fresh sensor noise over the board's window in every frame
    instead of from its noise bank: the digitised points average frames, and their statistics
    (tests, the benchmark) need frames whose noise is independent."""

    def _noise(self, shape, *, fresh: bool = False):
        return super()._noise(shape, fresh=True)


class SimulatedPointer:
    """The pointer in the simulated operating room: its true pose, and what the stereo rig sees of it."""

    def __init__(
        self,
        camera: StereoCamera,
        tool: PointerTool | None = None,
        *,
        tip_offset_mm: Array | None = None,
        seed: int = 11,
    ):
        self.camera = camera
        self.tool = tool or default_pointer_tool()
        self.tip_offset_mm = (
            self.tool.tip_offset_mm + TIP_ERROR_MM if tip_offset_mm is None else np.asarray(tip_offset_mm, float)
        )
        self._renderer = _FreshNoiseRenderer(camera, 0, 0, 0.0, seed=seed, texture=charuco_texture(self.tool.spec))
        self._lock = threading.Lock()  # the renderer's generator and caches are not thread-safe
        self.rng = np.random.default_rng(seed + 1)
        # At rest: tip 800 mm in front of the camera (where the simulated patient lies).
        self.T_camera_pointer = self.pose_touching(np.array([0.0, 0.0, 800.0]))

    # ----------------------------------------------------------------------- geometry
    @property
    def tip_camera_mm(self) -> Array:
        """The true tip (3,), camera frame, mm."""
        T = self.T_camera_pointer
        return T[:3, :3] @ self.tip_offset_mm + T[:3, 3]

    def _facing(self, point: Array, shaft_angle: float) -> Array:
        """A rotation (3, 3) of the pointer frame: the board's normal (+z, away from the printed
        face) along the line of sight to ``point``, the shaft (board centre → tip) across it at
        ``shaft_angle`` (rad) from the image's +y (down) — the board held above the tip."""
        z = point / np.linalg.norm(point)
        down = np.array([np.sin(shaft_angle), np.cos(shaft_angle), 0.0])
        d = down - (down @ z) * z
        d /= np.linalg.norm(d)
        u = self.tip_offset_mm / np.linalg.norm(self.tip_offset_mm)  # the shaft in the pointer frame
        # R u = d and R e_z = z: build both frames' bases (u's component across e_z, e_z) and map.
        u_across = u - u[2] * np.array([0.0, 0.0, 1.0])
        u_across /= np.linalg.norm(u_across)
        src = np.column_stack([u_across, np.cross([0.0, 0.0, 1.0], u_across), [0.0, 0.0, 1.0]])
        dst = np.column_stack([d, np.cross(z, d), z])
        return dst @ src.T

    def _margin_px(self, T: Array) -> float:
        """The least distance (px) of the board's outer corners from the border of either image
        (negative outside, −inf behind a camera)."""
        X = self.tool.spec.points() @ T[:3, :3].T + T[:3, 3]
        if (X[:, 2] <= 0).any() or (self.camera.to_right(X)[:, 2] <= 0).any():
            return -np.inf
        w, h = self.camera.image_size
        worst = np.inf
        for px in self.camera.project(X):
            worst = min(worst, float(np.min(np.concatenate([px[:, 0], px[:, 1], w - 1 - px[:, 0], h - 1 - px[:, 1]]))))
        return worst

    def _shaft_angle(self, point: Array) -> float:
        """The shaft's direction in the image (rad from straight down) for a tip at ``point``:
        straight down (the board above the tip) unless that puts the board near the images'
        border, then the nearest of eight directions that keeps it well inside (a surgeon holds the
        pointer so that the camera sees it)."""
        candidates = np.deg2rad([0.0, 45.0, -45.0, 90.0, -90.0, 135.0, -135.0, 180.0])
        margins = [self._margin_px(self._placed(self._facing(point, a), point)) for a in candidates]
        for a, m in zip(candidates, margins, strict=True):
            if m >= SHAFT_MARGIN_PX:
                return float(a)
        return float(candidates[int(np.argmax(margins))])

    def _placed(self, R: Array, tip: Array) -> Array:
        """``T_camera_pointer`` with rotation ``R`` whose tip is at ``tip`` (camera frame)."""
        return se3.make_transform(R, tip - R @ self.tip_offset_mm)

    def pose_touching(self, point_camera_mm: Array, rng: np.random.Generator | None = None) -> Array:
        """A plausible pose with the tip on ``point_camera_mm``: the board facing the camera, the
        shaft within ±35° in the image of :meth:`_shaft_angle`'s direction (down, where the board
        stays in view), tilted by up to :data:`TOUCH_TILT_DEG` about a random axis through the tip.
        With ``rng`` None: untilted, the shaft along that direction. A few draws are tried for one
        that keeps every corner in both images (a point out of view keeps its last draw: the board
        is then not seen)."""
        p = np.asarray(point_camera_mm, dtype=float)
        if rng is None:
            return self._placed(self._facing(p, self._shaft_angle(p)), p)
        T, base = None, self._shaft_angle(p)
        for _ in range(8):
            R0 = self._facing(p, base + np.deg2rad(rng.uniform(-35.0, 35.0)))
            axis_angle = rng.uniform(0, 2 * np.pi)
            tilt = np.deg2rad(TOUCH_TILT_DEG) * np.sqrt(rng.uniform())  # uniform over the tilt disc
            w = tilt * (np.cos(axis_angle) * R0[:, 0] + np.sin(axis_angle) * R0[:, 1])
            T = self._placed(se3.exp_so3(w) @ R0, p)
            if self.in_view(T):
                break
        return T

    def touch(self, point_camera_mm: Array, rng: np.random.Generator | None = None) -> Array:
        """Put the tip on ``point_camera_mm`` (:meth:`pose_touching`; the pointer's own generator
        when ``rng`` is None) and return the new ``T_camera_pointer``."""
        T = self.pose_touching(point_camera_mm, self.rng if rng is None else rng)
        with self._lock:
            self.T_camera_pointer = T
        return T

    def pivot_poses(self, pivot_point: Array, k: int, rng: np.random.Generator | None = None) -> Array:
        """``k`` poses (k, 4, 4) with the tip on ``pivot_point`` (camera frame): the shaft swung
        about it over a cone of :data:`PIVOT_CONE_DEG` (swing directions spread round the cone,
        swing angles up to the cone's), turned ±10° about itself, the board facing the camera."""
        rng = self.rng if rng is None else rng
        p = np.asarray(pivot_point, dtype=float)
        R0 = self._facing(p, self._shaft_angle(p))
        shaft = R0 @ (self.tip_offset_mm / np.linalg.norm(self.tip_offset_mm))
        a = np.cross(shaft, R0[:, 2])
        a /= np.linalg.norm(a)
        b = np.cross(shaft, a)
        out = np.empty((k, 4, 4))
        phase = rng.uniform(0, 2 * np.pi)
        for i in range(k):
            phi = phase + 2 * np.pi * i / k + rng.uniform(-0.2, 0.2)
            swing = np.deg2rad(PIVOT_CONE_DEG) * rng.uniform(0.4, 1.0)
            twist = np.deg2rad(rng.uniform(-10.0, 10.0))
            w = swing * (np.cos(phi) * a + np.sin(phi) * b) + twist * shaft
            out[i] = self._placed(se3.exp_so3(w) @ R0, p)
        return out

    def set_pose(self, T_camera_pointer: Array) -> None:
        with self._lock:
            self.T_camera_pointer = np.array(T_camera_pointer, dtype=float)

    def in_view(self, T_camera_pointer: Array, margin_px: float = VISIBLE_MARGIN_PX) -> bool:
        """Every corner of the board in front of both cameras and ``margin_px`` inside both images."""
        return self._margin_px(np.asarray(T_camera_pointer, dtype=float)) >= margin_px

    # ----------------------------------------------------------------------- images
    def render(self, T_camera_pointer: Array) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` uint8 images of the board at ``T_camera_pointer`` (fresh noise)."""
        with self._lock:
            return self._renderer.render_pair(np.asarray(T_camera_pointer, dtype=float))

    def pair(self) -> tuple[np.ndarray, np.ndarray]:
        """The stereo pair of the pointer where it is now."""
        return self.render(self.T_camera_pointer)
