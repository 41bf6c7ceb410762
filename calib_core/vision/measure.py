"""From a stereo image pair to ordered chessboard corners and the board's pose (``hybridcal measure``).

Pipeline: detect in both images (:mod:`.detect`), check that the two orders agree through the
epipolar geometry (when the colours of one image cannot tell the board's half turn, that image
takes the order that agrees with the other; when neither can, the pair is measured in the left
image's geometric order and flagged ``half_turn_ambiguous``, contract §7), triangulate with
per-corner covariance (:mod:`.triangulate`), fit the pose (:mod:`.pose`), optionally refine it on
the pixels. Pixel noise, when not given, is estimated from the pair itself: the epipolar
(Sampson) distances of correct matches are the pixel noise seen through one constraint, so their
RMS estimates σ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..se3 import Array
from .camera import StereoCamera
from .detect import BoardDetection, check_board, check_printed_face, detect_board
from .pose import pose_from_points, refine_pose_reprojection
from .triangulate import sampson_distance, triangulate_ideal

MAX_EPIPOLAR_PX = 2.0  # median Sampson distance above which left and right do not show the same corners
MAX_REPROJECTION_SIGMAS = 6.0  # the fitted board must reproject within this many σ (RMS, both images)


MIN_PIXEL_SIGMA = 0.004
"""Floor (px) of the corner noise σ estimated from a pair's epipolar residuals. The saddle fit
(subpixel.py) reaches ≈ 0.003 px per coordinate on the project's renders (cornerSubPix alone:
≈ 0.02 px, the old floor); below ≈ 0.004 px the poses' errors, which share the image's residual
structure across a board, exceed their covariance (tests/calib_core/vision/test_measure.py), and
a pair whose residuals happen to be tiny must not claim more."""


class MeasurementError(InputError):
    """A pair that yields no trustworthy measurement (no board, cut off, blurred, orders disagree)."""

    def __init__(self, message: str, status: str):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class StereoMeasurement:
    """Ordered corners of one pair: 3D points, their covariance, the pose, and the 2D evidence."""

    points_camera: Array  # (N, 3) mm, pattern order
    covariance: Array  # (N, 3, 3) mm²
    T_camera_pattern: Array  # (4, 4)
    pose_covariance: Array  # (6, 6) of a left perturbation (v, w) of T_camera_pattern, camera frame
    left_px: Array  # (N, 2) distorted pixels
    right_px: Array  # (N, 2)
    pixel_sigma: float  # px, used for the covariance
    epipolar_rms_px: float
    reprojection_rms_px: float
    half_turn_ambiguous: bool = False  # the points may be in the exact reverse order (contract §7)

    def to_json(self) -> dict:
        return {
            "half_turn_ambiguous": self.half_turn_ambiguous,
            "points_camera": self.points_camera.tolist(),
            "T_camera_pattern": self.T_camera_pattern.tolist(),
            "pose_covariance": self.pose_covariance.tolist(),
            "points_covariance": self.covariance.tolist(),
            "pixel_sigma": self.pixel_sigma,
            "epipolar_rms_px": self.epipolar_rms_px,
            "reprojection_rms_px": self.reprojection_rms_px if np.isfinite(self.reprojection_rms_px) else None,
            "left_px": self.left_px.tolist(),
            "right_px": self.right_px.tolist(),
        }


def read_image(path: str | Path, camera: StereoCamera | None = None) -> np.ndarray:
    """A greyscale image from a file; :class:`InputError` if unreadable or of the wrong size."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise InputError(f"{path}: not an image OpenCV can read")
    if camera is not None and (image.shape[1], image.shape[0]) != tuple(camera.image_size):
        raise InputError(
            f"{path}: image is {image.shape[1]}×{image.shape[0]} but the stereo calibration is for "
            f"{camera.image_size[0]}×{camera.image_size[1]}"
        )
    return image


