"""ChArUco boards (contract §7 ``pattern.type: "charuco"``): corners by id, partly hidden boards measured.

Detection is OpenCV's own (``cv2.aruco.CharucoDetector``: ArUco markers, then the chessboard
corners between them interpolated and refined), followed by our ``cv2.cornerSubPix`` with a
window that stays clear of the markers. Every corner carries an id, so a board partly covered by
a hand or an instrument still gives the corners that are seen, each with its place in the pattern.

Frames and ids. OpenCV's ``CharucoBoard((cols, rows), square, marker, dictionary)`` has ``cols``
squares along its x (the image's columns in ``generateImage``) and ``rows`` along y; its
chessboard corner ``id`` sits at ``((id mod (cols−1)) + 1, (id div (cols−1)) + 1) · square`` from
the board's top-left (−x, −y) corner, row-major, and the square at that corner is black. Our
pattern points (contract §1) are the ``(rows−1) × (cols−1)`` inner corners centred on the platform
origin in its z = 0 plane, row-major, x along the columns, point 0 at −x, −y:
``pattern_grid(rows−1, cols−1, square)``. So **OpenCV's id k is pattern point k**, and the
pattern frame is OpenCV's board frame shifted by ``(cols, rows) · square / 2``. As for the
chessboard, the printed side faces the platform's −z (OpenCV's convention: a camera that sees the
board looks along the pattern's +z).

Refusals: fewer than :data:`MIN_CORNERS` corners seen in both images, or all of them on one line
(the pose would be undetermined about that line), is a :class:`~.measure.MeasurementError` with
the reason; bad board options are an :class:`~calib_core.errors.InputError`.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, fields
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from ..robot import pattern_grid
from ..se3 import Array
from .camera import StereoCamera
from .detect import BORDER_MARGIN_PX, as_gray, board_roi
from .measure import MeasurementError, StereoMeasurement, measure_detections, remeasure_with
from .tracking import TrackedPose, Tracker

MIN_CORNERS = 6
"""Fewest corners (seen in both images, not all on one line) that make a measurement: a plane's
pose has 6 degrees of freedom and 6 points leave redundancy for the fit's checks."""

DEFAULT_DICTIONARY = "DICT_5X5_100"

PREDICTED_FRAMES = 10
"""Tracking: frames in a row followed by refining the last corners in place before the markers are
detected again (a third of a second at 30 Hz)."""


