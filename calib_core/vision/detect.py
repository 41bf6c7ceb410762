"""Chessboard corners in one image, in the pattern's order, or a stated reason why not.

Order rule (contract §1, §7): corners come row-major (``rows`` × ``cols``), x along the columns,
and point 0 is the board's −x, −y corner, whose neighbouring corner square is black. OpenCV returns
the grid starting at any corner; we fix it in two steps that never guess:

1. Handedness: with the printed side facing the platform's −z (``printed_face="-z"``, OpenCV's
   convention) the camera looks along the pattern's +z, so the pattern's x and y axes keep the
   image's orientation (``dx × dy > 0`` with y down); with ``"+z"`` the camera looks along −z and
   the image shows the pattern mirrored (``dx × dy < 0``). A grid with the other handedness is
   the same grid read mirrored: its columns are reversed.
2. The half turn, by the colours. With one square count even and the other odd (e.g. 7 × 10) a
   half turn swaps the colours: every inner corner's (−x, −y)/(+x, +y) diagonal is dark when
   ``i + j`` is even (the vote of all corners), and the corner square beyond point 0 is black,
   the one beyond the last point white. One witness, or two that agree, decide; if they
   contradict each other or neither is clear, the colours do not decide. Then (and always on
   boards whose square counts are both even or both odd, symmetric under a half turn) the
   corners come in a geometric convention (point 0 is the end of the grid nearer the image's
   top) with ``ambiguous=True``: the caller resolves it (the other image, the robot's
   kinematics, the last tracked pose), never by chance.

Detectors: ``classic`` = ``cv2.findChessboardCorners``, ``cv2.cornerSubPix``, then (``refine="model"``,
the default) :func:`subpixel.refine_corners`: a blurred-saddle model fitted to the pixels around
every corner, which estimates each corner's blur, contrast and illumination itself instead of
relying on the image looking like ours (``refine="cornersubpix"`` stops after cornerSubPix); a
corner whose patch is not a saddle makes the frame ``inconsistent``. ``sb`` =
``cv2.findChessboardCornersSB`` with ``CALIB_CB_ACCURACY`` (~30–110× slower). Accuracy against both
on independent renders and real photographs: benchmarks/results/corners.md. For tracking,
``roi`` restricts the search to a window around the last known board.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from ..errors import InputError
from ..se3 import Array
from .subpixel import grid_angles, grid_spacing, refine_corners

STATUSES = ("ok", "not_found", "partial", "blurred", "ambiguous", "inconsistent")
DETECTORS = ("classic", "sb")
REFINERS = ("model", "cornersubpix")  # the classic detector's sub-pixel step (see subpixel.py)
BORDER_MARGIN_PX = 3.0  # corners closer to the image border are not trusted (board cut off)
MIN_SHARPNESS = 0.12  # median edge-profile steepness at the corners below which a frame is "blurred"


@dataclass(frozen=True)
class BoardDetection:
    """A detection: ``corners`` (rows·cols, 2) distorted pixels in pattern order when ``ok``.

    With ``ambiguous`` the order is the §1 order or its exact reverse (a half turn): see
    :func:`order_corners`."""

    status: str
    corners: Array | None = None
    sharpness: float = float("nan")
    reason: str = ""
    ambiguous: bool = False  # ok, but the colours do not tell the half turn: ``corners`` in the geometric convention

    @property
    def ok(self) -> bool:
        return self.status == "ok"


PRINTED_FACES = ("-z", "+z")


def check_printed_face(face: str) -> str:
    """``face`` if it is ``"-z"`` or ``"+z"`` (contract §7), else :class:`InputError`."""
    if face not in PRINTED_FACES:
        raise InputError(f"the printed face must be '-z' or '+z', got {face!r}")
    return face


def check_board(rows: int, cols: int, *, symmetric_ok: bool = False) -> None:
    """Refuse boards whose colours do not fix the corner order under a half turn (unless
    ``symmetric_ok``: stereo calibration needs only left/right consistency)."""
    if rows < 2 or cols < 2:
        raise InputError(f"the board needs at least 2 × 2 inner corners, got {rows} × {cols}")
    if not symmetric_ok and (rows + cols) % 2 == 0:
        raise InputError(
            f"a {rows + 1} × {cols + 1}-square board looks the same after a half turn, so its corner "
            "order cannot be told from the image: use a board with one even and one odd square count "
            "(e.g. 7 × 10 squares, 6 × 9 inner corners)"
        )


def as_gray(image: np.ndarray) -> np.ndarray:
    """An 8-bit single-channel view of ``image`` (grey, BGR or BGRA; 8 or 16 bit)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def _patch_mean(gray: np.ndarray, centre: Array, radius: float) -> float:
    x0, y0 = round(centre[0] - radius), round(centre[1] - radius)
    x1, y1 = round(centre[0] + radius) + 1, round(centre[1] + radius) + 1
    h, w = gray.shape
    if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
        return float("nan")
    patch = gray[max(y0, 0) : min(y1, h), max(x0, 0) : min(x1, w)]
    return float(patch.mean()) if patch.size else float("nan")