def _require(det: BoardDetection, side: str) -> Array:
    if not det.ok:
        raise MeasurementError(f"{side} image: {det.reason}", det.status)
    return det.corners


def half_turn(corners: Array) -> Array:
    """The exact reverse order (point k ↔ point N−1−k): a row-major grid read after a half turn."""
    return np.asarray(corners)[::-1].copy()


def align_half_turns(camera: StereoCamera, left: BoardDetection, right: BoardDetection) -> tuple[Array, Array, bool]:
    """``(left, right, ambiguous)`` corner pixels in one order, from two ``ok`` detections.

    An image whose colours did not tell the half turn takes the order (of its two) that agrees
    epipolarly with the other image; ``ambiguous`` is True when neither image could tell (both
    then follow the left image's geometric convention). Two decided images are left as they are
    (a disagreement is reported by :func:`measure_detections`).
    """
    lp, rp = left.corners, right.corners
    if not (left.ambiguous or right.ambiguous):
        return lp, rp, False
    F = camera.fundamental_matrix
    ul, ur = camera.undistort_pixels(lp, "left"), camera.undistort_pixels(rp, "right")
    as_is = float(np.median(sampson_distance(F, ul, ur)))
    flipped = float(np.median(sampson_distance(F, ul, ur[::-1])))
    if flipped < as_is:
        if right.ambiguous:
            rp = half_turn(rp)
        else:  # only the left image is undecided: it follows the right one
            lp = half_turn(lp)
    return lp, rp, left.ambiguous and right.ambiguous


def measure_detections(
    camera: StereoCamera,
    pattern: Array,
    left: Array,
    right: Array,
    *,
    pixel_sigma: float | None = None,
    refine: bool = True,
    half_turn_ambiguous: bool = False,
) -> StereoMeasurement:
    """Triangulate ordered corner pixels (N, 2) of both images and fit ``T_camera_pattern``.

    ``half_turn_ambiguous`` is passed through to the result (the order may be the reverse one)."""
    ul = camera.undistort_pixels(left, "left")
    ur = camera.undistort_pixels(right, "right")
    F = camera.fundamental_matrix
    epi = sampson_distance(F, ul, ur)
    median_epi = float(np.median(epi))
    if median_epi > MAX_EPIPOLAR_PX:
        flipped = np.median(sampson_distance(F, ul, ur[::-1]))
        hint = " (they match in reverse order: one image was read rotated)" if flipped < MAX_EPIPOLAR_PX else ""
        raise MeasurementError(
            f"left and right corners do not correspond (median epipolar distance {median_epi:.1f} px){hint}",
            "mismatch",
        )
    # One corner refined onto the wrong spot would pass the median yet cost tens of mm in depth.
    robust_sigma = max(1.4826 * median_epi, 0.02)
    worst = int(np.argmax(epi))
    if epi[worst] > max(8.0 * robust_sigma, 1.0):
        raise MeasurementError(
            f"corner {worst} does not match between the images (epipolar distance {epi[worst]:.2f} px, "
            f"typical {robust_sigma:.2f} px)",
            "mismatch",
        )
    sigma = float(pixel_sigma) if pixel_sigma is not None else max(float(np.sqrt(np.mean(epi**2))), MIN_PIXEL_SIGMA)
    tri = triangulate_ideal(camera, ul, ur, pixel_sigma=sigma, epipolar_px=epi)  # undistorted once, above
    # The epipolar constraint cannot tell one image given twice (zero disparity) or a swapped
    # pair from a real one: their rays meet at infinity or behind the cameras.
    depth_left, depth_right = tri.points[:, 2], camera.to_right(tri.points)[:, 2]
    if not (np.all(depth_left > 0) and np.all(depth_right > 0)):
        raise MeasurementError(
            "the corners triangulate behind or at infinite distance from the cameras "
            "(the same image twice, or left and right swapped?)",
            "mismatch",
        )
    est = pose_from_points(pattern, tri.points, tri.covariance, information=tri.information)
    rms_px = float("nan")
    if refine:
        ref = refine_pose_reprojection(camera, pattern, est.T, tri.left_ideal, tri.right_ideal, pixel_sigma=sigma)
        est, rms_px = ref, ref.rms
    # The board's known shape must explain both images: a rigid board that reprojects far off the
    # detected corners means a wrong stereo calibration or images of different moments.
    board = pattern @ est.T[:3, :3].T + est.T[:3, 3]
    pl, pr = camera.project(board, distort=False)
    # RMS over both images of the per-corner distance / √2 (per coordinate).
    fit_rms = float(np.sqrt((np.sum((pl - tri.left_ideal) ** 2) + np.sum((pr - tri.right_ideal) ** 2)) / (4 * len(pl))))
    if fit_rms > max(MAX_REPROJECTION_SIGMAS * sigma, 1.0):
        raise MeasurementError(
            f"the board's shape does not explain the two images (reprojection RMS {fit_rms:.1f} px, "
            f"pixel noise {sigma:.2f} px): wrong stereo calibration, or images taken at different moments",
            "mismatch",
        )
    return StereoMeasurement(
        points_camera=tri.points,
        covariance=tri.covariance,
        T_camera_pattern=est.T,
        pose_covariance=est.covariance,
        left_px=np.asarray(left, float),
        right_px=np.asarray(right, float),
        pixel_sigma=sigma,
        epipolar_rms_px=float(np.sqrt(np.mean(epi**2))),
        reprojection_rms_px=rms_px,
        half_turn_ambiguous=half_turn_ambiguous,
    )


