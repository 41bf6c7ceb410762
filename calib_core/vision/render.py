"""Synthetic stereo images of the chessboard, geometrically exact (for the vision front end's tests).

Frames and units as in contract §1/§4: mm, rad; ``T_camera_platform`` (4, 4) maps platform
coordinates into the camera (left camera, OpenCV axes); the right camera sees
``x_right = R · x_left + T``. The board lies in the platform's z = 0 plane, its inner corners are
``pattern_grid(rows, cols, square_mm)``, and its printed side faces the platform's −z (OpenCV's
pattern convention), so a camera sees the squares when the platform's z axis points away from it.

Method (inverse mapping, so every output pixel is computed exactly once):

1. for every output (distorted) pixel, the ideal normalised ray ``(x_n, y_n, 1)``, from
   ``cv2.undistortPoints`` over the full pixel grid, cached per camera side (~0.3 s once);
2. the ray meets the board plane where ``[x, y, 1] ∝ [r1 r2 t]⁻¹ (x_n, y_n, 1)`` (the inverse of the
   plane-to-image homography without ``K``, which ``undistortPoints`` has already removed); composed
   with the board-mm → profile-bin affine map it is one 3×3 homography, applied by
   ``cv2.perspectiveTransform``;
3. the board is point-sampled there after a low-pass with a Gaussian of ``ANTIALIAS_SIGMA`` image
   pixels (measured in texels at the board's most compressed point), which removes the aliasing
   of point sampling without moving any edge (a symmetric kernel keeps every saddle point in
   place). The board and the kernel are separable, so the low-passed board is a product of 1-D
   low-passed profiles (:class:`BoardProfiles`, a quarter texel per bin), looked up by two
   ``cv2.remap`` calls on 1-row images;
4. blend with the background by coverage (anti-aliased board outline), optical blur, additive
   Gaussian noise, rounding to ``uint8``.

Exactness: the corners found by ``cv2.findChessboardCornersSB`` in these images agree with
``StereoCamera.project`` of the true corners to ≈ 0.05 px RMS (0.2 px max, the detector's own
limit at the outer corners) without noise, and to ≈ 0.04 px RMS after ``cv2.cornerSubPix``
(tests/calib_core/vision/test_render.py); the pixel → board mapping itself is exact to ~1e-4 px.
The remaining approximations (the pre-filter's width is constant over the board while the scale
varies by a few per cent with depth and distortion) only change the blur, never a position.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np

from ..se3 import Array
from .camera import StereoCamera

ANTIALIAS_SIGMA = 0.4
"""Pre-filter σ, in output pixels (0.29 px would be a one-pixel box). Measured on the 8 test poses
(noise 0, optical blur 0.3 px; corner error vs ``StereoCamera.project``, RMS / max px; the
board's 1-D profiles, and in brackets where it differed by more than 0.005 px the bilinearly
sampled 2-D texture this renderer used before):

=====  ============================  ===================================
σ      ``findChessboardCornersSB``   SB + ``cornerSubPix`` (11×11 window)
=====  ============================  ===================================
0      0.18 / 0.68 (aliased edges)   0.23 / 0.63
0.2    0.08 / 0.31 (0.27)            0.10 / 0.27
0.4    0.05 / 0.20                   0.045 / 0.12 (0.11)
0.5    0.05 / 0.21 (0.27)            0.035 / 0.07
=====  ============================  ===================================

Above 0.4 the aliasing is gone (cornerSubPix keeps improving), but the SB detector, which prefers
sharp edges, starts to lose accuracy at the outer corners (max 0.38 px at σ 0.5 with the default
0.6 px optical blur, with the 2-D texture): 0.4 is the compromise."""

DEFAULT_LEVELS = (30.0, 220.0)
"""Grey levels of a black and a white square (printed paper under even light, not 0 and 255)."""

BACK_GREY = 128.0
"""Grey level of the back of the board (plain card: no pattern to detect)."""

_MAX_CACHED_PROFILES = 64  # per texture; each is ≈ 50 kB
_CACHE_LOCK = threading.Lock()  # the caches are shared, e.g. by a tracking thread and the main one


# ----------------------------------------------------------------------------------- texture
@dataclass(frozen=True, eq=False)
class BoardTexture:
    """The printed chessboard as an image, and where it lies on the platform.

    ``image`` (H, W) uint8 reflectance (0 black, 255 white), pixel (0, 0) at the board's −x, −y
    corner, columns along the platform's x; ``affine`` (2, 3) maps board mm ``(x, y, 1)`` (platform
    frame, z = 0) to texture pixel coordinates (OpenCV convention: (0, 0) is the centre of the
    top-left texel). ``size_mm`` is the board's outline (width along x, height along y), centred on
    the platform origin.
    """

    image: np.ndarray
    affine: Array
    rows: int
    cols: int
    square_mm: float
    size_mm: tuple[float, float]
    _profiles: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def texels_per_mm(self) -> tuple[float, float]:
        """Texture scale along x and y (texels per mm; equal up to the rounding of the size)."""
        return float(self.affine[0, 0]), float(self.affine[1, 1])

    def profiles(self, sigma_texels: float) -> BoardProfiles:
        """The board low-passed by a Gaussian of ``sigma_texels``, as 1-D profiles (see :class:`BoardProfiles`).

        σ is rounded to 0.1 texel (a few per cent of the usual 2–5 texels) so poses share
        profiles; a few dozen are cached (≈ 50 kB each, ≈ 1 ms to compute).
        """
        sigma = round(max(float(sigma_texels), 0.0), 1)
        with _CACHE_LOCK:
            hit = self._profiles.pop(sigma, None)
            if hit is not None:
                self._profiles[sigma] = hit  # least recently used first
                return hit
        hit = _board_profiles(self, sigma)
        with _CACHE_LOCK:
            if len(self._profiles) >= _MAX_CACHED_PROFILES:
                self._profiles.pop(next(iter(self._profiles)), None)
            self._profiles[sigma] = hit
        return hit


@dataclass(frozen=True)
class BoardProfiles:
    """The low-passed board as products of 1-D profiles, one per board axis.

    The board is separable: its outline's coverage is ``α(x, y) = a_x(x) a_y(y)`` and its black
    area ``e_x(x) e_y(y) + o_x(x) o_y(y)`` (even and odd squares along each axis, as
    :func:`board_texture` rasterises it), so a Gaussian low-pass — a separable kernel — of either
    is the product of the 1-D low-passed profiles. ``along_x`` (1, Nx, 3) and ``along_y``
    (1, Ny, 3) float32 hold ``(a, e, o)`` per bin of ``1 / (PROFILE_BINS_PER_TEXEL · texels/mm)``
    mm, zero beyond the outline padded for the blur's tails; ``affine`` (3, 3, homogeneous) maps
    board mm ``(x, y, 1)`` to ``(bin along x, bin along y, 1)`` (OpenCV convention: 0 is a bin's
    centre).
    Then, premultiplied by coverage, the reflectance is ``ρα = α − (e_x e_y + o_x o_y)``.
    """

    along_x: np.ndarray
    along_y: np.ndarray
    affine: Array
    half_extent_mm: tuple[float, float]  # the padded outline: |x|, |y| ≤ these where coverage > 0


PROFILE_BINS_PER_TEXEL = 4
"""Profile bins per texel of :class:`BoardTexture`: linear interpolation between bins a quarter
texel apart is exact to ~1e-3 of the board's contrast after the low-pass (σ ≥ 1 texel at the
simulator's distances), against ~1e-2 for bilinear sampling of the texture itself."""


