"""Calibrating the stereo camera itself from chessboard image pairs (``hybridcal stereo-calibrate``).

The camera must be calibrated before the robot: intrinsics and distortion of both cameras and
the right camera's pose. Each camera is first calibrated alone (``cv2.calibrateCamera``) to get a
starting point, then everything is refined jointly (``cv2.stereoCalibrateExtended``), which also
reports each pair's RMS reprojection error so a bad pair can be found and removed.

Pairs are found in a folder as ``NAME_left.EXT`` / ``NAME_right.EXT`` (or ``left/NAME.EXT`` and
``right/NAME.EXT``); corners are detected (classic detector by default, the more accurate one on
our boards) and ordered (:mod:`.detect`). Only left/right consistency matters here (contract
§7): each view has its own board pose, so a view read after a half turn is as good as any.
A view is therefore never refused for an undecidable half turn, and any chessboard will do
(also one whose square counts are both even or both odd): when the colours of an image do not
decide, the right image takes, of its two orders (four on a square grid), the one whose
displacements from the left image's corners vary least — for two nearly parallel cameras the
correct match moves every corner by about the same disparity, the reversed one by up to the
board's size.

Views that fit far worse than the others (a moved board, a blurred or mis-detected image) are
flagged by a robust rule on the stereo per-view RMS ``e`` (px, both images): the worst view is
held out, the rest calibrated again, and the view is an outlier when its ``e`` under that
calibration exceeds ``max(3 · median(e), median(e) + 5 · MAD(e))`` of the others' (``MAD``
scaled by 1.4826 to a standard deviation); repeated for the next worst while one is found and
more than ``MIN_PAIRS`` views remain (:func:`find_outlier_views`). Outliers are left out of the
result unless ``keep_outliers``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..robot import pattern_grid
from .camera import StereoCamera
from .detect import check_board, detect_board
from .measure import read_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
MIN_PAIRS = 5
OUTLIER_MEDIAN_FACTOR = 3.0
OUTLIER_MADS = 5.0


@dataclass(frozen=True)
class StereoCalibration:
    camera: StereoCamera
    rms_px: float  # overall RMS reprojection error, both images (cv2.stereoCalibrateExtended)
    per_pair_rms_px: dict[str, tuple[float, float]]  # name -> (left, right) RMS of the views used
    skipped: dict[str, str]  # name -> why the pair was not used (detection)
    rms_left_px: float = float("nan")  # cv2.calibrateCamera of the left camera alone, same views
    rms_right_px: float = float("nan")
    outliers: dict[str, str] = field(default_factory=dict)  # name -> why flagged (left out unless kept)
    outliers_kept: bool = False
    half_turn_matched: tuple[str, ...] = ()  # views whose right order was matched geometrically
    outlier_rms_px: dict[str, float] = field(default_factory=dict)  # name -> held-out stereo RMS

    def to_json(self) -> dict:
        """The report as JSON (mm, px): per-camera and stereo RMS, baseline, per-view errors, views left out."""
        c = self.camera
        return {
            "pairs_used": len(self.per_pair_rms_px),
            "rms_px": {"stereo": self.rms_px, "left": self.rms_left_px, "right": self.rms_right_px},
            "baseline_mm": c.baseline_mm,
            "image_size": list(c.image_size),
            "left": {"M": c.M1.tolist(), "D": np.ravel(c.D1).tolist()},
            "right": {"M": c.M2.tolist(), "D": np.ravel(c.D2).tolist()},
            "R": c.R.tolist(),
            "T": np.ravel(c.T).tolist(),
            "per_view_rms_px": {n: {"left": el, "right": er} for n, (el, er) in self.per_pair_rms_px.items()},
            "outlier_rule": f"the worst view's stereo RMS, under the calibration without it, > max("
            f"{OUTLIER_MEDIAN_FACTOR:g} x median, median + {OUTLIER_MADS:g} x 1.4826 MAD) of the other views'",
            "outliers": self.outliers,
            "outlier_rms_px": self.outlier_rms_px,
            "outliers_kept": self.outliers_kept,
            "skipped": self.skipped,
            "half_turn_matched": list(self.half_turn_matched),
        }


def find_pairs(folder: str | Path) -> list[tuple[str, Path, Path]]:
    """``(name, left, right)`` image pairs in ``folder``, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder")
    pairs = []
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        for left in sorted((folder / "left").iterdir()):
            right = folder / "right" / left.name
            if left.suffix.lower() in IMAGE_SUFFIXES and right.is_file():
                pairs.append((left.stem, left, right))
    else:
        for left in sorted(folder.iterdir()):
            stem = left.stem
            if left.suffix.lower() in IMAGE_SUFFIXES and stem.endswith("_left"):
                right = left.with_name(stem[: -len("_left")] + "_right" + left.suffix)
                if right.is_file():
                    pairs.append((stem[: -len("_left")], left, right))
    if not pairs:
        raise InputError(f"{folder}: no image pairs (NAME_left.png / NAME_right.png, or left/ and right/ folders)")
    return pairs