HALF_TURN_VOTE = 0.25
"""Smallest mean polarity of the inner corners (in units of the board's contrast) that decides the half turn."""


def order_corners(
    gray: np.ndarray, corners: Array, rows: int, cols: int, *, printed_face: str = "-z"
) -> tuple[Array, bool]:
    """Put detector corners (rows·cols, 2) into pattern order: ``(ordered, ambiguous)``.

    ``ambiguous`` True: the colours do not tell the half turn (or the board is symmetric under
    it); ``ordered`` is then the geometric convention (:func:`half_turn_convention`), the §1
    order or its exact reverse.
    """
    g = corners.reshape(rows, cols, 2).copy()
    dx, dy = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    handed = 1.0 if printed_face == "-z" else -1.0  # "+z": the image shows the pattern mirrored
    if handed * (dx[0] * dy[1] - dx[1] * dy[0]) < 0:  # mirrored reading: reverse the columns
        g = g[:, ::-1]
    if (rows + cols) % 2 == 0:  # symmetric under a half turn: no colour can decide
        return half_turn_convention(g.reshape(-1, 2), rows, cols), True
    vote = _half_turn_vote(gray, g, rows, cols)  # > 0: as read; < 0: half turn
    # The corner squares beyond point 0 and beyond the last point (outside the grid).
    c0 = g[0, 0] - 0.5 * (g[0, 1] - g[0, 0]) - 0.5 * (g[1, 0] - g[0, 0])
    c1 = g[-1, -1] + 0.5 * (g[-1, -1] - g[-1, -2]) + 0.5 * (g[-1, -1] - g[-2, -1])
    radius = 0.2 * min(np.linalg.norm(g[0, 1] - g[0, 0]), np.linalg.norm(g[1, 0] - g[0, 0]))
    i0, i1 = _patch_mean(gray, c0, radius), _patch_mean(gray, c1, radius)
    # The board's own contrast: the two squares either side of the first inner edge.
    a = _patch_mean(gray, 0.5 * (g[0, 0] + g[1, 1]), radius)
    b = _patch_mean(gray, 0.5 * (g[0, 1] + g[1, 2]) if cols > 2 else 0.5 * (g[1, 0] + g[2, 1]), radius)
    contrast = abs(a - b)
    squares = 0
    if np.isfinite([i0, i1, contrast]).all() and abs(i0 - i1) >= 0.25 * max(contrast, 1.0):
        squares = 1 if i0 < i1 else -1  # point 0's square is the black one: as read
    votes = 1 if vote > HALF_TURN_VOTE else -1 if vote < -HALF_TURN_VOTE else 0
    if votes * squares < 0 or votes == squares == 0:  # they contradict each other, or neither speaks
        return half_turn_convention(g.reshape(-1, 2), rows, cols), True
    if (votes or squares) < 0:  # the reading is rotated by a half turn
        g = g[::-1, ::-1]
    return g.reshape(-1, 2), False


def half_turn_convention(corners: Array, rows: int, cols: int) -> Array:
    """Of a grid (rows·cols, 2) and its reverse (the half turn), the one whose point 0 lies nearer
    the image's top (smaller y; on a tie, smaller x). Two nearly parallel cameras agree on it
    unless the grid's diagonal is nearly horizontal; callers check that (:mod:`.measure`)."""
    d = corners[-1] - corners[0]
    if d[1] < 0 or (abs(d[1]) < 1e-9 and d[0] < 0):
        return corners[::-1].copy()
    return corners


