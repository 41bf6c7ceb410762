"""Camera sources and the live tracking loop: timestamped platform poses with validity and age.

Sources share one small interface (:class:`FrameSource`): ``read()`` returns a
:class:`StereoFrame` (both images and the capture time) or ``None`` when there is nothing (more).

- :class:`SyntheticSource`: renders the chessboard at poses from a callable (the simulator; the
  default, so the product runs without hardware).
- :class:`VideoCaptureSource`: two OpenCV devices, or one device delivering side-by-side frames.
- :class:`FolderSource`: replays ``NAME_left`` / ``NAME_right`` image pairs.

:class:`Tracker` turns frames into :class:`TrackedPose` values. Per frame it tries, cheapest
first: (1) refine the corners predicted from the last pose in place (``cornerSubPix`` around each
prediction — the board moves little between frames — then, with ``subpixel="model"``, the
blurred-saddle fit of :mod:`subpixel` in a smaller window), accepted only if every corner stayed close
to its prediction and the two images still agree epipolarly; (2) detect in a window around the
last board; (3) detect in the whole frame. A pose is ``valid`` only from a frame where the
whole pipeline succeeded; consumers check :meth:`TrackedPose.age` against their own limit (the
safety supervisor refuses stale poses).

Orientation continuity: step (1) keeps the corners' order from frame to frame. A detection whose
half turn neither image's colours tell (contract §7) is resolved by the pose the caller predicts
(``process(frame, predicted=T_camera_platform)``, e.g. from the kinematics) or else by the last
valid pose (at most ``CONTINUITY_S`` old): the order whose pose is within 60° of it wins (the
other is then more than 120° away). Without either, or when neither order is near, the frame is
``ambiguous`` (not valid): never a silent flip.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from ..errors import HybridCalError, InputError
from ..se3 import Array
from .camera import StereoCamera
from .detect import REFINERS, BoardDetection, board_roi, check_board, check_printed_face, detect_board, verify_grid
from .measure import MeasurementError, align_half_turns, measure_detections, read_image, resolve_half_turn
from .subpixel import grid_angles, grid_spacing, refine_corners

CONTINUITY_S = 1.0
"""The last valid pose resolves an ambiguous half turn if it is at most this old (s, source clock)."""
TRACK_MAX_RADIUS = 6.0  # px: the saddle fit's window on the predicted path (cost ∝ its area)
TRACK_MAX_ITER = 4  # the prediction was refined by cornerSubPix already: the fit starts close


class CameraError(HybridCalError):
    """A camera source cannot be opened or stopped delivering frames."""

    exit_code = 5


@dataclass(frozen=True)
class StereoFrame:
    left: np.ndarray
    right: np.ndarray
    timestamp: float  # seconds on the source's clock (monotonic), time of capture


class FrameSource(Protocol):
    def read(self) -> StereoFrame | None: ...

    def close(self) -> None: ...


# --------------------------------------------------------------------------------- sources
class SyntheticSource:
    """Rendered frames of the chessboard at ``pose_at(t)`` (T_camera_platform, or None if hidden)."""

    def __init__(
        self,
        camera: StereoCamera,
        pattern_rows: int,
        pattern_cols: int,
        square_mm: float,
        pose_at: Callable[[float], Array | None],
        *,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
        **render_options,
    ):
        from .render import render_pair  # the renderer is only needed by this source

        self._render = render_pair
        self.camera = camera
        self.rows, self.cols, self.square = pattern_rows, pattern_cols, square_mm
        self.pose_at = pose_at
        self.clock = clock
        self.rng = np.random.default_rng(seed)
        self.options = render_options

    def read(self) -> StereoFrame | None:
        t = self.clock()
        T = self.pose_at(t)
        if T is None:  # nothing in view: an empty (background) frame
            w, h = self.camera.image_size
            blank = np.full((h, w), 40, np.uint8)
            return StereoFrame(blank, blank.copy(), t)
        left, right = self._render(self.camera, T, self.rows, self.cols, self.square, rng=self.rng, **self.options)
        return StereoFrame(left, right, t)

    def close(self) -> None:
        pass


class VideoCaptureSource:
    """Two OpenCV capture devices (``left``, ``right``), or one side-by-side device (``right=None``)."""

    def __init__(self, left: int | str, right: int | str | None = None, *, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self.caps = [cv2.VideoCapture(left)] + ([cv2.VideoCapture(right)] if right is not None else [])
        for name, cap in zip(("left", "right"), self.caps, strict=False):
            if not cap.isOpened():
                self.close()
                raise CameraError(f"cannot open the {name} camera ({left if name == 'left' else right})")

    def read(self) -> StereoFrame | None:
        # grab() both first, retrieve() after: the two exposures are as close in time as the
        # devices allow (a hardware trigger is better still).
        if not all(cap.grab() for cap in self.caps):
            return None
        t = self.clock()
        frames = [cap.retrieve()[1] for cap in self.caps]
        if any(f is None for f in frames):
            return None
        if len(frames) == 1:  # side by side
            f = frames[0]
            half = f.shape[1] // 2
            frames = [f[:, :half], f[:, half:]]
        return StereoFrame(frames[0], frames[1], t)

    def close(self) -> None:
        for cap in self.caps:
            cap.release()


class FolderSource:
    """Replays image pairs from a folder in name order, timestamped at ``fps`` (or when read)."""

    def __init__(self, folder: str | Path, *, fps: float | None = None, clock: Callable[[], float] = time.monotonic):
        from .stereo_calibration import find_pairs

        self.pairs = find_pairs(folder)
        self.fps = fps
        self.clock = clock
        self.index = 0

    def read(self) -> StereoFrame | None:
        if self.index >= len(self.pairs):
            return None
        _, lpath, rpath = self.pairs[self.index]
        t = self.index / self.fps if self.fps else self.clock()
        self.index += 1
        return StereoFrame(read_image(lpath), read_image(rpath), t)

    def close(self) -> None:
        pass


# -------------------------------------------------------------------------------- tracking
@dataclass(frozen=True)
class TrackedPose:
    """One tracking result. ``T_camera_platform`` is None unless ``valid``."""

    timestamp: float  # capture time of the frame it comes from (source clock)
    valid: bool
    T_camera_platform: Array | None = None
    covariance: Array | None = None  # (6, 6) of a left perturbation (v, w), camera frame
    status: str = "ok"
    reason: str = ""
    method: str = ""  # "predicted", "window" or "full": which step of the tracker succeeded

    def age(self, now: float) -> float:
        """Seconds since the frame was captured."""
        return now - self.timestamp

    def fresh(self, now: float, max_age_s: float) -> bool:
        """Valid and not older than ``max_age_s``."""
        return self.valid and self.age(now) <= max_age_s


class Tracker:
    """Stereo tracking of the platform's chessboard; ``pattern`` (N, 3) in the platform frame."""

    def __init__(
        self,
        camera: StereoCamera,
        pattern: Array,
        rows: int,
        cols: int,
        *,
        detector: str = "classic",
        pixel_sigma: float | None = None,
        refine: bool = False,
        printed_face: str = "-z",
        subpixel: str = "cornersubpix",
    ):
        """``refine``: refine the pose on the pixels (measure); ``subpixel``: the corners' sub-pixel
        step, ``"cornersubpix"`` (default: the predicted path at ~4 ms a frame) or ``"model"`` (the
        blurred-saddle fit, ~3× more accurate corners but ~10× the cost of a frame, below 60 fps on
        one core: benchmarks/results/corners.md)."""
        if subpixel not in REFINERS:
            raise InputError(f"unknown corner refinement {subpixel!r}: choose one of {', '.join(REFINERS)}")
        check_board(rows, cols)
        self.subpixel = subpixel
        self.camera, self.pattern, self.rows, self.cols = camera, np.asarray(pattern, float), rows, cols
        self.detector, self.pixel_sigma, self.refine = detector, pixel_sigma, refine
        check_printed_face(printed_face)  # at construction, not on every frame's detect_board
        self.printed_face = printed_face
        self._last: tuple[Array, Array, Array] | None = None  # pose, left px, right px
        self._motion: tuple[Array, Array] | None = None  # left, right px moved between the last two frames
        self._reference: tuple[Array, float] | None = None  # last valid pose and its time (orientation continuity)

    def reset(self) -> None:
        """Forget the last board (the next frame is searched in full, and nothing resolves a half turn)."""
        self._last = None
        self._motion = None
        self._reference = None

    def _predicted(self, left_img: np.ndarray, right_img: np.ndarray) -> tuple[Array, Array] | None:
        """Corners refined in place around where they should be now: their positions in the last
        frame moved on by the last frame-to-frame motion (constant velocity), so a board moving
        smoothly by more than a third of a square per frame is still followed."""
        if self._last is None:
            return None
        _, lp, rp = self._last
        motion = self._motion if self._motion is not None else (0.0, 0.0)
        out = []
        for img, prev, step in ((left_img, lp, motion[0]), (right_img, rp, motion[1])):
            guess = prev + step
            grid = prev.reshape(self.rows, self.cols, 2)
            step_x = grid[:, 1:] - grid[:, :-1]
            spacing = _median(np.hypot(step_x[..., 0], step_x[..., 1]).ravel())
            win = min(max(int(0.4 * spacing), 2), 11)
            gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            if not self._all_inside(guess):
                return None
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-3)
            ref = cv2.cornerSubPix(gray, guess.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1), crit)
            ref = ref.reshape(-1, 2).astype(np.float64)
            if self.subpixel == "model":
                fit = refine_corners(
                    gray,
                    ref,
                    spacing=grid_spacing(ref, self.rows, self.cols),
                    angles=grid_angles(ref, self.rows, self.cols),
                    max_radius=TRACK_MAX_RADIUS,
                    max_iter=TRACK_MAX_ITER,
                )
                if not fit.all_ok:  # not a board any more where it was: detect instead
                    return None
                ref = fit.corners
            # A corner that moved by a third of a square from where it was expected may have
            # jumped to a neighbour, and cornerSubPix "refines" happily on a frame without a
            # board: detect instead.
            moved = ref - guess
            if float(np.max(np.hypot(moved[:, 0], moved[:, 1]))) > spacing / 3 or not self._all_inside(ref):
                return None
            if verify_grid(gray, ref, self.rows, self.cols):
                return None
            out.append(ref)
        return out[0], out[1]

    def _all_inside(self, pixels: Array, margin: float = 3.0) -> bool:
        """``camera.in_image(pixels, margin).all()`` from the corners' bounding box (two numpy
        calls instead of eight: this runs four times a tracked frame)."""
        (x0, y0), (x1, y1) = pixels.min(axis=0).tolist(), pixels.max(axis=0).tolist()
        w, h = self.camera.image_size
        return x0 >= margin and y0 >= margin and x1 <= w - 1 - margin and y1 <= h - 1 - margin

    def _detect(self, img: np.ndarray, roi) -> BoardDetection:
        return detect_board(
            img,
            self.rows,
            self.cols,
            detector=self.detector,
            roi=roi,
            thorough=False,
            printed_face=self.printed_face,
            refine=self.subpixel,
        )

    def process(
        self, frame: StereoFrame, *, predicted: Array | Callable[[], Array | None] | None = None
    ) -> TrackedPose:
        """The platform pose in one frame (or why there is none).

        ``predicted``: the ``T_camera_platform`` (4, 4) the caller expects (e.g. the kinematics
        with the calibration in force), or a callable giving it (evaluated only when needed); it
        resolves a detection whose half turn is ambiguous."""
        attempts = []
        pred = self._predicted(frame.left, frame.right)
        if pred is not None:
            attempts.append(("predicted", lambda: pred))
        if self._last is not None:
            size, (_, lp, rp) = self.camera.image_size, self._last  # the last board, whenever it runs
            attempts.append(("window", lambda: self._both(frame, (board_roi(lp, size), board_roi(rp, size)))))
        attempts.append(("full", lambda: self._both(frame, (None, None))))
        status, reason = "not_found", "no chessboard of that size was found"
        for name, attempt in attempts:
            got = attempt()
            if isinstance(got, BoardDetection):
                status, reason = got.status, got.reason
                continue
            try:
                m = self._measure(got, frame.timestamp, predicted)
            except MeasurementError as exc:
                status, reason = exc.status, str(exc)
                continue
            if self._last is not None:
                self._motion = (m.left_px - self._last[1], m.right_px - self._last[2])
            self._last = (m.T_camera_pattern, m.left_px, m.right_px)
            self._reference = (m.T_camera_pattern, frame.timestamp)
            return TrackedPose(frame.timestamp, True, m.T_camera_pattern, m.pose_covariance, "ok", "", name)
        self._last = self._motion = None
        return TrackedPose(frame.timestamp, False, status=status, reason=reason)

    def _measure(self, got, timestamp: float, predicted: Array | None):
        """The measurement of ``got``: pixels in order (predicted path) or two detections, whose
        ambiguous half turn is resolved by ``predicted`` or the last valid pose, else refused."""
        if not isinstance(got[0], BoardDetection):
            return measure_detections(
                self.camera, self.pattern, got[0], got[1], pixel_sigma=self.pixel_sigma, refine=self.refine
            )
        left, right, ambiguous = align_half_turns(self.camera, got[0], got[1])
        m = measure_detections(
            self.camera,
            self.pattern,
            left,
            right,
            pixel_sigma=self.pixel_sigma,
            refine=self.refine,
            half_turn_ambiguous=ambiguous,
        )
        if not ambiguous:
            return m
        reference = predicted() if callable(predicted) else predicted
        if reference is None and self._reference is not None and timestamp - self._reference[1] <= CONTINUITY_S:
            reference = self._reference[0]
        if reference is None:
            raise MeasurementError(
                "the board's half turn is ambiguous and there is no recent pose or prediction to resolve it",
                "ambiguous",
            )
        resolved, why = resolve_half_turn(
            self.camera, self.pattern, m, reference, pixel_sigma=self.pixel_sigma, refine=self.refine
        )
        if resolved is None:
            raise MeasurementError(why, "ambiguous")
        return resolved

    def _both(self, frame: StereoFrame, rois) -> tuple[BoardDetection, BoardDetection] | BoardDetection:
        dl = self._detect(frame.left, rois[0])
        if not dl.ok:
            return dl
        dr = self._detect(frame.right, rois[1])
        if not dr.ok:
            return dr
        return dl, dr