HALF_TURN_DECISIVE_RAD = np.deg2rad(60.0)
"""A predicted pose decides an ambiguous half turn when it is within this angle of one order's
pose (the two orders' poses are 180° apart about the board's normal, so the other is then more
than 120° away)."""


def rotation_angle(R1: Array, R2: Array) -> float:
    """The angle (rad) of ``R1ᵀ R2``."""
    c = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def resolve_half_turn(
    camera: StereoCamera,
    pattern: Array,
    m: StereoMeasurement,
    T_reference: Array,
    *,
    pixel_sigma: float | None = None,
    refine: bool = True,
    max_angle_rad: float = HALF_TURN_DECISIVE_RAD,
) -> tuple[StereoMeasurement | None, str]:
    """An ambiguous measurement ``m`` in the order whose pose agrees with ``T_reference``
    (T_camera_platform (4, 4) predicted by the kinematics, or the last tracked pose).

    Returns ``(measurement, "")`` (no longer ambiguous) or ``(None, reason)`` when the
    reference is no nearer than ``max_angle_rad`` to either order's pose: never a guess.
    """
    if not m.half_turn_ambiguous:
        return m, ""
    R_ref = np.asarray(T_reference, float)[:3, :3]
    other = measure_detections(
        camera, pattern, half_turn(m.left_px), half_turn(m.right_px), pixel_sigma=pixel_sigma, refine=refine
    )
    angles = [rotation_angle(R_ref, c.T_camera_pattern[:3, :3]) for c in (m, other)]
    best = int(np.argmin(angles))
    if angles[best] > max_angle_rad:
        return None, (
            f"the board's half turn is ambiguous and the predicted pose decides neither order "
            f"({np.rad2deg(min(angles)):.0f}° from the nearer)"
        )
    chosen = (m, other)[best]
    return replace(chosen, half_turn_ambiguous=False), ""