def _half_turn_vote(gray: np.ndarray, g: Array, rows: int, cols: int) -> float:
    """Mean polarity of the inner corners in units of the board's contrast: ≈ +1 when the grid
    ``g`` (rows, cols, 2) is in the §1 order, ≈ −1 when it is read rotated by a half turn (on
    boards with one square count even and the other odd), ≈ 0 when the colours do not tell."""
    g = g.astype(np.float32)
    dx, dy = _grid_step(g, 1), _grid_step(g, 0)
    pts = g + (_QUADRANTS[:, 0, None, None, None] * dx + _QUADRANTS[:, 1, None, None, None] * dy) / np.float32(3)
    samples = cv2.remap(gray, pts.reshape(4 * rows, cols, 2), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mm, pp, mp, pm = samples.reshape(4, rows, cols).astype(np.float64)
    contrast = max(float(samples.max()) - float(samples.min()), 1.0)
    polarity = ((mp + pm) - (mm + pp)) / 2 * _expected_polarity(rows, cols)
    return float(np.mean(polarity) / contrast)


def corner_sharpness(gray: np.ndarray, corners: Array, spacing_px: float) -> float:
    """Median normalised gradient at the corners: ~1/(edge width in px); small when blurred.

    Computed on the board's bounding box only (a full-frame Sobel costs ~4 ms at 1280 × 960).
    """
    h, w = gray.shape
    r = max(int(0.25 * spacing_px), 1)  # the strongest gradient within a quarter square of a corner
    x0, y0 = max(int(corners[:, 0].min()) - r - 1, 0), max(int(corners[:, 1].min()) - r - 1, 0)
    x1, y1 = min(int(corners[:, 0].max()) + r + 2, w), min(int(corners[:, 1].max()) + r + 2, h)
    crop = gray[y0:y1, x0:x1]
    mag = cv2.magnitude(cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3)) / 8.0
    ch, cw = crop.shape
    vals = []
    for x, y in corners - (x0, y0):
        xi, yi = round(x), round(y)
        patch = mag[max(yi - r, 0) : min(yi + r + 1, ch), max(xi - r, 0) : min(xi + r + 1, cw)]
        if patch.size:
            vals.append(float(patch.max()))
    peak = float(np.median(vals)) if vals else 0.0
    lo, hi = np.percentile(crop, [5, 95])  # normalise by the board's own contrast: exposure-free
    return peak / max(hi - lo, 1.0)