def _board_profiles(texture: BoardTexture, sigma_texels: float) -> BoardProfiles:
    """:meth:`BoardTexture.profiles` without the cache."""
    tables, offsets, half_extents = [], [], []
    for axis, n_squares in ((0, texture.cols + 1), (1, texture.rows + 1)):
        bins_per_mm = PROFILE_BINS_PER_TEXEL * texture.texels_per_mm[axis]
        half = texture.size_mm[axis] / 2
        pad_bins = PROFILE_BINS_PER_TEXEL * (math.ceil(3.0 * sigma_texels) + 1)
        n = 2 * (math.ceil(half * bins_per_mm) + pad_bins)
        lo = -n / 2 / bins_per_mm  # board mm of the first bin's left edge
        edges = lo + np.arange(n + 1) / bins_per_mm
        even, odd = _square_measure(edges, -n_squares / 2 * texture.square_mm, n_squares, texture.square_mm)
        outline = np.diff(np.clip(edges, -half, half))
        table = np.stack([outline, even, odd], axis=-1)[None].astype(np.float32) * np.float32(bins_per_mm)
        sigma_bins = PROFILE_BINS_PER_TEXEL * sigma_texels
        if sigma_bins > 0.2:
            k = 2 * math.ceil(4.0 * sigma_bins) + 1  # a kernel along the profile only (height 1)
            table = cv2.GaussianBlur(table, (k, 1), sigma_bins, borderType=cv2.BORDER_CONSTANT)
        table.setflags(write=False)
        tables.append(table)
        offsets.append(-lo * bins_per_mm - 0.5)
        half_extents.append(-lo)
    sx, sy = (PROFILE_BINS_PER_TEXEL * v for v in texture.texels_per_mm)
    affine = np.array([[sx, 0.0, offsets[0]], [0.0, sy, offsets[1]], [0.0, 0.0, 1.0]])
    affine.setflags(write=False)
    return BoardProfiles(tables[0], tables[1], affine, (half_extents[0], half_extents[1]))


def _square_measure(edges: np.ndarray, first: float, n: int, square: float) -> tuple[np.ndarray, np.ndarray]:
    """Length (mm) of even- and odd-indexed squares in ``[edges[k], edges[k+1]]``, shapes (K,).

    Squares ``0 … n−1`` of side ``square`` start at ``first``; outside them is white margin.
    """
    t = np.clip((edges - first) / square, 0.0, n)
    full = np.floor(t)
    frac = t - full
    even_full = (full % 2) == 0
    even = np.floor((full + 1) / 2) + np.where(even_full, frac, 0.0)  # cumulative, in squares
    odd = np.floor(full / 2) + np.where(even_full, 0.0, frac)
    return np.diff(even) * square, np.diff(odd) * square


