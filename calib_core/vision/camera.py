"""The stereo camera model (contract §4): intrinsics, distortion, and the pose of the right camera.

The camera (global) frame is the left camera's, OpenCV axes (x right, y down, z forward); the
right camera sees ``x_right = R · x_left + T`` (T in mm), as ``cv2.stereoCalibrate`` returns them.
Pixel coordinates are OpenCV's: (0, 0) is the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..se3 import Array

_KEYS = ("image_width", "image_height", "M1", "D1", "M2", "D2", "R", "T")


NUMPY_PROJECTION_MIN_POINTS = 300  # below it cv2.projectPoints is cheaper (measured)


def project_distorted(points: Array, M: Array, D: Array) -> Array:
    """Distorted pixels (N, 2) of points (N, 3) in one camera's frame: ``cv2.projectPoints``'s model.

    OpenCV's distortion model with 4, 5, 8 or 12 coefficients (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4]]]),
    ``fx``, ``fy``, ``cx``, ``cy`` of ``M`` (like OpenCV, no skew), and ``1/Z`` taken as 1 at Z = 0.
    In numpy because the Python binding of ``projectPoints`` always computes its (2N × 15)
    Jacobian too: ~0.5 µs a point, 3/4 of a capture plan's time over 400 candidate poses; numpy
    is ~20× faster there (21 600 points) and agrees to ~1e-9 px (tests/calib_core/vision/
    test_camera.py). Below ~300 points numpy's fixed cost loses (54 corners: ~60 µs against
    ~19 µs), so small batches (tracking's) and the tilted model (14 coefficients) go to OpenCV.
    """
    D = np.asarray(D, dtype=float).ravel()
    if len(D) not in (4, 5, 8, 12) or len(points) < NUMPY_PROJECTION_MIN_POINTS:
        px, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), M, D)
        return px.reshape(-1, 2)
    k = np.zeros(12)
    k[: len(D)] = D
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = k
    Z = points[:, 2]
    inv_z = np.divide(1.0, Z, out=np.ones_like(Z), where=Z != 0)
    x, y = points[:, 0] * inv_z, points[:, 1] * inv_z
    r2 = x * x + y * y
    r4, r6 = r2 * r2, r2 * r2 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xy2 = 2 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
    yd = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2 + s3 * r2 + s4 * r4
    return np.stack([M[0, 0] * xd + M[0, 2], M[1, 1] * yd + M[1, 2]], axis=1)


@dataclass(frozen=True)
class StereoCamera:
    """A calibrated stereo pair. ``M*`` (3, 3) intrinsics, ``D*`` (k,) OpenCV distortion."""

    image_size: tuple[int, int]  # (width, height), pixels
    M1: Array
    D1: Array
    M2: Array
    D2: Array
    R: Array  # (3, 3) rotation left → right
    T: Array  # (3,) mm, left → right

    # ------------------------------------------------------------------ construction and files
    @staticmethod
    def from_arrays(image_size, M1, D1, M2, D2, R, T) -> StereoCamera:
        """Validated construction: shapes, finiteness, positive focal lengths, a rotation R."""
        w, h = (int(v) for v in image_size)
        if w <= 0 or h <= 0:
            raise InputError(f"stereo camera: image size must be positive, got {w}×{h}")
        arrays = {}
        for name, value, shape in (("M1", M1, (3, 3)), ("M2", M2, (3, 3)), ("R", R, (3, 3))):
            a = np.asarray(value, dtype=float)
            if a.shape != shape:
                raise InputError(f"stereo camera: {name} must be 3×3, got shape {a.shape}")
            arrays[name] = a
        for name, value in (("D1", D1), ("D2", D2)):
            a = np.asarray(value, dtype=float).ravel()
            if a.size not in (4, 5, 8, 12, 14):
                raise InputError(f"stereo camera: {name} must have 4, 5, 8, 12 or 14 coefficients, got {a.size}")
            arrays[name] = a
        t = np.asarray(T, dtype=float).ravel()
        if t.size != 3:
            raise InputError(f"stereo camera: T must have 3 elements, got {t.size}")
        arrays["T"] = t
        for name, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise InputError(f"stereo camera: {name} contains a non-finite value")
        for name in ("M1", "M2"):
            M = arrays[name]
            if M[0, 0] <= 0 or M[1, 1] <= 0 or not np.allclose(M[2], [0, 0, 1]):
                raise InputError(f"stereo camera: {name} is not an intrinsic matrix (fx, fy > 0, last row 0 0 1)")
        Rm = arrays["R"]
        if not np.allclose(Rm.T @ Rm, np.eye(3), atol=1e-6) or np.linalg.det(Rm) <= 0:
            raise InputError("stereo camera: R is not a rotation matrix")
        if np.linalg.norm(t) < 1e-6:
            raise InputError("stereo camera: the baseline T is zero")
        return StereoCamera((w, h), arrays["M1"], arrays["D1"], arrays["M2"], arrays["D2"], Rm, t)

    @staticmethod
    def load(path: str | Path) -> StereoCamera:
        """Read the contract's OpenCV FileStorage YAML; a clear :class:`InputError` for bad files."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: no such stereo camera file")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError):  # OpenCV 5 wraps its parse error in a SystemError
            raise InputError(f"{path}: not an OpenCV FileStorage file") from None
        try:
            if not fs.isOpened() or not fs.root().isMap():
                raise InputError(f"{path}: not an OpenCV FileStorage file with named entries")
            values = {}
            for key in _KEYS:
                node = fs.getNode(key)
                if node.empty():
                    raise InputError(f"{path}: missing key '{key}'")
                if key.startswith("image_"):
                    if not node.isInt() and not node.isReal():
                        raise InputError(f"{path}: '{key}' is not a number")
                    values[key] = node.real()
                else:
                    values[key] = node.mat() if node.isMap() else None
                    if values[key] is None:
                        raise InputError(f"{path}: '{key}' is not a matrix")
        except cv2.error as exc:  # malformed content OpenCV refuses deep inside
            raise InputError(f"{path}: not a readable stereo camera file ({exc.err})") from None
        finally:
            fs.release()
        try:
            return StereoCamera.from_arrays(
                (values["image_width"], values["image_height"]),
                values["M1"],
                values["D1"],
                values["M2"],
                values["D2"],
                values["R"],
                values["T"],
            )
        except InputError as exc:
            raise InputError(f"{path}: {exc}") from None

    def save(self, path: str | Path) -> None:
        """Write the contract's YAML (atomically: a temporary file, then a rename)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp.yaml")
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        fs.write("image_width", int(self.image_size[0]))
        fs.write("image_height", int(self.image_size[1]))
        for key in ("M1", "M2", "R"):
            fs.write(key, np.asarray(getattr(self, key), dtype=np.float64))
        for key in ("D1", "D2"):
            fs.write(key, np.asarray(getattr(self, key), dtype=np.float64).reshape(1, -1))
        fs.write("T", self.T.reshape(3, 1).astype(np.float64))
        fs.release()
        tmp.replace(path)

    # ------------------------------------------------------------------------- geometry
    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @cached_property
    def projection_matrices(self) -> tuple[Array, Array]:
        """Pinhole ``P1 = M1 [I | 0]``, ``P2 = M2 [R | T]`` (3, 4) for undistorted pixels."""
        P1 = self.M1 @ np.hstack([np.eye(3), np.zeros((3, 1))])
        P2 = self.M2 @ np.hstack([self.R, self.T.reshape(3, 1)])
        return P1, P2

    @cached_property
    def fundamental_matrix(self) -> Array:
        """``F`` (3, 3) with ``x_rᵀ F x_l = 0`` for undistorted pixels."""
        t = self.T
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        E = tx @ self.R
        F = np.linalg.inv(self.M2).T @ E @ np.linalg.inv(self.M1)
        return F / np.linalg.norm(F)

    @cached_property
    def T_right_left(self) -> Array:
        """``[[R, T], [0, 1]]`` (4, 4): left-camera coordinates into the right camera's (read-only)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.T
        T.setflags(write=False)
        return T

    def to_right(self, points_camera: ArrayLike) -> Array:
        """Points (N, 3) from the camera (left) frame into the right camera's frame."""
        return np.asarray(points_camera, dtype=float) @ self.R.T + self.T

    def project(self, points_camera: ArrayLike, *, distort: bool = True) -> tuple[Array, Array]:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) in the left and right images.

        With ``distort=False`` the ideal pinhole projection (undistorted pixels).
        """
        X = np.asarray(points_camera, dtype=float).reshape(-1, 3)
        if distort:
            return project_distorted(X, self.M1, self.D1), project_distorted(self.to_right(X), self.M2, self.D2)
        P1, P2 = self.projection_matrices
        Xh = np.hstack([X, np.ones((len(X), 1))])
        a, b = Xh @ P1.T, Xh @ P2.T
        return a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:]

    def undistort_pixels(self, pixels: ArrayLike, side: str) -> Array:
        """Distorted pixels (N, 2) of one image → ideal (undistorted) pixels (N, 2), same intrinsics."""
        M, D = (self.M1, self.D1) if side == "left" else (self.M2, self.D2)
        pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        return cv2.undistortPoints(pts, M, D, R=None, P=M, criteria=crit).reshape(-1, 2)

    def in_image(self, pixels: ArrayLike, margin: float = 0.0) -> Array:
        """Whether pixels (N, 2) lie inside the image, at least ``margin`` pixels from its border."""
        p = np.asarray(pixels, dtype=float)
        return (
            (p[:, 0] >= margin)
            & (p[:, 1] >= margin)
            & (p[:, 0] <= self.width - 1 - margin)
            & (p[:, 1] <= self.height - 1 - margin)
        )

    @cached_property
    def rectification(self) -> dict:
        """``cv2.stereoRectify`` output (R1, R2, P1, P2, Q) and the remap tables of both images."""
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(
            self.M1, self.D1, self.M2, self.D2, self.image_size, self.R, self.T.reshape(3, 1), alpha=0
        )
        maps = [
            cv2.initUndistortRectifyMap(M, D, Rr, Pr, self.image_size, cv2.CV_32FC1)
            for M, D, Rr, Pr in ((self.M1, self.D1, R1, P1), (self.M2, self.D2, R2, P2))
        ]
        return {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q, "maps": maps}

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified copies of an image pair (epipolar lines become image rows)."""
        (m1x, m1y), (m2x, m2y) = self.rectification["maps"]
        return (
            cv2.remap(left, m1x, m1y, cv2.INTER_LINEAR),
            cv2.remap(right, m2x, m2y, cv2.INTER_LINEAR),
        )

    def undistort_image(self, image: np.ndarray, side: str) -> np.ndarray:
        """An image without lens distortion (same intrinsics)."""
        M, D = (self.M1, self.D1) if side == "left" else (self.M2, self.D2)
        return cv2.undistort(image, M, D)


def default_stereo_camera() -> StereoCamera:
    """The simulator's stereo rig: 1280×960, f = 1800 px, 200 mm baseline, 0.5° toe-in, mild distortion.

    At 1 m, 0.1 px of corner noise gives ≈ 0.06 mm laterally and ≈ 0.4 mm in depth: the
    lateral/depth ratio of the calibration core's simulated point noise.
    """
    w, h = 1280, 960
    M1 = np.array([[1800.0, 0, 639.5], [0, 1800.0, 479.5], [0, 0, 1]])
    M2 = np.array([[1795.0, 0, 642.0], [0, 1795.0, 477.0], [0, 0, 1]])
    D1 = np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0])
    D2 = np.array([-0.075, 0.045, -0.0004, 0.0002, 0.0])
    toe = math.radians(0.5)
    R = cv2.Rodrigues(np.array([0.0, -toe, 0.0]))[0]
    T = np.array([-200.0, 0.0, 0.0])
    return StereoCamera.from_arrays((w, h), M1, D1, M2, D2, R, T)