def match_right_order(left: np.ndarray, right: np.ndarray, rows: int, cols: int) -> np.ndarray:
    """Of the right grid's readings that are the same board (its half turn; on a square grid also
    the quarter turns), the one whose displacements from ``left`` (N, 2) vary least (px)."""
    g = right.reshape(rows, cols, 2)
    options = [g, g[::-1, ::-1]]
    if rows == cols:
        options += [np.rot90(g, 1), np.rot90(g, 3)]
    spread = [float(np.sum(np.var(left - o.reshape(-1, 2), axis=0))) for o in options]
    return options[int(np.argmin(spread))].reshape(-1, 2).copy()


def outlier_limit(errors) -> float:
    """``max(3 · median(e), median(e) + 5 · MAD(e))`` of per-view errors ``e`` (px), MAD scaled by
    1.4826 (a standard deviation for Gaussian errors)."""
    e = np.asarray(list(errors), float)
    med = float(np.median(e))
    mad = 1.4826 * float(np.median(np.abs(e - med)))
    return max(OUTLIER_MEDIAN_FACTOR * med, med + OUTLIER_MADS * mad)


def view_error(el: float, er: float) -> float:
    """One view's stereo RMS (px) from its left and right images' RMS."""
    return float(np.sqrt((el**2 + er**2) / 2))


def heldout_view_error(camera: StereoCamera, pattern: np.ndarray, left: np.ndarray, right: np.ndarray) -> tuple:
    """``(left RMS, right RMS)`` px of a view under a calibration it took no part in: the board
    pose fitted to both images with the camera (intrinsics, ``R``, ``T``) held fixed."""
    from scipy.optimize import least_squares

    obj = pattern.astype(np.float64)
    lp, rp = left.reshape(-1, 2).astype(np.float64), right.reshape(-1, 2).astype(np.float64)
    _, rvec, tvec = cv2.solvePnP(obj, lp, camera.M1, camera.D1)

    def residuals(x):
        pl, _ = cv2.projectPoints(obj, x[:3], x[3:], camera.M1, camera.D1)
        R_r = camera.R @ cv2.Rodrigues(x[:3])[0]
        pr, _ = cv2.projectPoints(obj, cv2.Rodrigues(R_r)[0], camera.R @ x[3:] + camera.T, camera.M2, camera.D2)
        return np.concatenate([(pl.reshape(-1, 2) - lp).ravel(), (pr.reshape(-1, 2) - rp).ravel()])

    r = least_squares(residuals, np.concatenate([rvec.ravel(), tvec.ravel()]), method="lm").fun.reshape(2, -1, 2)
    return float(np.sqrt(np.mean(np.sum(r[0] ** 2, axis=1)))), float(np.sqrt(np.mean(np.sum(r[1] ** 2, axis=1))))