def board_texture(
    rows: int, cols: int, square_mm: float, *, px_per_mm: float = 8.0, margin_squares: float = 1.0
) -> BoardTexture:
    """The chessboard with ``rows`` × ``cols`` inner corners (so (rows+1) × (cols+1) squares).

    Square ``(a, b)`` (a = 0…rows along y, b = 0…cols along x) spans
    ``x ∈ [(b − 1 − (cols−1)/2)·s, (b − (cols−1)/2)·s]`` (y likewise with a and rows) and is black
    when ``a + b`` is even, so the square next to corner 0 (the board's −x, −y corner) is black
    (contract §1). A white margin of ``margin_squares`` squares surrounds them.

    Each texel holds the exact area fraction of white inside it (the checkerboard is separable:
    ``black = E_x E_y + O_x O_y`` with ``E``, ``O`` the 1-D measures of even and odd squares), so
    edges need not fall on texel boundaries and are not shifted by rasterisation.
    """
    if rows < 1 or cols < 1 or not square_mm > 0 or not px_per_mm > 0 or margin_squares < 0:
        raise ValueError("board_texture: rows, cols ≥ 1 and square_mm, px_per_mm > 0, margin ≥ 0 are required")
    half = np.array([((cols + 1) / 2 + margin_squares) * square_mm, ((rows + 1) / 2 + margin_squares) * square_mm])
    # An integer number of texels over the outline, so the board's edge is a texel edge (α = 1 inside).
    n_tex = np.maximum(np.round(2 * half * px_per_mm), 1).astype(int)
    scale = n_tex / (2 * half)
    measures = []
    for axis, n_sq in ((0, cols + 1), (1, rows + 1)):
        edges = np.arange(n_tex[axis] + 1) / scale[axis] - half[axis]
        e, o = _square_measure(edges, -n_sq / 2 * square_mm, n_sq, square_mm)
        measures.append((e * scale[axis], o * scale[axis]))  # fractions of a texel
    (ex, ox), (ey, oy) = measures
    black = ey[:, None] * ex[None, :] + oy[:, None] * ox[None, :]
    image = np.round(255.0 * (1.0 - black)).astype(np.uint8)
    image.setflags(write=False)
    # texel j covers x ∈ [j, j+1]/scale − half, so its centre (coordinate j) is at (j + ½)/scale − half.
    affine = np.array([[scale[0], 0.0, half[0] * scale[0] - 0.5], [0.0, scale[1], half[1] * scale[1] - 0.5]])
    return BoardTexture(image, affine, rows, cols, float(square_mm), (float(2 * half[0]), float(2 * half[1])))


_board_texture_cached = lru_cache(maxsize=8)(board_texture)


# ----------------------------------------------------------------------------- ChArUco texture
OCCLUDER_GREY = 165.0
"""Reflectance (0–255) of an occluder drawn on the board (a gloved hand, an instrument's shaft)."""


@dataclass(frozen=True)
class TextureTable:
    """A board low-passed by a Gaussian, as a 2-D table for one ``cv2.remap``: ``table`` (H, W, 2)
    float32 holds ``(α, ink)`` per texel (coverage of the board's outline, and of its black ink,
    zero beyond the outline padded for the blur's tails); ``affine`` (3, 3, homogeneous) maps board
    mm ``(x, y, 1)`` to table coordinates (OpenCV convention: 0 is a texel's centre). The
    premultiplied reflectance is ``ρα = α − ink``, as :class:`BoardProfiles`' ``e_x e_y + o_x o_y``."""

    table: np.ndarray
    affine: Array
    half_extent_mm: tuple[float, float]