def detect_board(
    image: np.ndarray,
    rows: int,
    cols: int,
    *,
    detector: str = "classic",
    roi: tuple[int, int, int, int] | None = None,
    min_sharpness: float = MIN_SHARPNESS,
    thorough: bool = True,
    printed_face: str = "-z",
    refine: str = "model",
) -> BoardDetection:
    """Find the ``rows`` × ``cols`` inner corners in ``image``; ``roi = (x, y, w, h)`` limits the search.

    ``thorough=False`` (tracking) skips the slow adaptive-threshold retry of the classic detector.
    ``printed_face`` (contract §7): the pattern side the board is printed on, ``"-z"`` or ``"+z"``.
    A board whose half turn the colours cannot tell is ``ok`` with ``ambiguous=True``.
    ``refine``: the classic detector's sub-pixel step, ``"model"`` (cornerSubPix, then the
    blurred-saddle fit of :mod:`subpixel`) or ``"cornersubpix"`` (cornerSubPix only).
    """
    if detector not in DETECTORS:
        raise InputError(f"unknown detector {detector!r}: choose one of {', '.join(DETECTORS)}")
    check_printed_face(printed_face)
    if refine not in REFINERS:
        raise InputError(f"unknown corner refinement {refine!r}: choose one of {', '.join(REFINERS)}")
    gray = as_gray(image)
    h, w = gray.shape
    x0 = y0 = 0
    view = gray
    if roi is not None:
        x0, y0 = max(int(roi[0]), 0), max(int(roi[1]), 0)
        x1, y1 = min(int(roi[0] + roi[2]), w), min(int(roi[1] + roi[3]), h)
        if x1 - x0 < 16 or y1 - y0 < 16:
            return BoardDetection("not_found", reason="the search window lies outside the image")
        view = gray[y0:y1, x0:x1]
    size = (cols, rows)
    if detector == "sb":
        found, corners = cv2.findChessboardCornersSB(view, size, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    else:
        # Plain global threshold first: on our frames it finds every board in ~3 ms and gives up on
        # a cut-off board in ~30 ms. Adaptive thresholding copes with uneven light but can spend
        # seconds on a cut-off board, so it is the fallback of one-shot measurements only
        # (``thorough``), never of the tracking loop. (CALIB_CB_FAST_CHECK rejects boards with
        # squares of ~12 px, which the full search finds.)
        found, corners = cv2.findChessboardCorners(view, size, flags=0)
        if not found and (thorough or roi is not None):
            # Squares of ≲ 8 px (a small board seen obliquely) defeat the quad finder; twice the
            # resolution does not. Corners are refined at the native resolution below.
            big = cv2.resize(view, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
            found, corners = cv2.findChessboardCorners(big, size, flags=0)
            if found:
                corners = (corners - 0.5) / 2  # pixel centres: x_native = (x_big + 0.5) / 2 − 0.5
        if not found and thorough:
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            found, corners = cv2.findChessboardCorners(view, size, flags=flags)
    if not found or corners is None or len(corners) != rows * cols:
        return BoardDetection("not_found", reason="no chessboard of that size was found")
    corners = corners.reshape(-1, 2).astype(np.float64)
    grid = corners.reshape(rows, cols, 2)
    steps = np.concatenate(
        [np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(), np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel()]
    )
    # The window must fit the smallest squares (a tilted board's far side), not the typical ones:
    # a window reaching the next corner makes cornerSubPix converge on the wrong saddle.
    spacing = float(np.percentile(steps, 5))
    not_saddle = ""
    if detector == "classic":
        # Half the square is the widest window that never straddles the next corner.
        win = int(np.clip(0.4 * spacing, 2, 11))
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 1e-3)
        corners = cv2.cornerSubPix(view, corners.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1), crit)
        corners = corners.reshape(-1, 2).astype(np.float64)
        if refine == "model":
            # cornerSubPix brings every corner within a few tenths of a pixel: the model's start.
            fit = refine_corners(
                view, corners, spacing=grid_spacing(corners, rows, cols), angles=grid_angles(corners, rows, cols)
            )
            if not fit.all_ok:  # reported after the border and blur checks, which name the cause better
                k = int(np.flatnonzero(~fit.ok)[0])
                not_saddle = (
                    f"{int((~fit.ok).sum())} corners do not look like a chessboard saddle (first: detector "
                    f"corner {k}): a reflection, a smudge or a partly hidden board"
                )
            corners = np.where(fit.ok[:, None], fit.corners, corners)
    corners += (x0, y0)
    inside = (
        (corners[:, 0] >= BORDER_MARGIN_PX)
        & (corners[:, 1] >= BORDER_MARGIN_PX)
        & (corners[:, 0] <= w - 1 - BORDER_MARGIN_PX)
        & (corners[:, 1] <= h - 1 - BORDER_MARGIN_PX)
    )
    if not inside.all():
        return BoardDetection("partial", reason="the board touches the image border")
    sharp = corner_sharpness(gray, corners, spacing)
    if sharp < min_sharpness:
        return BoardDetection("blurred", sharpness=sharp, reason=f"the image is too blurred (sharpness {sharp:.2f})")
    if not_saddle:
        return BoardDetection("inconsistent", sharpness=sharp, reason=not_saddle)
    ordered, ambiguous = order_corners(gray, corners, rows, cols, printed_face=printed_face)
    why = verify_grid(gray, ordered, rows, cols, either_half_turn=ambiguous)
    if why:
        return BoardDetection("inconsistent", sharpness=sharp, reason=why)
    reason = "the colours do not tell the board's half turn (ambiguous order)" if ambiguous else ""
    return BoardDetection("ok", ordered, sharp, reason, ambiguous)