def find_outlier_views(views: dict, pattern: np.ndarray, size, fit: tuple) -> tuple[dict[str, str], dict, tuple]:
    """Views that fit far worse than the others (name -> why), their held-out RMS (px), and the
    calibration without them.

    The worst view of the current fit is held out and the rest calibrated again; it is an outlier
    when its error under that calibration (:func:`heldout_view_error`) exceeds
    :func:`outlier_limit` of the others' errors in it — judged against a fit it did not pull
    towards itself (a moved board drags ``R``, ``T`` and inflates every view's error). Repeated
    for the next worst while the view is an outlier and more than ``MIN_PAIRS`` views remain.
    """
    current, flagged, held_rms = dict(views), {}, {}
    while len(current) > MIN_PAIRS:
        errors = {n: view_error(*e) for n, e in fit[2].items()}
        worst = max(errors, key=errors.get)
        rest = {n: v for n, v in current.items() if n != worst}
        refit = _calibrate_views(rest, pattern, size)
        held = view_error(*heldout_view_error(refit[0], pattern, *views[worst]))
        others = [view_error(*e) for e in refit[2].values()]
        limit = outlier_limit(others)
        if held <= limit:
            break
        flagged[worst] = (
            f"reprojection RMS {held:.3f} px under the calibration without it, {held / np.median(others):.1f}× "
            f"the median view's {np.median(others):.3f} px (limit {limit:.3f} px)"
        )
        held_rms[worst] = held
        current, fit = rest, refit
    return flagged, held_rms, fit


def stereo_calibrate(
    folder: str | Path,
    rows: int,
    cols: int,
    square_mm: float,
    *,
    image_size: tuple[int, int] | None = None,
    detector: str = "classic",
    keep_outliers: bool = False,
) -> StereoCalibration:
    """Calibrate both cameras and their relative pose from the chessboard pairs in ``folder``.

    ``detector``: ``classic`` (default; with the one-shot adaptive retry) gives ≈ 0.04 px corners on
    our rendered boards against ≈ 0.1 px for ``sb`` (docs/vision.md), which shows up directly in
    the principal points. Views flagged as outliers (module docstring) are left out of the
    result, unless ``keep_outliers``.
    """
    check_board(rows, cols, symmetric_ok=True)
    if not square_mm > 0:
        raise InputError(f"the square size must be positive, got {square_mm}")
    pattern = pattern_grid(rows, cols, square_mm).astype(np.float32)
    views: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    skipped: dict[str, str] = {}
    matched: list[str] = []
    size = image_size
    for name, lpath, rpath in find_pairs(folder):
        left, right = read_image(lpath), read_image(rpath)
        for img, path in ((left, lpath), (right, rpath)):
            this = (img.shape[1], img.shape[0])
            if size is None:
                size = this
            elif this != tuple(size):
                raise InputError(f"{path}: image is {this[0]}×{this[1]}, the others are {size[0]}×{size[1]}")
        dl = detect_board(left, rows, cols, detector=detector)
        dr = detect_board(right, rows, cols, detector=detector)
        if not (dl.ok and dr.ok):
            skipped[name] = (dl if not dl.ok else dr).reason
            continue
        lp, rp = dl.corners, dr.corners
        if dl.ambiguous or dr.ambiguous or rows == cols:
            rp = match_right_order(lp, rp, rows, cols)
            matched.append(name)
        views[name] = (lp.astype(np.float32).reshape(-1, 1, 2), rp.astype(np.float32).reshape(-1, 1, 2))
    if len(views) < MIN_PAIRS:
        raise InputError(
            f"only {len(views)} of {len(views) + len(skipped)} pairs show the whole board in both images; "
            f"at least {MIN_PAIRS} are needed"
        )
    result = _calibrate_views(views, pattern, size)
    outliers, outlier_rms, without = find_outlier_views(views, pattern, size, result)
    if outliers and not keep_outliers:
        result = without
    camera, rms, per_pair, rms_l, rms_r = result
    return StereoCalibration(
        camera, rms, per_pair, skipped, rms_l, rms_r, outliers, keep_outliers, tuple(matched), outlier_rms
    )