@dataclass(frozen=True, eq=False)
class CharucoTexture:
    """A ChArUco board (``cv2.aruco.CharucoBoard.generateImage``) as a texture, and where it lies.

    ``image`` (H, W) uint8 reflectance with pixel (0, 0) at the board's −x, −y corner and columns
    along the platform's x; the squares have an integer number of texels, so every chessboard
    corner is a texel corner: corner id k is exactly pattern point k of
    :meth:`calib_core.vision.charuco.CharucoSpec.points` (``rows`` × ``cols`` squares of
    ``square_mm``, centred on the platform origin). ``affine`` (2, 3) maps board mm to texel
    coordinates; ``size_mm`` is the outline with its white margin. Occluders (polygons in board mm)
    are painted into ``image`` at :data:`OCCLUDER_GREY`.
    """

    image: np.ndarray
    affine: Array
    rows: int
    cols: int
    square_mm: float
    size_mm: tuple[float, float]
    _tables: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def texels_per_mm(self) -> tuple[float, float]:
        return float(self.affine[0, 0]), float(self.affine[1, 1])

    def profiles(self, sigma_texels: float) -> TextureTable:
        """The board low-passed by a Gaussian of ``sigma_texels`` (rounded to 0.2 texel; a few cached)."""
        sigma = round(max(float(sigma_texels), 0.0) * 5) / 5
        with _CACHE_LOCK:
            hit = self._tables.pop(sigma, None)
            if hit is not None:
                self._tables[sigma] = hit
                return hit
        pad = math.ceil(3.0 * sigma) + 2
        alpha = np.zeros((self.image.shape[0] + 2 * pad, self.image.shape[1] + 2 * pad, 2), np.float32)
        alpha[pad:-pad, pad:-pad, 0] = 1.0
        alpha[pad:-pad, pad:-pad, 1] = 1.0 - self.image.astype(np.float32) / np.float32(255.0)
        if sigma > 0.1:
            alpha = cv2.GaussianBlur(alpha, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        alpha.setflags(write=False)
        affine = np.vstack([self.affine, [0.0, 0.0, 1.0]])
        affine[:2, 2] += pad
        affine.setflags(write=False)
        sx, sy = self.texels_per_mm
        hit = TextureTable(alpha, affine, (self.size_mm[0] / 2 + pad / sx, self.size_mm[1] / 2 + pad / sy))
        with _CACHE_LOCK:
            if len(self._tables) >= 8:  # each is a few MB
                self._tables.pop(next(iter(self._tables)), None)
            self._tables[sigma] = hit
        return hit


def charuco_texture(
    spec,
    *,
    px_per_mm: float = 8.0,
    margin_squares: float = 0.5,
    occluders: tuple = (),
) -> CharucoTexture:
    """The texture of the ChArUco board ``spec`` (:class:`calib_core.vision.charuco.CharucoSpec`),
    ``px_per_mm`` rounded so a square is a whole number of texels, with a white margin of
    ``margin_squares`` squares; ``occluders``: polygons ((K, 2) board mm, platform frame, z = 0)
    drawn over the board, anti-aliased (cached on all of these)."""
    polys = tuple(tuple(map(tuple, np.asarray(poly, float).reshape(-1, 2).tolist())) for poly in occluders)
    return _charuco_texture(spec, float(px_per_mm), float(margin_squares), polys)


@lru_cache(maxsize=8)
def _charuco_texture(spec, px_per_mm: float, margin_squares: float, occluders: tuple) -> CharucoTexture:
    n = max(round(spec.square_mm * px_per_mm), 4)  # texels per square
    scale = n / spec.square_mm
    pad = round(margin_squares * n)
    board = spec.board().generateImage((spec.cols * n, spec.rows * n), marginSize=0, borderBits=1)
    image = np.full((spec.rows * n + 2 * pad, spec.cols * n + 2 * pad), 255, np.uint8)
    image[pad : pad + spec.rows * n, pad : pad + spec.cols * n] = board
    size = (image.shape[1] / scale, image.shape[0] / scale)
    # texel j covers x ∈ [j, j+1]/scale − size/2 (board mm), its centre (coordinate j) at (j + ½)/scale − size/2.
    affine = np.array([[scale, 0.0, size[0] / 2 * scale - 0.5], [0.0, scale, size[1] / 2 * scale - 0.5]])
    if occluders:
        shift = 4  # fillPoly's fractional bits: 1/16 texel
        mask = np.zeros(image.shape, np.uint8)
        for poly in occluders:
            xy = np.asarray(poly, float) @ affine[:, :2].T + affine[:, 2]
            cv2.fillPoly(mask, [np.round(xy * (1 << shift)).astype(np.int32)], 255, cv2.LINE_AA, shift)
        m = mask.astype(np.float32) / 255.0
        image = np.round(image * (1 - m) + OCCLUDER_GREY * m).astype(np.uint8)
    image.setflags(write=False)
    return CharucoTexture(image, affine, spec.rows, spec.cols, float(spec.square_mm), size)


# ----------------------------------------------------------------------------------- camera
_GRIDS: dict[tuple, tuple[np.ndarray, Array]] = {}


_EYE4 = np.eye(4)
_EYE4.setflags(write=False)
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


def _side_parameters(camera: StereoCamera, side: str) -> tuple[Array, Array, Array]:
    """``(M, D, T_side_left)`` of one camera: intrinsics, distortion, and the left→side transform
    (read-only arrays)."""
    if side == "left":
        return camera.M1, camera.D1, _EYE4
    if side == "right":
        return camera.M2, camera.D2, camera.T_right_left
    raise ValueError(f"side must be 'left' or 'right', got {side!r}")


def normalized_grid(camera: StereoCamera, side: str) -> np.ndarray:
    """Ideal normalised ray ``(x_n, y_n)`` (H, W, 2) float32 of every pixel of one image.

    Pixel ``(u, v)`` of the distorted image sees the ray ``(x_n, y_n, 1)`` in that camera's frame.
    Computed once per intrinsics/distortion/size (``cv2.undistortPoints``, iterated to 1e-12: the
    round trip through ``projectPoints`` is exact to ~1e-9 px; float32 storage adds ≤ 1e-4 px)
    and cached in this module (read-only).
    """
    return _grid_and_box(camera, side)[0]


def _grid_and_box(camera: StereoCamera, side: str) -> tuple[np.ndarray, Array]:
    """:func:`normalized_grid` and the corners (4, 3) of its bounding box as rays ``(x, y, 1)``."""
    M, D, _ = _side_parameters(camera, side)
    w, h = camera.image_size
    key = (M.tobytes(), D.tobytes(), w, h)
    hit = _GRIDS.get(key)
    if hit is None:
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        rays = cv2.undistortPoints(pix, M, D, R=None, P=None, criteria=crit)
        grid = rays.reshape(h, w, 2).astype(np.float32)
        grid.setflags(write=False)
        lo, hi = grid.reshape(-1, 2).min(0), grid.reshape(-1, 2).max(0)
        box = np.array([[lo[0], lo[1], 1], [hi[0], lo[1], 1], [lo[0], hi[1], 1], [hi[0], hi[1], 1]], float)
        with _CACHE_LOCK:
            if len(_GRIDS) >= 8:
                _GRIDS.pop(next(iter(_GRIDS)), None)
            hit = _GRIDS[key] = (grid, box)
    return hit


_BACKGROUNDS: dict[tuple[int, int], np.ndarray] = {}


def default_background(width: int, height: int) -> np.ndarray:
    """A plausible dim scene (H, W) float32: a diagonal gradient with a soft vignette, ~45–115 grey.

    Smooth on purpose: it must not contain corners, only keep the images from being pure black.
    """
    key = (int(width), int(height))
    bg = _BACKGROUNDS.get(key)
    if bg is None:
        u = np.linspace(-1.0, 1.0, key[0], dtype=np.float32)[None, :]
        v = np.linspace(-1.0, 1.0, key[1], dtype=np.float32)[:, None]
        bg = 85.0 - 18.0 * u + 12.0 * v - 20.0 * (u * u + v * v) / 2.0
        bg = bg.astype(np.float32)
        bg.setflags(write=False)
        _BACKGROUNDS[key] = bg
    return bg


def _max_texel_stretch(M: Array, T: Array, texture: BoardTexture) -> float:
    """Largest number of texels per (ideal) image pixel over the board (centre and outer corners).

    With ``J`` the 2×2 Jacobian of the pinhole projection w.r.t. board mm at a point, the texels
    per pixel are the singular values of ``diag(texels/mm) · J⁻¹``; the largest (the most
    compressed direction, at the farthest point) decides the pre-filter so nothing aliases.
    Scalar arithmetic with the closed-form singular values of a 2×2 matrix, not numpy: for five
    points numpy's per-call overhead is all the cost (≈ 0.2 ms a view with ``np.linalg.svd``,
    ≈ 0.1 ms vectorised, ≈ 0.02 ms like this).
    """
    (r00, r01, _), (r10, r11, _), (r20, r21, _) = T[:3, :3].tolist()
    tx, ty, tz = T[:3, 3].tolist()
    fx, fy = float(M[0, 0]), float(M[1, 1])
    sx, sy = texture.texels_per_mm
    hx, hy = texture.size_mm[0] / 2, texture.size_mm[1] / 2
    worst = 0.0
    for bx, by in ((0.0, 0.0), (-hx, -hy), (hx, -hy), (-hx, hy), (hx, hy)):
        x, y, z = r00 * bx + r01 * by + tx, r10 * bx + r11 * by + ty, r20 * bx + r21 * by + tz  # camera frame
        if z <= 1e-6:
            continue
        # d(u, v)/d(x, y)_board for u = fx X/Z + cx, v = fy Y/Z + cy (skew ignored); column k: board axis k.
        z2 = z * z
        j00, j01 = fx * (r00 * z - x * r20) / z2, fx * (r01 * z - x * r21) / z2
        j10, j11 = fy * (r10 * z - y * r20) / z2, fy * (r11 * z - y * r21) / z2
        det = j00 * j11 - j01 * j10
        if abs(det) <= 1e-12 * _largest_singular_value(j00, j01, j10, j11):
            continue  # smallest singular value ≈ 0: seen edge-on here
        # diag(sx, sy) · J⁻¹ with J⁻¹ = [[j11, −j01], [−j10, j00]] / det
        s = _largest_singular_value(sx * j11 / det, -sx * j01 / det, -sy * j10 / det, sy * j00 / det)
        worst = max(worst, s)
    return worst


def _largest_singular_value(a: float, b: float, c: float, d: float) -> float:
    """Largest singular value of the 2×2 matrix ``[[a, b], [c, d]]``."""
    f = a * a + b * b + c * c + d * d  # σ₁² + σ₂²
    g = a * d - b * c  # σ₁ σ₂
    return math.sqrt((f + math.sqrt(max(f * f - 4 * g * g, 0.0))) / 2)


# ----------------------------------------------------------------------------------- render
def render_view(
    camera: StereoCamera,
    side: str,
    T_camera_platform: Array,
    texture: BoardTexture,
    *,
    background: np.ndarray | float | None = None,
    blur_sigma_px: float = 0.6,
    noise_sigma: float = 2.0,
    levels: tuple[float, float] = DEFAULT_LEVELS,
    rng: np.random.Generator | None = None,
    crop: bool = True,
    printed_face: str = "-z",
) -> np.ndarray:
    """One grayscale image (height, width) uint8 of the board seen by the ``side`` camera.

    ``printed_face`` (contract §7): the platform side the pattern is printed on; ``"+z"`` shows
    the same squares (at the same platform coordinates) to a camera on the platform's +z side.

    ``T_camera_platform`` (4, 4): the platform in the camera (left) frame, mm. ``background``:
    an (height, width) image, a constant grey, or ``None`` for :func:`default_background`.
    ``blur_sigma_px``: optical (lens + sensor) Gaussian blur, pixels. ``noise_sigma``: additive
    Gaussian noise, grey levels (``rng`` draws it; a fresh generator if ``None``). ``levels``:
    grey levels of black and white squares. Pixels whose ray misses the board show the
    background; a board seen from behind is rendered as plain grey card (``BACK_GREY``).
    ``crop``: sample the texture only inside the board's outline in the image (a few per cent of a
    frame at surgical distances: ~2× faster, identical pixels; ``False`` samples every pixel).
    """
    _, _, T_side_left = _side_parameters(camera, side)
    w, h = camera.image_size
    if background is None:
        bg = default_background(w, h)
    elif np.ndim(background) == 0:
        bg = np.full((h, w), float(background), np.float32)
    else:
        bg = np.asarray(background, dtype=np.float32)
        if bg.shape != (h, w):
            raise ValueError(f"background must be ({h}, {w}), got {bg.shape}")

    T = T_side_left @ np.asarray(T_camera_platform, dtype=float)  # platform in this camera
    prepared = _prepare(camera, side, T, texture, printed_face)
    if prepared is None:
        image = bg.copy()  # the plane passes through the camera centre: seen edge-on, invisible
    else:
        window = _board_window(camera, side, T, prepared[0]) if crop else None
        patch = _composite(camera, side, prepared, bg, levels, window)
        if window is None:
            image = patch
        else:
            x0, y0, x1, y1 = window
            image = bg.copy()
            image[y0:y1, x0:x1] = patch
    noise = None
    if noise_sigma > 0:
        rng = np.random.default_rng() if rng is None else rng
        noise = rng.standard_normal(image.shape, dtype=np.float32)
    return _finish(image, blur_sigma_px, noise_sigma, noise)


def _finish(image: np.ndarray, blur_sigma_px: float, noise_sigma: float, noise: np.ndarray | None) -> np.ndarray:
    """Optical blur, then ``noise_sigma`` × unit ``noise`` (same shape), rounded to uint8."""
    return _add_noise(_blur(image, blur_sigma_px), noise_sigma, noise)


def _blur(image: np.ndarray, blur_sigma_px: float) -> np.ndarray:
    """The optical (lens + sensor) Gaussian blur of a float32 image, σ in pixels (a new array)."""
    return cv2.GaussianBlur(image, (0, 0), blur_sigma_px) if blur_sigma_px > 0 else image.copy()


def _add_noise(image: np.ndarray, noise_sigma: float, noise: np.ndarray | None) -> np.ndarray:
    """``image + noise_sigma · noise`` rounded to the nearest grey level and saturated, uint8."""
    if noise is not None and noise_sigma > 0:
        # One OpenCV pass (sum, rounding, saturation) instead of four numpy passes.
        return cv2.addWeighted(image, 1.0, noise, float(noise_sigma), 0.0, dtype=cv2.CV_8U)
    return np.clip(image + np.float32(0.5), 0.0, 255.0).astype(np.uint8)  # + ½: round, not truncate


def _prepare(camera: StereoCamera, side: str, T: Array, texture: BoardTexture, printed_face: str = "-z"):
    """``(profiles, G, front)`` for the platform pose ``T`` in this camera, or None when the
    board's plane passes through the camera centre (seen edge-on: invisible). ``G`` (3, 3) maps a
    normalised ray to the profiles' bins (homogeneous); ``front``: the printed side is seen (the
    camera is on the platform's ``printed_face`` side)."""
    M, _, _ = _side_parameters(camera, side)
    r3, t = T[:3, 2], T[:3, 3]
    # The plane z = 0 maps to the camera as X = [r1 r2 t] (x, y, 1); invert it for the rays.
    B = T[:3, [0, 1, 3]]
    # det B = r3 · t: the signed distance (mm) from the board plane to the camera centre, > 0 when
    # the camera is on the platform's −z side, where it sees the printed face.
    distance = float(r3 @ t)
    if abs(distance) < 1e-6 * max(float(np.linalg.norm(t)), 1.0):
        return None
    profiles = texture.profiles(ANTIALIAS_SIGMA * _max_texel_stretch(M, T, texture))
    G = profiles.affine @ np.linalg.inv(B)  # normalised ray → profile bins (homogeneous)
    return profiles, G, (distance > 0.0) == (printed_face == "-z")


_ZEROS: dict[tuple[int, int], np.ndarray] = {}


def _zeros(shape: tuple[int, int]) -> np.ndarray:
    """A read-only float32 array of zeros (the row map of a 1-row :func:`cv2.remap`), cached."""
    z = _ZEROS.get(shape)
    if z is None:
        z = np.zeros(shape, np.float32)
        z.setflags(write=False)
        with _CACHE_LOCK:
            if len(_ZEROS) >= 16:
                _ZEROS.pop(next(iter(_ZEROS)), None)
            _ZEROS[shape] = z
    return z


def _composite(camera: StereoCamera, side: str, prepared, bg: np.ndarray, levels, window) -> np.ndarray:
    """The board over the background (float32, before blur and noise), inside ``window`` =
    ``(x0, y0, x1, y1)`` pixels (None: the whole image); ``bg`` is the whole background."""
    profiles, G, front = prepared
    grid, box = _grid_and_box(camera, side)
    if window is not None:
        x0, y0, x1, y1 = window
        grid, bg = grid[y0:y1, x0:x1], bg[y0:y1, x0:x1]
    maps = cv2.perspectiveTransform(grid, G)
    # The third homogeneous coordinate of G·(x_n, y_n, 1) is 1/depth of the hit point (the
    # affine A leaves it alone): rays with w ≤ 0 hit the plane behind the camera, and
    # perspectiveTransform would still return a (mirrored) board point for them.
    # w is linear in (x_n, y_n), so its minimum over the grid's bounding box is at a corner.
    if (box @ G[2]).min() <= 1e-9:
        wgt = grid[..., 0] * np.float32(G[2, 0]) + grid[..., 1] * np.float32(G[2, 1]) + np.float32(G[2, 2])
        maps[wgt <= 1e-9] = -1e4  # far outside the board: coverage 0
    # Each pixel's board point looks up the two 1-D profiles (linear interpolation by cv2.remap
    # on a 1-row image; zero beyond them): a few kB that stay in cache, where sampling a 2-D
    # texture 3–8× finer than the image missed the cache on almost every pixel (2–3× slower).
    u, v = cv2.split(maps)
    if isinstance(profiles, TextureTable):  # a ChArUco board: not separable, one 2-D lookup
        alpha, ink = cv2.split(cv2.remap(profiles.table, u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    else:
        zeros = _zeros(u.shape)
        along_x = cv2.remap(profiles.along_x, u, zeros, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        along_y = cv2.remap(profiles.along_y, v, zeros, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        alpha, even, odd = cv2.split(cv2.multiply(along_x, along_y))  # α, e_x e_y, o_x o_y
        ink = cv2.add(even, odd)
    black, white = (float(v) for v in levels)
    # bg (1 − α) + black α + (white − black) ρα, with ρα = α − (e_x e_y + o_x o_y) the
    # premultiplied reflectance; the back of the board is BACK_GREY card.
    if front:
        image = cv2.addWeighted(alpha, white, ink, black - white, 0.0)
    else:
        image = cv2.multiply(alpha, BACK_GREY)
    image = cv2.add(image, bg)
    return cv2.subtract(image, cv2.multiply(bg, alpha), dst=image)


class LiveRenderer:
    """Rendering for the live simulator (the service's simulated camera and the tracking worker).

    The background outside the board is rendered once per camera — blurred, with noise drawn
    once — and only a window around the board is rendered per frame (blur and fresh noise from a
    :class:`NoiseBank` inside it). Inside the window the pixels are :func:`render_view`'s; outside
    it the noise is frozen, which no detector or tracker looks at. While the board stands still
    (the same ``T_camera_platform``, bit for bit) the blurred window is reused and only the noise
    is drawn afresh: the pixels are those a new render would give. Statistics over many frames
    (tests, benchmarks) use :func:`render_pair`. Cost on one core (``benchmarks/results/
    simulator.md``): ~2.5 ms a view while the board moves, two thirds of it the window's profile
    lookups, ~0.4 ms standing still.
    """

    def __init__(
        self,
        camera: StereoCamera,
        rows: int,
        cols: int,
        square_mm: float,
        *,
        seed: int = 0,
        texture: BoardTexture | CharucoTexture | None = None,
        **options,
    ):
        self.camera, self.options = camera, options
        self.printed_face = options.pop("printed_face", "-z")
        if texture is None:  # the chessboard of rows × cols inner corners; or the given board (ChArUco)
            texture = _board_texture_cached(rows, cols, float(square_mm), px_per_mm=8.0, margin_squares=1.0)
        self.texture = texture
        self.rng = np.random.default_rng(seed)
        w, h = camera.image_size
        self.noise = NoiseBank((h, w), seed=seed)
        self.blur = float(options.get("blur_sigma_px", 0.6))
        self.noise_sigma = float(options.get("noise_sigma", 2.0))
        self.levels = options.get("levels", DEFAULT_LEVELS)
        self.bg = default_background(w, h)
        self.static = {side: self._finish(self.bg.copy(), fresh=True) for side in ("left", "right")}
        # Per side: (the pose's bytes, its blurred window without noise, where it goes), see _window.
        self._last: dict[str, tuple[bytes, np.ndarray | None, tuple[int, ...] | None]] = {}

    def _finish(self, image: np.ndarray, *, fresh: bool = False) -> np.ndarray:
        """:func:`_finish` with fresh noise (the static background, once) or from the bank."""
        return _add_noise(_blur(image, self.blur), self.noise_sigma, self._noise(image.shape, fresh=fresh))

    def _noise(self, shape: tuple[int, int], *, fresh: bool = False) -> np.ndarray | None:
        if self.noise_sigma <= 0:
            return None
        return self.rng.standard_normal(shape, dtype=np.float32) if fresh else self.noise.draw(self.rng, shape)

    def _window(self, T: Array, side: str) -> tuple[np.ndarray | None, tuple[int, ...] | None]:
        """``(blurred, box)``: the board's padded window of one view, blurred, before noise
        (float32), and ``box = (x0, y0, x1, y1, X0, Y0)``: its inside ``[x0, x1) × [y0, y1)``
        goes into the image, and its own origin is the image pixel ``(X0, Y0)``. ``box`` None:
        ``blurred`` is the whole image; ``blurred`` None: the board is invisible (the static
        background)."""
        prepared = _prepare(self.camera, side, T, self.texture, self.printed_face)
        if prepared is None:
            return None, None
        window = _board_window(self.camera, side, T, prepared[0])
        if window is None:
            return _blur(_composite(self.camera, side, prepared, self.bg, self.levels, None), self.blur), None
        w, h = self.camera.image_size
        pad = math.ceil(3 * self.blur) + 2  # the blur reaches this far out of the window
        x0, y0, x1, y1 = window
        X0, Y0, X1, Y1 = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, w), min(y1 + pad, h)
        blurred = _blur(_composite(self.camera, side, prepared, self.bg, self.levels, (X0, Y0, X1, Y1)), self.blur)
        # Keep the padded patch's inside only where the blur saw real neighbours (image borders are real).
        ix0, iy0 = (x0 if X0 > 0 else 0), (y0 if Y0 > 0 else 0)
        ix1, iy1 = (x1 if X1 < w else w), (y1 if Y1 < h else h)
        return blurred, (ix0, iy0, ix1, iy1, X0, Y0)

    def render(self, T_camera_platform: Array, side: str) -> np.ndarray:
        """One view (height, width) uint8 of the board at ``T_camera_platform`` (4, 4), left camera frame."""
        T_cp = np.asarray(T_camera_platform, dtype=float)
        key = T_cp.tobytes()
        last = self._last.get(side)
        if last is not None and last[0] == key:
            _, blurred, box = last
        else:
            _, _, T_side_left = _side_parameters(self.camera, side)
            blurred, box = self._window(T_side_left @ T_cp, side)
            self._last[side] = (key, blurred, box)
        if blurred is None:
            return self.static[side].copy()
        # Noise for the whole padded window, as the blur's; only its inside is used.
        noise = self._noise(blurred.shape)
        if box is None:
            return _add_noise(blurred, self.noise_sigma, noise)
        x0, y0, x1, y1, X0, Y0 = box
        inside = (slice(y0 - Y0, y1 - Y0), slice(x0 - X0, x1 - X0))
        out = self.static[side].copy()
        out[y0:y1, x0:x1] = _add_noise(blurred[inside], self.noise_sigma, None if noise is None else noise[inside])
        return out

    def render_pair(self, T_camera_platform: Array) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` uint8 images of the board at ``T_camera_platform`` (4, 4)."""
        return self.render(T_camera_platform, "left"), self.render(T_camera_platform, "right")


class NoiseBank:
    """Pre-drawn unit Gaussian noise fields; :meth:`draw` returns a window at a random offset of a
    random field. Every pixel is N(0, 1) and neighbouring pixels are independent, as with fresh
    noise; two frames share noise only if they draw the same field and offset (1 in
    ``fields · pad²``, ~1 in 65 000 with the defaults) — enough for a live simulation, not for
    statistics over many frames (the tests and benchmarks draw fresh noise)."""

    def __init__(self, shape: tuple[int, int], *, fields: int = 4, pad: int = 128, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.pad = pad
        self.fields = [rng.standard_normal((shape[0] + pad, shape[1] + pad), dtype=np.float32) for _ in range(fields)]

    def draw(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        f = self.fields[int(rng.integers(len(self.fields)))]
        if shape[0] + self.pad > f.shape[0] or shape[1] + self.pad > f.shape[1]:
            raise ValueError(f"noise bank is for images up to {f.shape[0] - self.pad}×{f.shape[1] - self.pad}")
        dy, dx = (int(v) for v in rng.integers(self.pad, size=2))
        return f[dy : dy + shape[0], dx : dx + shape[1]]


def _board_window(
    camera: StereoCamera, side: str, T: Array, profiles: BoardProfiles
) -> tuple[int, int, int, int] | None:
    """Pixel box ``(x0, y0, x1, y1)`` holding every pixel whose ray can hit the (padded) board.

    The profiles' outline (``half_extent_mm``, where coverage ends) is sampled along its edges,
    moved into this camera by ``T`` and projected with the lens distortion; the box around it
    grows by 3 px. None (sample every pixel) when part of the outline is at or behind the camera
    plane, where a box of projections means nothing.
    """
    xy = _outline_mm(profiles.half_extent_mm)
    pts = xy @ T[:3, :2].T + T[:3, 3]  # z = 0 on the board
    if pts[:, 2].min() <= 1.0:
        return None
    M, D, _ = _side_parameters(camera, side)
    px, _ = cv2.projectPoints(pts, _ZERO3, _ZERO3, M, D)
    px = px.reshape(-1, 2)
    (u0, v0), (u1, v1) = px.min(0).tolist(), px.max(0).tolist()
    w, h = camera.image_size
    x0, y0 = max(math.floor(u0 - 3), 0), max(math.floor(v0 - 3), 0)
    x1, y1 = min(math.ceil(u1 + 4), w), min(math.ceil(v1 + 4), h)
    if x1 <= x0 or y1 <= y0:
        return (0, 0, 1, 1)  # off the image: one pixel (the background everywhere else)
    return x0, y0, x1, y1


_OUTLINES: dict[tuple[float, float], np.ndarray] = {}


def _outline_mm(half_extent_mm: tuple[float, float]) -> np.ndarray:
    """Points (68, 2) along the rectangle ``|x| ≤ hx, |y| ≤ hy`` (board mm), 16 segments per edge
    (distortion bends the edges in the image); cached, as the few array constructions cost more
    than the projection they feed."""
    hit = _OUTLINES.get(half_extent_mm)
    if hit is None:
        s = np.linspace(-1.0, 1.0, 17)
        u = np.concatenate([s, s, -np.ones_like(s), np.ones_like(s)])
        v = np.concatenate([-np.ones_like(s), np.ones_like(s), s, s])
        hit = np.stack([u * half_extent_mm[0], v * half_extent_mm[1]], axis=1)
        hit.setflags(write=False)
        with _CACHE_LOCK:
            if len(_OUTLINES) >= 64:
                _OUTLINES.pop(next(iter(_OUTLINES)), None)
            _OUTLINES[half_extent_mm] = hit
    return hit


def render_pair(
    camera: StereoCamera,
    T_camera_platform: Array,
    rows: int,
    cols: int,
    square_mm: float,
    *,
    rng: np.random.Generator | None,
    px_per_mm: float = 8.0,
    margin_squares: float = 1.0,
    texture: BoardTexture | CharucoTexture | None = None,
    **options,
) -> tuple[np.ndarray, np.ndarray]:
    """``(left, right)`` uint8 images (height, width) of the board at ``T_camera_platform`` (4, 4).

    ``rows`` × ``cols`` inner corners of ``square_mm`` (contract §1); ``px_per_mm`` and
    ``margin_squares`` go to :func:`board_texture` (cached), ``options`` to :func:`render_view`.
    ``texture``: another board to draw instead (:func:`charuco_texture`; then ``rows``, ``cols``,
    ``square_mm`` are unused). The two images get independent noise from ``rng``.
    """
    if texture is None:
        texture = _board_texture_cached(
            rows, cols, float(square_mm), px_per_mm=px_per_mm, margin_squares=margin_squares
        )
    return (
        render_view(camera, "left", T_camera_platform, texture, rng=rng, **options),
        render_view(camera, "right", T_camera_platform, texture, rng=rng, **options),
    )