def dictionary_names() -> tuple[str, ...]:
    """The predefined ArUco dictionaries of this OpenCV (``DICT_4X4_50`` …), each name once."""
    return tuple(sorted({n for n in dir(cv2.aruco) if n.startswith("DICT_") and n.upper() == n}))


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: ``rows`` × ``cols`` squares (along y × along x) of ``square_mm``, markers of
    ``marker_mm`` from the OpenCV dictionary ``dictionary`` (e.g. ``"DICT_5X5_100"``)."""

    dictionary: str
    rows: int
    cols: int
    square_mm: float
    marker_mm: float

    @property
    def corner_rows(self) -> int:
        return self.rows - 1

    @property
    def corner_cols(self) -> int:
        return self.cols - 1

    @property
    def n_corners(self) -> int:
        return (self.rows - 1) * (self.cols - 1)

    def points(self) -> Array:
        """Pattern points (N, 3), platform frame, mm: point k is OpenCV's corner id k (module docstring)."""
        return pattern_grid(self.corner_rows, self.corner_cols, self.square_mm)

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board (cached; OpenCV ≥ 4.6's pattern, not the legacy one)."""
        return _board(self.dictionary, self.rows, self.cols, float(self.square_mm), float(self.marker_mm))

    def to_json(self) -> dict:
        """The robot description's ``pattern`` (contract §7)."""
        return {
            "type": "charuco",
            "dictionary": self.dictionary,
            "rows": self.rows,
            "cols": self.cols,
            "square_mm": self.square_mm,
            "marker_mm": self.marker_mm,
        }


@lru_cache(maxsize=16)
def _board(dictionary: str, rows: int, cols: int, square: float, marker: float) -> cv2.aruco.CharucoBoard:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    # OpenCV logs a warning to stderr when the white rim around a marker is thin; the contract only
    # asks 0 < marker < square, and a CLI error must stay one line: keep OpenCV quiet here.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    try:
        board = cv2.aruco.CharucoBoard((cols, rows), square, marker, d)
    finally:
        cv2.utils.logging.setLogLevel(level)
    board.setLegacyPattern(False)
    return board


def check_charuco(dictionary: object, rows: object, cols: object, square_mm: object, marker_mm: object,
                  *, where: str = "") -> CharucoSpec:  # fmt: skip
    """A validated :class:`CharucoSpec`, or :class:`InputError` naming ``where`` (a JSON path or
    the CLI options) and what to do."""
    w = f"{where}: " if where else ""
    names = dictionary_names()
    if not (isinstance(dictionary, str) and dictionary.startswith("DICT_") and hasattr(cv2.aruco, dictionary)):
        raise InputError(
            f"{w}unknown ArUco dictionary {dictionary!r}: use an OpenCV name such as {DEFAULT_DICTIONARY} "
            f"(one of {', '.join(names)})"
        )
    for name, v in (("rows", rows), ("cols", cols)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 3:
            raise InputError(f"{w}{name}: a ChArUco board needs an integer ≥ 3 squares, got {v!r}")
    for name, v in (("square_mm", square_mm), ("marker_mm", marker_mm)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
            raise InputError(f"{w}{name}: expected a positive number of mm, got {v!r}")
    if not marker_mm < square_mm:
        raise InputError(f"{w}marker_mm ({marker_mm}) must be smaller than square_mm ({square_mm})")
    spec = CharucoSpec(dictionary, int(rows), int(cols), float(square_mm), float(marker_mm))
    n_markers = (spec.rows * spec.cols) // 2
    size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).bytesList.shape[0]
    if n_markers > size:
        raise InputError(
            f"{w}a {rows} × {cols}-square board needs {n_markers} markers but {dictionary} has {size}: "
            "use a larger dictionary (e.g. DICT_5X5_250) or fewer squares"
        )
    return spec


# ------------------------------------------------------------------------------ one image
@dataclass(frozen=True)
class CharucoDetection:
    """Corners of one image: ``ids`` (M,) pattern point indices, ascending, and ``corners`` (M, 2)
    distorted pixels; ``status`` ``ok`` or ``not_found`` with the ``reason``."""

    status: str
    ids: Array
    corners: Array
    reason: str = ""
    markers: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "ok"


_EMPTY_IDS = np.zeros(0, int)
_EMPTY_PX = np.zeros((0, 2))


@lru_cache(maxsize=32)
def _detector(spec: CharucoSpec, thread: int) -> cv2.aruco.CharucoDetector:
    """One detector per board and thread (the service detects in its stepping thread and in request
    threads at once; an OpenCV detector object is not documented as safe to share)."""
    params = cv2.aruco.DetectorParameters()
    charuco = cv2.aruco.CharucoParameters()
    charuco.tryRefineMarkers = True  # find markers the first pass missed, from the board's layout
    return cv2.aruco.CharucoDetector(spec.board(), charuco, params)


def detect_charuco(image: np.ndarray, spec: CharucoSpec, *, min_corners: int = MIN_CORNERS) -> CharucoDetection:
    """The board's corners seen in ``image`` (grey or BGR), by id, sub-pixel refined.

    Corners within ``BORDER_MARGIN_PX`` of the image border are dropped (a cut-off board is still
    measured from the rest). ``not_found`` when fewer than ``min_corners`` remain or they lie on
    one line.
    """
    gray = as_gray(image)
    corners, ids, _, marker_ids = _detector(spec, threading.get_ident()).detectBoard(gray)
    n_markers = 0 if marker_ids is None else len(marker_ids)
    if ids is None or corners is None or len(ids) == 0:
        why = (
            "no ChArUco markers of this board were found"
            if n_markers == 0
            else (f"{n_markers} markers but no chessboard corners between them were found")
        )
        return CharucoDetection("not_found", _EMPTY_IDS, _EMPTY_PX, why + _options_hint(), n_markers)
    ids = ids.ravel().astype(int)
    px = corners.reshape(-1, 2).astype(np.float64)
    px = _refine(gray, px, ids, spec)
    h, w = gray.shape
    m = BORDER_MARGIN_PX
    keep = (px[:, 0] >= m) & (px[:, 1] >= m) & (px[:, 0] <= w - 1 - m) & (px[:, 1] <= h - 1 - m)
    keep &= (ids >= 0) & (ids < spec.n_corners)
    ids, px = ids[keep], px[keep]
    order = np.argsort(ids, kind="stable")
    ids, px = ids[order], px[order]
    if len(np.unique(ids)) != len(ids):  # never seen, but an id twice would pair the wrong corners
        return CharucoDetection("not_found", _EMPTY_IDS, _EMPTY_PX, "a corner id was detected twice", n_markers)
    why = corner_set_problem(spec, ids, min_corners=min_corners)
    if why:
        return CharucoDetection("not_found", ids, px, why, n_markers)
    return CharucoDetection("ok", ids, px, "", n_markers)


def _options_hint() -> str:
    return " (check the board options: dictionary, squares, square and marker sizes)"


def corner_set_problem(spec: CharucoSpec, ids: Array, *, min_corners: int = MIN_CORNERS) -> str:
    """Why corners ``ids`` cannot give a pose (too few, or all on one line); empty if they can."""
    if len(ids) < min_corners:
        return f"only {len(ids)} ChArUco corners found, at least {min_corners} are needed"
    xy = _points(spec)[ids, :2]
    s = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
    if s[1] < 1e-6 * max(s[0], 1.0):
        return f"the {len(ids)} ChArUco corners found lie on one line: the board's pose is undetermined"
    return ""


def _refine(gray: np.ndarray, px: Array, ids: Array, spec: CharucoSpec) -> Array:
    """``cv2.cornerSubPix`` around each corner, its window inside the gap between the corner and
    the markers of its two white squares (``(square − marker) / 2`` each way), so that no marker
    edge pulls the saddle. The scale (px per mm) is taken from the corners' own spacing."""
    if len(px) < 2:
        return px
    win, _ = _window(px, ids, spec)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
    out = cv2.cornerSubPix(gray, px.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1), crit)
    out = out.reshape(-1, 2).astype(np.float64)
    # A corner that slid further than the window (onto a marker edge) keeps OpenCV's position.
    moved = np.linalg.norm(out - px, axis=1)
    return np.where((moved <= win)[:, None], out, px)


def _window(px: Array, ids: Array, spec: CharucoSpec) -> tuple[int, float]:
    """``(cornerSubPix half-window, smallest square in px)`` for corners ``px`` (M ≥ 2, 2) of ids
    ``ids``: the window fits inside the gap between a corner and its markers on the most
    compressed part of the board (10th percentile of the local px per mm)."""
    P = _points(spec)[ids, :2]
    # px per mm near each corner: its nearest detected neighbour's image distance over the board's.
    d_img = np.linalg.norm(px[:, None] - px[None], axis=2)
    d_brd = np.linalg.norm(P[:, None] - P[None], axis=2)
    np.fill_diagonal(d_brd, np.inf)
    nearest = np.argmin(d_brd, axis=1)
    rows = np.arange(len(px))
    scale = float(np.percentile(d_img[rows, nearest] / d_brd[rows, nearest], 10))
    gap_px = 0.5 * (spec.square_mm - spec.marker_mm) * scale
    return int(np.clip(np.floor(0.9 * gap_px), 2, 11)), spec.square_mm * scale


@lru_cache(maxsize=16)
def _points(spec: CharucoSpec) -> Array:
    """:meth:`CharucoSpec.points`, cached (read-only): the tracker needs it every frame."""
    out = spec.points()
    out.setflags(write=False)
    return out


# ------------------------------------------------------------------------------ stereo
@dataclass(frozen=True)
class CharucoMeasurement(StereoMeasurement):
    """A :class:`~.measure.StereoMeasurement` of the corners seen in both images; ``ids`` (M,) is
    the pattern point index of each row of ``points_camera`` (contract §7)."""

    ids: Array = field(default_factory=lambda: _EMPTY_IDS)

    def to_json(self) -> dict:
        return {"ids": self.ids.tolist(), **super().to_json()}


def match_detections(left: CharucoDetection, right: CharucoDetection) -> tuple[Array, Array, Array]:
    """``(ids, left px, right px)`` of the corners found in both images, ids ascending."""
    common, il, ir = np.intersect1d(left.ids, right.ids, assume_unique=True, return_indices=True)
    return common, left.corners[il], right.corners[ir]


def measure_charuco_pair(
    camera: StereoCamera,
    left_image: np.ndarray,
    right_image: np.ndarray,
    spec: CharucoSpec,
    *,
    pixel_sigma: float | None = None,
    refine: bool = True,
    min_corners: int = MIN_CORNERS,
) -> CharucoMeasurement:
    """Corners seen in both images, triangulated with covariance, and the board's pose.

    The corners of both images are paired by id (the intersection), then go through the same
    triangulation, epipolar and shape checks as a chessboard's (:func:`~.measure.measure_detections`)
    with the matching subset of the pattern. :class:`~.measure.MeasurementError` says why a pair fails.
    """
    for name, img in (("left", left_image), ("right", right_image)):
        if (img.shape[1], img.shape[0]) != tuple(camera.image_size):
            raise InputError(
                f"{name} image is {img.shape[1]}×{img.shape[0]} but the stereo calibration is for "
                f"{camera.image_size[0]}×{camera.image_size[1]}"
            )
    dets = {}
    for side, img in (("left", left_image), ("right", right_image)):
        det = detect_charuco(img, spec, min_corners=min_corners)
        if not det.ok:
            raise MeasurementError(f"{side} image: {det.reason}", det.status)
        dets[side] = det
    ids, lp, rp = match_detections(dets["left"], dets["right"])
    why = corner_set_problem(spec, ids, min_corners=min_corners)
    if why:
        raise MeasurementError(f"corners seen in both images: {why.replace('found', 'in common')}", "not_found")
    try:
        m = measure_detections(camera, _points(spec)[ids], lp, rp, pixel_sigma=pixel_sigma, refine=refine)
    except MeasurementError as exc:
        if "shape" not in str(exc):
            raise
        # Found by id, the corners are the board's: a board of another size than the options say
        # is the likelier cause than the stereo calibration.
        raise MeasurementError(
            f"{exc}, or the board's squares are not {spec.square_mm:g} mm (check the square size)", exc.status
        ) from None
    return CharucoMeasurement(**{f.name: getattr(m, f.name) for f in fields(m)}, ids=ids)


def remeasure_charuco_poses(
    measurements: dict, base_dir: str | Path, camera: StereoCamera, spec: CharucoSpec
) -> tuple[dict, dict[int, str]]:
    """:func:`~.measure.remeasure_poses` for a ChArUco board: every pose's points (with ``ids``,
    per-point covariance) measured from its stereo images; failed poses are left out, with why."""

    def measure_one(left: np.ndarray, right: np.ndarray) -> CharucoMeasurement:
        return measure_charuco_pair(camera, left, right, spec)

    return remeasure_with(measurements, base_dir, camera, measure_one)


# ------------------------------------------------------------------------------ tracking
class CharucoTracker:
    """Live tracking of a ChArUco board: :meth:`process` has :class:`~.tracking.Tracker`'s interface.

    Each frame is measured as :func:`measure_charuco_pair` does; after a good frame the markers are
    searched first in a window around the last board (``window``), then in the whole frame
    (``full``). Corners come by id, so a partly covered board keeps being tracked."""

    def __init__(self, camera: StereoCamera, spec: CharucoSpec, *, pixel_sigma: float | None = None,
                 refine: bool = False):  # fmt: skip
        self.camera, self.spec, self.pixel_sigma, self.refine = camera, spec, pixel_sigma, refine
        self._last: tuple[Array, Array, Array] | None = None  # ids, left px, right px of the last board
        self._motion: tuple[Array, Array] | None = None  # left, right px moved between the last two frames
        self._predicted_run = 0  # frames in a row tracked by prediction alone

    def reset(self) -> None:
        self._last = self._motion = None
        self._predicted_run = 0

    def _detect(self, image: np.ndarray, roi) -> CharucoDetection:
        if roi is None:
            return detect_charuco(image, self.spec)
        x, y, w, h = roi
        det = detect_charuco(image[y : y + h, x : x + w], self.spec)
        return CharucoDetection(det.status, det.ids, det.corners + (x, y), det.reason, det.markers)

    def _predicted(self, frame) -> tuple[Array, Array, Array] | None:
        """The last corners moved on by the last motion and refined in place (``cornerSubPix``,
        ~1 ms instead of ~10–50 ms of marker detection), or None when a corner moved more than a
        quarter of a square from its prediction or left the image. The markers are detected again
        every :data:`PREDICTED_FRAMES` frames, so corners a hand uncovers come back and corners it
        covers are dropped (the epipolar and shape checks of the measurement catch one that slid)."""
        if self._last is None or self._predicted_run >= PREDICTED_FRAMES:
            return None
        ids, lp, rp = self._last
        motion = self._motion if self._motion is not None else (0.0, 0.0)
        w, h = self.camera.image_size
        m = BORDER_MARGIN_PX
        out = []
        for img, prev, step in ((frame.left, lp, motion[0]), (frame.right, rp, motion[1])):
            guess = prev + step
            if not _inside(guess, w, h, m):  # cornerSubPix refuses (raises on) a start outside the image
                return None
            gray = as_gray(img)
            win, square_px = _window(prev, ids, self.spec)
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-3)
            # cornerSubPix keeps its start when the saddle lies outside its window, so first catch up
            # with a window of 0.4 squares (marker edges inside it pull a little), then refine inside
            # the markers' gap as detection does.
            big = int(np.clip(0.4 * square_px, win, 11))
            start = guess.astype(np.float32).reshape(-1, 1, 2)
            near = cv2.cornerSubPix(gray, start.copy(), (big, big), (-1, -1), crit)
            if np.any(np.all(near == start, axis=2)):  # not a single step taken: no saddle in reach
                return None
            ref = cv2.cornerSubPix(gray, near, (win, win), (-1, -1), crit).reshape(-1, 2).astype(np.float64)
            moved = np.linalg.norm(ref - guess, axis=1)
            if moved.max() > square_px / 4 or not _inside(ref, w, h, m):
                return None
            out.append(ref)
        return ids, out[0], out[1]

    def _detected(self, frame, rois) -> tuple[Array, Array, Array]:
        dl = self._detect(frame.left, None if rois is None else rois[0])
        dr = self._detect(frame.right, None if rois is None else rois[1]) if dl.ok else dl
        if not (dl.ok and dr.ok):
            side, bad = ("right", dr) if dl.ok else ("left", dl)
            raise MeasurementError(f"{side} image: {bad.reason}", bad.status)
        return match_detections(dl, dr)

    def process(self, frame, predicted=None):
        """The platform pose in one frame (a :class:`~.tracking.TrackedPose`), or why there is none.

        ``predicted`` is the chessboard tracker's half-turn hint; ids leave nothing to resolve."""

        attempts: list[tuple[str, object]] = []
        pred = self._predicted(frame)
        if pred is not None:
            attempts.append(("predicted", pred))
        if self._last is not None:
            size = self.camera.image_size
            attempts.append(("window", (board_roi(self._last[1], size), board_roi(self._last[2], size))))
        attempts.append(("full", None))
        status, reason = "not_found", "no ChArUco board was found"
        for method, what in attempts:
            try:
                ids, lp, rp = what if method == "predicted" else self._detected(frame, what)
                why = corner_set_problem(self.spec, ids)
                if why:
                    raise MeasurementError(f"corners seen in both images: {why}", "not_found")
                m = measure_detections(
                    self.camera, _points(self.spec)[ids], lp, rp, pixel_sigma=self.pixel_sigma, refine=self.refine
                )
            except MeasurementError as exc:
                status, reason = exc.status, str(exc)
                continue
            same = self._last is not None and np.array_equal(self._last[0], ids)
            self._motion = (lp - self._last[1], rp - self._last[2]) if same else None
            self._last = (ids, lp, rp)
            self._predicted_run = self._predicted_run + 1 if method == "predicted" else 0
            return TrackedPose(frame.timestamp, True, m.T_camera_pattern, m.pose_covariance, "ok", "", method)
        self.reset()
        return TrackedPose(frame.timestamp, False, status=status, reason=reason)


def _inside(px: Array, w: int, h: int, margin: float) -> bool:
    """Every pixel (N, 2) at least ``margin`` inside a ``w`` × ``h`` image."""
    (x0, y0), (x1, y1) = px.min(axis=0), px.max(axis=0)
    return bool(x0 >= margin and y0 >= margin and x1 <= w - 1 - margin and y1 <= h - 1 - margin)


def tracker_for(camera: StereoCamera, robot, **options):
    """The tracker of ``robot``'s board (:class:`~calib_core.robot.HybridRobot`): a
    :class:`CharucoTracker` for a ChArUco board, else the chessboard :class:`~.tracking.Tracker`."""
    if robot.charuco is not None:
        return CharucoTracker(camera, robot.charuco, **options)
    return Tracker(
        camera, robot.pattern, robot.pattern_rows, robot.pattern_cols, printed_face=robot.printed_face, **options
    )