def _calibrate_views(views: dict, pattern: np.ndarray, size) -> tuple:
    """``(camera, stereo RMS, per-view (left, right) RMS, left RMS, right RMS)`` from the views."""
    names = list(views)
    obj = [pattern] * len(names)
    left_pts = [views[n][0] for n in names]
    right_pts = [views[n][1] for n in names]
    flags = cv2.CALIB_FIX_K3  # five-parameter model without k3: k3 is rarely identifiable
    rms_l, M1, D1, _, _ = cv2.calibrateCamera(obj, left_pts, size, None, None, flags=flags)
    rms_r, M2, D2, _, _ = cv2.calibrateCamera(obj, right_pts, size, None, None, flags=flags)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-10)
    rms, M1, D1, M2, D2, R, T, _, _, _, _, per_view = cv2.stereoCalibrateExtended(
        obj, left_pts, right_pts, M1, D1, M2, D2, size, None, None,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | flags, criteria=crit,
    )  # fmt: skip
    camera = StereoCamera.from_arrays(size, M1, D1.ravel(), M2, D2.ravel(), R, T.ravel())
    per_pair = {n: (float(e[0]), float(e[1])) for n, e in zip(names, np.asarray(per_view).reshape(-1, 2), strict=True)}
    return camera, float(rms), per_pair, float(rms_l), float(rms_r)


def format_stereo_report(cal: StereoCalibration) -> str:
    """Human-readable summary: intrinsics, baseline, RMS per camera, stereo and per pair, pairs left out."""
    c = cal.camera
    lines = [
        f"Stereo calibration from {len(cal.per_pair_rms_px)} pairs: RMS reprojection error {cal.rms_px:.3f} px",
        f"  per camera alone (calibrateCamera): left {cal.rms_left_px:.3f} px, right {cal.rms_right_px:.3f} px",
        f"  left:  fx {c.M1[0, 0]:.2f}  fy {c.M1[1, 1]:.2f}  cx {c.M1[0, 2]:.2f}  cy {c.M1[1, 2]:.2f}  "
        f"D {np.round(c.D1, 5).tolist()}",
        f"  right: fx {c.M2[0, 0]:.2f}  fy {c.M2[1, 1]:.2f}  cx {c.M2[0, 2]:.2f}  cy {c.M2[1, 2]:.2f}  "
        f"D {np.round(c.D2, 5).tolist()}",
        f"  baseline {c.baseline_mm:.3f} mm, T {np.round(c.T, 3).tolist()} mm",
        "  per pair (left, right) RMS px:",
    ]
    worst = max(max(v) for v in cal.per_pair_rms_px.values())
    for name, (el, er) in cal.per_pair_rms_px.items():
        flag = "  <- worst" if max(el, er) == worst and len(cal.per_pair_rms_px) > 1 else ""
        if name in cal.outliers:
            flag += "  <- outlier (kept)"
        lines.append(f"    {name:<24} {el:7.3f} {er:7.3f}{flag}")
    for name, why in cal.outliers.items():
        if not cal.outliers_kept:
            lines.append(f"    {name:<24} left out: {why}")
    for name, why in cal.skipped.items():
        lines.append(f"    {name:<24} skipped: {why}")
    if cal.outliers:
        rule = f"max({OUTLIER_MEDIAN_FACTOR:g} × median, median + {OUTLIER_MADS:g} × MAD) of the others"
        what = "kept (--keep-outliers)" if cal.outliers_kept else "left out, calibrated without them"
        lines.append(f"  {len(cal.outliers)} view(s) fit far worse than the others (held-out RMS > {rule}): {what}")
    if cal.half_turn_matched:
        lines.append(
            f"  {len(cal.half_turn_matched)} view(s) with an undecidable half turn: right order matched to the left"
        )
    return "\n".join(lines) + "\n"