def verify_grid(
    gray: np.ndarray, corners: Array, rows: int, cols: int, *, min_contrast: float = 0.3, either_half_turn: bool = False
) -> str:
    """Check that ordered corners (rows·cols, 2) sit on the board's saddles with the right colours.

    ``either_half_turn``: the order may be the reverse (an ambiguous half turn): the colours are
    then checked up to one sign for the whole board.

    Around corner (i, j) the squares on its (−x, −y)/(+x, +y) diagonal are black when i + j is
    even and white when odd (contract §1), the other diagonal the opposite. Sampling the four
    quadrant centres (a third of a square out along the grid's own axes) catches corners that
    slid to a neighbouring saddle (the colours swap), a grid shifted by whole squares (the outer
    corners' outer quadrants fall on the white margin) and frames without a board (no contrast).
    Returns an empty string when every corner passes, else the reason.
    """
    g = corners.reshape(rows, cols, 2).astype(np.float32)
    dx, dy = _grid_step(g, 1), _grid_step(g, 0)  # image steps along the columns (pattern +x) and rows (+y)
    # The four quadrant centres of every corner, sampled by one remap: (4, rows, cols).
    pts = g + (_QUADRANTS[:, 0, None, None, None] * dx + _QUADRANTS[:, 1, None, None, None] * dy) / np.float32(3)
    samples = cv2.remap(gray, pts.reshape(4 * rows, cols, 2), None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    mm, pp, mp, pm = samples.reshape(4, rows, cols).astype(np.float64)
    lo, hi = float(samples.min()), float(samples.max())
    contrast = max(hi - lo, 1.0)
    polarity = ((mp + pm) - (mm + pp)) / 2 * _expected_polarity(rows, cols)
    if either_half_turn and np.median(polarity) < 0:
        polarity = -polarity
    same_diagonals = (np.abs(mm - pp) < 0.5 * contrast) & (np.abs(mp - pm) < 0.5 * contrast)
    bad = ~((polarity > min_contrast * contrast) & same_diagonals)
    if hi - lo < 20:  # grey levels: no board-like contrast at all
        return "no chessboard contrast at the corners"
    if bad.any():
        k = int(np.flatnonzero(bad.ravel())[0])
        return f"{int(bad.sum())} corners do not sit on the board's saddles (first: corner {k})"
    return ""


def _grid_step(g: Array, axis: int) -> Array:
    """``np.gradient(g, axis=axis)`` (central differences, one-sided at the ends) for a (rows, cols,
    2) grid, by slicing: ``np.gradient``'s generality costs ~30 µs a call, ten times the arithmetic."""
    out = np.empty_like(g)
    if axis == 0:
        out[1:-1] = (g[2:] - g[:-2]) / 2.0
        out[0], out[-1] = g[1] - g[0], g[-1] - g[-2]
    else:
        out[:, 1:-1] = (g[:, 2:] - g[:, :-2]) / 2.0
        out[:, 0], out[:, -1] = g[:, 1] - g[:, 0], g[:, -1] - g[:, -2]
    return out


_QUADRANTS = np.array([[-1, -1], [1, 1], [-1, 1], [1, -1]], np.float32)  # (sx, sy): mm, pp, mp, pm


@lru_cache(maxsize=8)
def _expected_polarity(rows: int, cols: int) -> Array:
    """+1 where corner (i, j)'s (−,−)/(+,+) diagonal is the dark one (i + j even), else −1 (read-only)."""
    i, j = np.mgrid[0:rows, 0:cols]
    out = np.where((i + j) % 2 == 0, 1.0, -1.0)
    out.setflags(write=False)
    return out


def board_roi(corners: Array, image_size: tuple[int, int], *, grow: float = 0.5) -> tuple[int, int, int, int]:
    """Search window (x, y, w, h) around corners (N, 2), grown by ``grow`` × its size on every side."""
    lo, hi = corners.min(axis=0), corners.max(axis=0)
    pad = grow * (hi - lo) + 20
    x0, y0 = np.maximum(lo - pad, 0).astype(int)
    x1 = int(min(hi[0] + pad[0], image_size[0]))
    y1 = int(min(hi[1] + pad[1], image_size[1]))
    return int(x0), int(y0), x1 - int(x0), y1 - int(y0)