def _median(values: Array) -> float:
    """``np.median`` of a 1-D array, from one sort (np.median's generality costs ~5× that at 48 values)."""
    s = np.sort(values)
    n = len(s)
    return float(s[n // 2]) if n % 2 else float((s[n // 2 - 1] + s[n // 2]) / 2)


def track(source: FrameSource, tracker: Tracker, *, max_frames: int | None = None) -> Iterator[TrackedPose]:
    """Poses from every frame of ``source`` until it runs dry (or ``max_frames``)."""
    n = 0
    try:
        while max_frames is None or n < max_frames:
            frame = source.read()
            if frame is None:
                return
            n += 1
            yield tracker.process(frame)
    finally:
        source.close()


def open_source(spec: str, **kwargs) -> FrameSource:
    """A source from a short spec: ``folder:PATH``, ``device:L[,R]`` (R omitted: side by side)."""
    kind, _, arg = spec.partition(":")
    if kind == "folder":
        return FolderSource(arg, **kwargs)
    if kind == "device":
        parts = [int(p) if p.isdigit() else p for p in arg.split(",")]
        if not 1 <= len(parts) <= 2:
            raise InputError(f"device source needs one or two devices, got {arg!r}")
        return VideoCaptureSource(parts[0], parts[1] if len(parts) == 2 else None, **kwargs)
    raise InputError(f"unknown camera source {spec!r}: use folder:PATH or device:LEFT[,RIGHT]")