def measure_pair(
    camera: StereoCamera,
    left_image: np.ndarray,
    right_image: np.ndarray,
    rows: int,
    cols: int,
    pattern: Array,
    *,
    detector: str = "classic",
    pixel_sigma: float | None = None,
    refine: bool = True,
    printed_face: str = "-z",
    predicted: Array | None = None,
) -> StereoMeasurement:
    """Detect, order, match, triangulate and fit; :class:`MeasurementError` says why a pair fails.

    ``printed_face``: contract §7. When neither image's colours tell the half turn, the result has
    ``half_turn_ambiguous`` set, unless ``predicted`` (T_camera_platform (4, 4) the kinematics
    expect) decides it (:func:`resolve_half_turn`).
    """
    check_board(rows, cols)
    check_printed_face(printed_face)
    for name, img in (("left", left_image), ("right", right_image)):
        if (img.shape[1], img.shape[0]) != tuple(camera.image_size):
            raise InputError(
                f"{name} image is {img.shape[1]}×{img.shape[0]} but the stereo calibration is for "
                f"{camera.image_size[0]}×{camera.image_size[1]}"
            )
    dl = detect_board(left_image, rows, cols, detector=detector, printed_face=printed_face)
    dr = detect_board(right_image, rows, cols, detector=detector, printed_face=printed_face)
    _require(dl, "left")
    _require(dr, "right")
    left, right, ambiguous = align_half_turns(camera, dl, dr)
    m = measure_detections(
        camera, pattern, left, right, pixel_sigma=pixel_sigma, refine=refine, half_turn_ambiguous=ambiguous
    )
    if ambiguous and predicted is not None:
        resolved, _ = resolve_half_turn(camera, pattern, m, predicted, pixel_sigma=pixel_sigma, refine=refine)
        m = resolved if resolved is not None else m
    return m


def remeasure_poses(
    measurements: dict,
    base_dir: str | Path,
    camera: StereoCamera,
    pattern: Array,
    rows: int,
    cols: int,
    *,
    detector: str = "classic",
    printed_face: str = "-z",
) -> tuple[dict, dict[int, str]]:
    """Replace every pose's points by those measured from its stereo images (``pose["images"]``).

    A pair whose half turn the colours cannot tell gets ``"half_turn_ambiguous": true``
    (contract §7; ``calibrate`` resolves it).

    Returns the new measurement dict (points, per-point covariance, measured pose) and, per pose
    index, why its pair failed; failed poses are left out of the new file, never kept with stale
    points.
    """
    return remeasure_with(
        measurements,
        base_dir,
        camera,
        lambda left, right: measure_pair(
            camera, left, right, rows, cols, pattern, detector=detector, printed_face=printed_face
        ),
    )


STALE_POSE_KEYS = ("points_camera", "points_covariance", "T_camera_platform", "half_turn_ambiguous", "ids", "ordered")
"""What a re-measured pose no longer keeps from before (its new points replace them)."""


def remeasure_with(
    measurements: dict, base_dir: str | Path, camera: StereoCamera, measure_one
) -> tuple[dict, dict[int, str]]:
    """The loop of :func:`remeasure_poses` with any board: ``measure_one(left, right)`` measures one
    pair (a :class:`StereoMeasurement`, ChArUco's with ``ids``) or raises :class:`MeasurementError`."""
    out = dict(measurements)
    poses, failed = [], {}
    for i, pose in enumerate(measurements.get("poses", [])):
        images = pose.get("images") if isinstance(pose, dict) else None
        if not isinstance(images, dict) or "left" not in images or "right" not in images:
            raise InputError(f"poses[{i}]: no 'images' with 'left' and 'right' to measure")
        left = read_image(Path(base_dir) / images["left"], camera)
        right = read_image(Path(base_dir) / images["right"], camera)
        try:
            m = measure_one(left, right)
        except MeasurementError as exc:
            failed[i] = f"{exc.status}: {exc}"
            continue
        new = {k: v for k, v in pose.items() if k not in STALE_POSE_KEYS}
        new["points_camera"] = m.points_camera.tolist()
        new["points_covariance"] = m.covariance.tolist()
        if getattr(m, "ids", None) is not None:
            new["ids"] = m.ids.tolist()
        if getattr(m, "half_turn_ambiguous", False):
            new["half_turn_ambiguous"] = True
        poses.append(new)
    out["poses"] = poses
    return out, failed
