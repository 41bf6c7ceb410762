"""A tracked pointer (stylus) for digitising fiducials and bone-surface points, camera frame, mm.

The pointer carries a small ChArUco board; its frame (``pointer``) is the board's pattern frame
(:meth:`calib_core.vision.charuco.CharucoSpec.points`: the inner corners centred on the origin in
z = 0, the printed face towards −z), so ``T_camera_pointer`` is the board pose the stereo front
end measures (:func:`calib_core.vision.charuco.measure_charuco_pair`: corners by id,
triangulated with per-corner covariance, the pose refined on the pixels of both images, with its
6 × 6 covariance of a left perturbation in the camera frame). The tip is a fixed point
``tip_offset`` in the pointer frame, found by a pivot calibration.

- :func:`pivot_calibration`: the pointer pivoted about a fixed point (a divot): every pose obeys
  ``R_i p_tip + t_i = p_pivot``; stacked as ``[R_i, −I] (p_tip, p_pivot) = −t_i`` and solved by
  linear least squares (the classic algebraic pivot calibration), with guards against too few
  poses and rotations that leave the tip undetermined.
- :func:`tip_in_camera`: ``T_camera_pointer · tip_offset`` with its first-order covariance from
  the pose's (and, optionally, the tip offset's) covariance.
- :func:`measure_tip`: the tip from stereo frames of a still pointer.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..se3 import Array
from ..vision.camera import StereoCamera
from ..vision.charuco import CharucoSpec, check_charuco, measure_charuco_pair
from ..vision.measure import MeasurementError
from .paired import point_jacobian

MIN_PIVOT_POSES = 4
"""Fewest poses a pivot calibration takes: 6 unknowns, 3 equations a pose, and redundancy to see
the residuals (4 poses: 12 equations)."""

MIN_PIVOT_SPREAD_DEG = 5.0
"""Least RMS rotation (degrees) of the poses about their mean, in the direction they determine
worst (:func:`rotation_spread_deg`): below it the tip offset is ill-determined along that
direction (a pivot about one axis leaves the offset along that axis undetermined)."""


@dataclass(frozen=True)
class PointerTool:
    """A pointer: its board (``spec``) and the nominal tip (``tip_offset_mm`` (3,), pointer frame,
    mm: the drawing's; a pivot calibration measures the real one)."""

    spec: CharucoSpec
    tip_offset_mm: Array

    def to_json(self) -> dict:
        return {"kind": "charuco", **self.spec.to_json(), "nominal_tip_offset_mm": self.tip_offset_mm.tolist()}


def default_pointer_tool() -> PointerTool:
    """The simulator's pointer: a 4 × 5-square ChArUco board (10 mm squares, 7 mm DICT_4X4_50
    markers: 12 inner corners, a 60 × 50 mm flag with its margin) on a stylus whose tip is 120 mm
    from the board's centre along its −x axis (the board's long side, so the corners' spread along
    the shaft fixes its tilt best). Measured at 800 mm (benchmarks/results/pointer.md)."""
    spec = check_charuco("DICT_4X4_50", 4, 5, 10.0, 7.0, where="pointer board")
    return PointerTool(spec, np.array([-120.0, 0.0, 0.0]))


# ------------------------------------------------------------------------------ pivot
@dataclass(frozen=True)
class PivotResult:
    """A pivot calibration: ``tip_offset_mm`` (3,) pointer frame, ``pivot_camera_mm`` (3,) camera
    frame, ``rms_mm`` the RMS of ``residuals_mm`` (K,) = ``|R_i p_tip + t_i − p_pivot|`` per pose,
    ``covariance`` (6, 6) of (tip offset, pivot) from the residuals (their 3 × 3 covariance pooled
    over the poses, :func:`pivot_calibration`), ``spread_deg`` (:func:`rotation_spread_deg`)."""

    tip_offset_mm: Array
    pivot_camera_mm: Array
    rms_mm: float
    residuals_mm: Array
    covariance: Array
    spread_deg: float

    @property
    def n_poses(self) -> int:
        return len(self.residuals_mm)

    @property
    def tip_offset_covariance(self) -> Array:
        """(3, 3) mm², pointer frame."""
        return self.covariance[:3, :3]

    def to_json(self) -> dict:
        return {
            "tip_offset_mm": self.tip_offset_mm.tolist(),
            "pivot_camera_mm": self.pivot_camera_mm.tolist(),
            "rms_mm": self.rms_mm,
            "n_poses": self.n_poses,
            "residuals_mm": self.residuals_mm.tolist(),
            "spread_deg": self.spread_deg,
        }


def _check_poses(T: ArrayLike, what: str) -> Array:
    T = np.asarray(T, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"{what}: expected poses of shape (K, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError(f"{what}: a pose contains a non-finite value")
    R = T[:, :3, :3]
    if not np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-6) or np.any(np.linalg.det(R) <= 0):
        raise InputError(f"{what}: a pose's rotation is not a rotation matrix")
    return T


def rotation_spread_deg(R: ArrayLike) -> float:
    """How far rotations ``R`` (K, 3, 3) spread, in the direction of the tip offset they determine
    worst (degrees): ``√(λ_min / K)`` of ``Σ (R_i − R̄)ᵀ (R_i − R̄)``, ``R̄`` their mean. It is the
    information the poses carry about the tip offset once the pivot is eliminated, and for small
    angles the RMS of the rotations' components across that direction (0 for a pivot about one
    axis: the offset along it is undetermined)."""
    R = np.asarray(R, dtype=float)
    D = R - R.mean(axis=0)
    M = np.einsum("kji,kjl->il", D, D)
    lam = max(float(np.linalg.eigvalsh(M)[0]), 0.0)
    return float(np.degrees(np.sqrt(lam / len(R))))


def pivot_calibration(T_camera_pointer: ArrayLike, *, min_spread_deg: float = MIN_PIVOT_SPREAD_DEG) -> PivotResult:
    """The tip offset (pointer frame) and the pivot point (camera frame) from poses (K, 4, 4) of
    the pointer pivoted about a fixed tip: least squares of ``R_i p_tip + t_i = p_pivot``.

    Refuses (:class:`InputError`, one line) fewer than :data:`MIN_PIVOT_POSES` poses, non-finite
    or non-rigid poses, and rotations spreading less than ``min_spread_deg``.
    """
    T = _check_poses(T_camera_pointer, "pivot calibration")
    K = len(T)
    if K < MIN_PIVOT_POSES:
        raise InputError(f"pivot calibration: {K} poses given, at least {MIN_PIVOT_POSES} are needed")
    R, t = T[:, :3, :3], T[:, :3, 3]
    spread = rotation_spread_deg(R)
    if spread < min_spread_deg:
        raise InputError(
            f"pivot calibration: the poses' rotations span too little angle ({spread:.1f}° in the weakest "
            f"direction, at least {min_spread_deg:g}° needed): pivot the pointer further, in two directions"
        )
    A = np.concatenate([R, np.broadcast_to(-np.eye(3), (K, 3, 3))], axis=2).reshape(3 * K, 6)
    x, *_ = np.linalg.lstsq(A, -t.reshape(-1), rcond=None)
    p_tip, p_pivot = x[:3], x[3:]
    r = (R @ p_tip + t - p_pivot).reshape(K, 3)
    dist = np.linalg.norm(r, axis=1)
    # The residual of a pose is its error at the tip, anisotropic (a rotation error moves the tip
    # across the shaft, ~120 mm × the angle) and much alike from pose to pose: its covariance S
    # pooled over the poses (3K − 6 degrees of freedom, K − 2 per axis) gives the least squares'
    # covariance H⁻¹ (Σ A_iᵀ S A_i) H⁻¹, H = AᵀA (an iid s² would overstate it ~1.5×).
    S = np.einsum("ki,kj->ij", r, r) / (K - 2)
    Ai = A.reshape(K, 3, 6)
    Hi = np.linalg.inv(A.T @ A)
    cov = Hi @ np.einsum("kai,ab,kbj->ij", Ai, S, Ai) @ Hi
    return PivotResult(p_tip, p_pivot, float(np.sqrt(np.mean(dist**2))), dist, cov, spread)


# ------------------------------------------------------------------------------ tip
@dataclass(frozen=True)
class TipEstimate:
    """The tip in the camera frame: ``point`` (3,) mm and ``covariance`` (3, 3) mm²."""

    point: Array
    covariance: Array


def tip_in_camera(
    T_camera_pointer: ArrayLike,
    tip_offset: ArrayLike,
    pose_covariance: ArrayLike | None = None,
    offset_covariance: ArrayLike | None = None,
) -> TipEstimate:
    """``p = R · tip_offset + t`` (3,) for ``T_camera_pointer`` (4, 4), and its covariance.

    First order: a left perturbation ``ε = (v, w)`` of the pose (``pose_covariance`` (6, 6), camera
    frame, the front end's) moves the tip by ``A(p) ε = v + w × p`` (:func:`~.paired.point_jacobian`),
    so ``Σ = A Σ_pose Aᵀ``; an uncertain offset (``offset_covariance`` (3, 3), pointer frame, e.g. the
    pivot calibration's) adds ``R Σ_offset Rᵀ``. Without covariances, the covariance is zero.
    """
    T = np.asarray(T_camera_pointer, dtype=float)
    q = np.asarray(tip_offset, dtype=float)
    p = T[:3, :3] @ q + T[:3, 3]
    cov = np.zeros((3, 3))
    if pose_covariance is not None:
        A = point_jacobian(p)
        cov = cov + A @ np.asarray(pose_covariance, dtype=float) @ A.T
    if offset_covariance is not None:
        R = T[:3, :3]
        cov = cov + R @ np.asarray(offset_covariance, dtype=float) @ R.T
    return TipEstimate(p, 0.5 * (cov + cov.T))


@dataclass(frozen=True)
class PointerPose:
    """One stereo pair's measurement of the pointer: ``T_camera_pointer`` (4, 4), its
    ``covariance`` (6, 6) (left perturbation, camera frame), ``fit_rms_mm`` the RMS distance of the
    triangulated corners from the fitted board, ``n_corners`` used."""

    T_camera_pointer: Array
    covariance: Array
    fit_rms_mm: float
    n_corners: int


def measure_pointer(camera: StereoCamera, left: np.ndarray, right: np.ndarray, spec: CharucoSpec) -> PointerPose:
    """The pointer's pose in one stereo pair (the ChArUco front end's); :class:`MeasurementError`
    (an :class:`InputError`) says why a pair shows no measurable board."""
    m = measure_charuco_pair(camera, left, right, spec)
    T = m.T_camera_pattern
    board = spec.points()[m.ids] @ T[:3, :3].T + T[:3, 3]
    rms = float(np.sqrt(np.mean(np.sum((board - m.points_camera) ** 2, axis=1))))
    return PointerPose(T, m.pose_covariance, rms, len(m.ids))


FRAME_CORRELATION = 0.5
"""Share of one frame's tip error that frames of a still pointer have in common. The corners'
errors come largely from the board's pose in the images (sub-pixel bias of small squares seen
at a slant, blur), not only from the sensor's fresh noise, so averaging frames shrinks the error
far less than ``1/√n``. Measured on renders at 800 mm (benchmarks/bench_pointer.py, 40 touches,
the true tip offset), 8 frames took the tip's RMS error from 0.17 to 0.12 mm in one set of
touches (ρ ≈ 0.4) and from 0.18 to 0.16 mm in another (ρ ≈ 0.8, one steep view's error
dominating); 0.5 leaves the 8-frame covariance calibrated to within ~20 % in both (mean
Mahalanobis² 3.6 against 3 in benchmarks/results/pointer.md). The covariance of an average of
``n`` frames is ``Σ₁ (ρ + (1 − ρ)/n)``, Σ₁ one frame's propagated covariance."""


@dataclass(frozen=True)
class DigitisedPoint:
    """The tip from ``n_frames`` frames: ``point`` (3,) camera frame, mm, its ``covariance`` (3, 3)
    mm² (everything: the camera's part and the tip offset's), ``tool_rms_mm`` the boards' mean fit
    RMS, and the ``poses`` measured. ``measurement_covariance`` is the camera's part alone and
    ``R_camera_pointer`` the pointer's mean orientation: the tip offset's error ``R δ`` is shared
    by every point digitised with one pivot calibration, so a registration takes it apart
    (:func:`calib_core.anatomy.register`'s ``common_error``) instead of as independent noise."""

    point: Array
    covariance: Array
    n_frames: int
    tool_rms_mm: float
    poses: tuple[PointerPose, ...]
    measurement_covariance: Array | None = None
    R_camera_pointer: Array | None = None


def measure_tip(
    camera: StereoCamera,
    pairs: Iterable[tuple[np.ndarray, np.ndarray]],
    spec: CharucoSpec,
    tip_offset: ArrayLike,
    offset_covariance: ArrayLike | None = None,
    *,
    frame_correlation: float = FRAME_CORRELATION,
) -> DigitisedPoint:
    """The tip of a still pointer in the camera frame from stereo ``pairs`` (left, right images).

    Each pair is measured (:func:`measure_pointer`); pairs without a measurable board are skipped,
    and if none is left, the last pair's :class:`MeasurementError` is raised. The point is the
    mean of the frames' tips; its covariance the frames' mean propagated covariance scaled for
    correlated frames (:data:`FRAME_CORRELATION`) plus the tip offset's (common to every frame).
    """
    q = np.asarray(tip_offset, dtype=float)
    poses: list[PointerPose] = []
    tips: list[TipEstimate] = []
    last_error: MeasurementError | None = None
    for left, right in pairs:
        try:
            pose = measure_pointer(camera, left, right, spec)
        except MeasurementError as exc:
            last_error = exc
            continue
        poses.append(pose)
        tips.append(tip_in_camera(pose.T_camera_pointer, q, pose.covariance))
    if not tips:
        if last_error is None:
            raise InputError("no stereo frames to measure the pointer in")
        raise last_error
    n = len(tips)
    point = np.mean([t.point for t in tips], axis=0)
    measured = np.mean([t.covariance for t in tips], axis=0) * (frame_correlation + (1 - frame_correlation) / n)
    measured = 0.5 * (measured + measured.T)
    U, _, Vt = np.linalg.svd(np.mean([p.T_camera_pointer[:3, :3] for p in poses], axis=0))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt  # the mean rotation (projected onto SO(3))
    cov = measured
    if offset_covariance is not None:
        cov = cov + R @ np.asarray(offset_covariance, dtype=float) @ R.T
    rms = float(np.mean([p.fit_rms_mm for p in poses]))
    return DigitisedPoint(point, 0.5 * (cov + cov.T), n, rms, tuple(poses), measured, R)
