"""Sub-pixel chessboard (X-)corners by fitting a blurred-saddle model to the pixels around each one.

The model (per corner, pixel coordinates in OpenCV's convention: pixel ``(i, j)``'s centre is
``(x, y) = (j, i)``)::

    I(p) = m + g · (p − p0) + a · E1(p) · E2(p),   Ek(p) = erf(dk(p) / (√2 s)),
    dk(p) = nk · (p − c),   nk = (−sin θk, cos θk)

``c`` is the corner, ``θ1``, ``θ2`` the directions of the two edge lines through it (two angles,
so a board seen in perspective is modelled, not assumed square), ``s`` the blur (optics and the
pixel's own area together), ``m`` and ``a`` the grey level and half the black–white contrast, and
``g`` a linear illumination gradient (vignetting, uneven light) about the patch centre ``p0``.
Under a Gaussian blur the product of the two erf profiles is exact for perpendicular edges and a
point-symmetric approximation otherwise; since both the blurred image of a saddle and the model
are point-symmetric about the corner, and the fit's window is centred on the current estimate,
the misfit does not move ``c``.

Fit: Levenberg–Marquardt on all corners of an image at once (arrays (N, 9, P), no Python loop over
corners), with a window of radius ``r`` ≈ the distance to the nearest neighbouring corner less
the blur's reach (capped at ``max_radius``), tapered at its rim, and Huber weights on the
residuals (beyond 3× the window's RMS residual) against dust, glare and print defects. Nothing is
tuned to a renderer: the blur, contrast, offset and gradient are estimated per corner.

A corner is rejected (``ok`` False) when the patch is not a saddle: too little contrast against
the residual noise, a poor fit (the model explains less than ``MIN_R2`` of the patch's
variance), edges nearly parallel, a blur outside the window's range, or a corner that wandered
away from its start (an edge-only patch lets the second line slide out of the window).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import erf

from ..se3 import Array

MAX_RADIUS = 20.0
"""Largest window radius, px (the cost grows with its square). On renders 12 px is within ~10 % of
the bound, but on real photographs (print, optics) the longer edges matter: on 4 kuka_2 views the
median per-view reprojection RMS after calibration was 0.074 px with 12 px, 0.060 px with 20 px
(SB: 0.064 px). Boards with squares under ~24 px are limited by their spacing anyway."""
MIN_RADIUS = 3.0
MIN_R2 = 0.9  # fraction of the patch's variance the saddle must explain (a/σ ≳ 3.5)
MIN_SNR = 3.0  # half-contrast |a| over the residual RMS
MIN_ANGLE = math.radians(20.0)  # smallest angle between the two edge lines
HUBER_K = 3.0  # residuals beyond this many RMS residuals are down-weighted
_SQRT2 = math.sqrt(2.0)
_SQRT2_PI = math.sqrt(2.0 / math.pi)
_TAPER_PX = 1.5  # width of the window's soft rim


@dataclass(frozen=True)
class SubpixelCorners:
    """Refined corners and their fit. Shapes (N, 2) or (N,); pixels as given (distorted image)."""

    corners: Array
    ok: Array  # bool: the patch is a saddle and the fit converged
    blur: Array  # fitted s, px
    contrast: Array  # fitted black–white difference 2|a|, grey levels
    residual: Array  # RMS residual of the fit, grey levels
    angles: Array  # (N, 2) θ1, θ2, rad
    r2: Array  # fraction of the patch's variance (in the window) the model explains
    iterations: int

    @property
    def all_ok(self) -> bool:
        return bool(self.ok.all())


def grid_spacing(corners: Array, rows: int, cols: int) -> Array:
    """Per corner (rows·cols,), the distance to its nearest 8-neighbour in the grid, px."""
    g = np.full((rows + 2, cols + 2, 2), np.nan)
    g[1:-1, 1:-1] = np.asarray(corners, float).reshape(rows, cols, 2)
    centre = g[1:-1, 1:-1]
    dists = [
        np.hypot(*(g[1 + di : rows + 1 + di, 1 + dj : cols + 1 + dj] - centre).transpose(2, 0, 1))
        for di in (-1, 0, 1)
        for dj in (-1, 0, 1)
        if di or dj
    ]
    return np.nanmin(np.stack(dists), axis=0).ravel()


def grid_angles(corners: Array, rows: int, cols: int) -> Array:
    """Per corner (rows·cols, 2), the directions (rad) of the grid lines through it: along the
    columns and along the rows (central differences, one-sided at the ends)."""
    g = np.asarray(corners, float).reshape(rows, cols, 2)
    out = np.empty((rows, cols, 2))
    for k, axis in enumerate((1, 0)):
        d = np.gradient(g, axis=axis) if g.shape[axis] > 1 else np.zeros_like(g)
        out[..., k] = np.arctan2(d[..., 1], d[..., 0])
    return out.reshape(-1, 2)


def window_radius(spacing: Array | float, *, max_radius: float | None = None) -> Array:
    """The fit's window radius for corners whose nearest neighbour is ``spacing`` px away: the
    neighbour's blurred zone (≈ 3 px for a blur of 1 px) stays outside."""
    return np.clip(np.asarray(spacing, float) - 3.5, MIN_RADIUS, MAX_RADIUS if max_radius is None else max_radius)


def _circle_angles(gray: np.ndarray, corners: Array, radius: Array) -> Array:
    """Initial edge directions (N, 2) from the second circular harmonic of the grey levels on a
    circle around each corner: the dark and bright sectors alternate four times, so the phase of
    exp(2iφ) points along a sector's bisector, and the edges are at ±45° from it."""
    k = 32
    phi = np.arange(k) * (2 * np.pi / k)
    rho = np.clip(0.6 * radius, 2.5, 8.0)[:, None]
    mx = (corners[:, 0:1] + rho * np.cos(phi)).astype(np.float32)
    my = (corners[:, 1:2] + rho * np.sin(phi)).astype(np.float32)
    v = cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    h2 = (v * np.exp(-2j * phi)).sum(axis=1)
    bisector = -0.5 * np.angle(h2)  # Σ cos(2(φ − φ0)) e^{−2iφ} ∝ e^{−2iφ0}
    return np.stack([bisector + np.pi / 4, bisector - np.pi / 4], axis=1)


def refine_corners(
    image: np.ndarray,
    corners: Array,
    *,
    spacing: Array | float,
    angles: Array | None = None,
    max_radius: float | None = None,
    max_iter: int = 12,
    tol_px: float = 1e-4,
) -> SubpixelCorners:
    """Fit the blurred-saddle model around each of ``corners`` (N, 2) in ``image`` (grey, any dtype).

    ``spacing``: the distance (px) from each corner to its nearest neighbouring corner (scalar or
    (N,); :func:`grid_spacing` for a detected grid) — it sets the window. ``angles`` (N, 2): the
    edge directions to start from (:func:`grid_angles`); estimated from the image when None.
    Corners need to be within ~1 px of the truth (e.g. ``cv2.findChessboardCorners``' output).
    """
    gray = np.ascontiguousarray(image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    c0 = np.asarray(corners, float).reshape(-1, 2)
    n = len(c0)
    max_radius = MAX_RADIUS if max_radius is None else max_radius
    radius = np.broadcast_to(window_radius(spacing, max_radius=max_radius), (n,)).astype(float)
    if n == 0:
        e = np.zeros(0)
        return SubpixelCorners(c0.copy(), e.astype(bool), e, e, e, np.zeros((0, 2)), e, 0)
    gray_f = gray.astype(np.float32) if gray.dtype != np.float32 else gray
    if angles is None:
        angles = _circle_angles(gray_f, c0, radius)
    # The same P pixel offsets around every corner: a disc of the largest window's radius + room
    # for the corner to move by 2 px.
    oy, ox = np.mgrid[-half_px(radius) : half_px(radius) + 1, -half_px(radius) : half_px(radius) + 1]
    keep = ox * ox + oy * oy <= half_px(radius) ** 2
    ox, oy = ox[keep], oy[keep]
    centre = np.rint(c0).astype(int)  # p0
    h, w = gray.shape
    xs = centre[:, 0:1] + ox  # (N, P)
    ys = centre[:, 1:2] + oy
    inside = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h)
    vals = gray_f[np.clip(ys, 0, h - 1), np.clip(xs, 0, w - 1)].astype(np.float64)
    X, Y = xs.astype(np.float64), ys.astype(np.float64)
    DX, DY = np.broadcast_to(ox.astype(float), X.shape), np.broadcast_to(oy.astype(float), X.shape)  # p − p0
    half = half_px(radius)

    # Parameters (N, 9): cx, cy, θ1, θ2, log s, m, a, gx, gy.
    q = np.zeros((n, 9))
    q[:, 0:2] = c0
    q[:, 2:4] = angles
    q[:, 4] = math.log(1.0)
    spatial = _taper(X, Y, q, radius, inside)
    q[:, 5:9] = _photometric(vals, spatial, q, DX, DY, X, Y)
    lam = np.full(n, 1e-3)
    active = np.ones(n, bool)
    it = 0
    for it in range(1, max_iter + 1):
        spatial = _taper(X, Y, q, radius, inside)
        model, J = _model(q, X, Y, DX, DY, jacobian=True)
        res = vals - model
        # Robust weights once the geometry has settled (at the start the misfit is the model's, not outliers').
        robust = _huber(res, spatial) if it > 2 else 1.0
        W = spatial * robust
        cost = (W * res * res).sum(axis=1)
        JW = J * W[:, None, :]
        H = JW @ J.transpose(0, 2, 1)  # (N, 9, 9): batched BLAS, ~10× einsum's speed here
        grad = (JW @ res[..., None])[..., 0]
        diag = np.einsum("nii->ni", H)
        step_ok = np.zeros(n, bool)
        delta = np.zeros_like(q)
        for _ in range(5):  # raise the damping of the corners whose step did not lower the cost
            todo = active & ~step_ok
            if not todo.any():
                break
            A = H[todo] + (lam[todo, None] * (diag[todo] + 1e-9))[:, :, None] * np.eye(9)
            d = np.linalg.solve(A, grad[todo][..., None])[..., 0]
            d[:, 4] = np.clip(d[:, 4], -0.7, 0.7)  # the blur changes by at most 2× a step
            trial = q[todo] + d
            m_new = _model(trial, X[todo], Y[todo], DX[todo], DY[todo], jacobian=False)
            r_new = vals[todo] - m_new
            c_new = (W[todo] * r_new * r_new).sum(axis=1)
            better = c_new <= cost[todo]
            idx = np.flatnonzero(todo)
            delta[idx[better]] = d[better]
            step_ok[idx[better]] = True
            lam[idx[better]] = np.maximum(lam[idx[better]] / 3, 1e-7)
            lam[idx[~better]] *= 8
        q += delta
        moved = np.hypot(delta[:, 0], delta[:, 1])
        # Converged: a step below tol, or no step lowers the cost any more (at the minimum).
        active &= ~((step_ok & (moved < tol_px)) | ~step_ok)
        wandered = np.hypot(*(q[:, 0:2] - centre).T) > half - radius  # its window left the pixels gathered
        active &= ~wandered
        if not active.any():
            break

    # Quality of the final fit (spatial weights only: a robust weight would hide a bad patch).
    spatial = _taper(X, Y, q, radius, inside)
    model = _model(q, X, Y, DX, DY, jacobian=False)
    res = vals - model
    wsum = spatial.sum(axis=1)
    mean = (spatial * vals).sum(axis=1) / wsum
    sst = (spatial * (vals - mean[:, None]) ** 2).sum(axis=1)
    ssr = (spatial * res * res).sum(axis=1)
    r2 = 1.0 - ssr / np.maximum(sst, 1e-12)
    rms = np.sqrt(ssr / wsum)
    s = np.exp(q[:, 4])
    a = q[:, 6]
    dtheta = np.abs(np.angle(np.exp(2j * (q[:, 2] - q[:, 3])))) / 2  # angle between the lines, [0, π/2]
    dist = np.hypot(*(q[:, 0:2] - c0).T)
    ok = (
        (r2 >= MIN_R2)
        & (np.abs(a) >= MIN_SNR * np.maximum(rms, 0.5))
        & (dtheta >= MIN_ANGLE)
        & (s >= 0.2)
        & (s <= 0.4 * radius)
        & (dist <= np.maximum(0.5 * radius, 1.5))
        & np.isfinite(q).all(axis=1)
    )
    return SubpixelCorners(q[:, 0:2].copy(), ok, s, 2 * np.abs(a), rms, q[:, 2:4].copy(), r2, it)


def half_px(radius: Array) -> int:
    """Half-width (px) of the pixels gathered around each corner: the largest window and 2 px to move."""
    return math.ceil(float(np.max(radius))) + 2


def _taper(X: Array, Y: Array, q: Array, radius: Array, inside: Array) -> Array:
    """Window weights (N, P): 1 inside radius − taper, a cosine rim to 0 at the radius, centred on
    the current corner estimate (so the window stays symmetric about it); 0 outside the image."""
    rho = np.hypot(X - q[:, 0:1], Y - q[:, 1:2])
    t = np.clip((rho - (radius[:, None] - _TAPER_PX)) / _TAPER_PX, 0.0, 1.0)
    return 0.5 * (1.0 + np.cos(np.pi * t)) * inside


def _huber(res: Array, spatial: Array) -> Array:
    """Huber weights (N, P) for residuals, scaled per corner by the window's RMS residual."""
    a = np.abs(res)
    # The scale is the window's RMS residual, not its median absolute residual: most of a window is
    # flat square (residuals ≈ the noise) while a real image's edges carry the model's own misfit
    # (print, optics); a median would call every edge pixel an outlier and throw away the
    # information (on kuka_2's close-ups that doubled the corners' scatter). What stands out of
    # the RMS is a true outlier: glare, dust, a hand.
    scale = np.sqrt((spatial * res * res).sum(axis=1) / spatial.sum(axis=1)) + 0.3  # + quantisation's floor
    z = a / (HUBER_K * scale[:, None])
    return np.where(z <= 1.0, 1.0, 1.0 / np.maximum(z, 1e-12))


def _photometric(vals: Array, W: Array, q: Array, DX: Array, DY: Array, X: Array, Y: Array) -> Array:
    """Weighted least-squares (m, a, gx, gy) (N, 4) for the geometry in ``q`` (the linear parameters)."""
    e = _saddle(q, X, Y)
    B = np.stack([np.ones_like(e), e, DX, DY], axis=-1)  # (N, P, 4)
    BW = B * W[..., None]
    A = np.einsum("npi,npj->nij", BW, B) + 1e-9 * np.eye(4)
    rhs = np.einsum("npi,np->ni", BW, vals)
    return np.linalg.solve(A, rhs[..., None])[..., 0]


def _saddle(q: Array, X: Array, Y: Array) -> Array:
    s = np.exp(q[:, 4:5])
    dx, dy = X - q[:, 0:1], Y - q[:, 1:2]
    d1 = -np.sin(q[:, 2:3]) * dx + np.cos(q[:, 2:3]) * dy
    d2 = -np.sin(q[:, 3:4]) * dx + np.cos(q[:, 3:4]) * dy
    return erf(d1 / (_SQRT2 * s)) * erf(d2 / (_SQRT2 * s))


def _model(q: Array, X: Array, Y: Array, DX: Array, DY: Array, *, jacobian: bool):
    """The model's grey levels (N, P), and with ``jacobian`` its derivatives (N, 9, P) by q."""
    s = np.exp(q[:, 4:5])
    dx, dy = X - q[:, 0:1], Y - q[:, 1:2]
    s1, c1 = np.sin(q[:, 2:3]), np.cos(q[:, 2:3])
    s2, c2 = np.sin(q[:, 3:4]), np.cos(q[:, 3:4])
    d1 = -s1 * dx + c1 * dy
    d2 = -s2 * dx + c2 * dy
    inv = 1.0 / (_SQRT2 * s)
    e1, e2 = erf(d1 * inv), erf(d2 * inv)
    a = q[:, 6:7]
    model = q[:, 5:6] + a * e1 * e2 + q[:, 7:8] * DX + q[:, 8:9] * DY
    if not jacobian:
        return model
    g1 = (_SQRT2_PI / s) * np.exp(-0.5 * (d1 / s) ** 2)  # dE1/dd1
    g2 = (_SQRT2_PI / s) * np.exp(-0.5 * (d2 / s) ** 2)
    t1 = c1 * dx + s1 * dy  # coordinate along line 1
    t2 = c2 * dx + s2 * dy
    a_g1e2, a_e1g2 = a * g1 * e2, a * e1 * g2
    J = np.empty((model.shape[0], 9, model.shape[1]))  # parameters second: each row contiguous
    J[:, 0] = a_g1e2 * s1 + a_e1g2 * s2  # ∂/∂cx (∂dk/∂cx = sin θk)
    J[:, 1] = -(a_g1e2 * c1 + a_e1g2 * c2)  # ∂/∂cy (∂dk/∂cy = −cos θk)
    J[:, 2] = -a_g1e2 * t1  # ∂/∂θ1 (∂d1/∂θ1 = −t1)
    J[:, 3] = -a_e1g2 * t2
    J[:, 4] = -(a_g1e2 * d1 + a_e1g2 * d2)  # ∂/∂log s
    J[:, 5] = 1.0
    J[:, 6] = e1 * e2
    J[:, 7] = DX
    J[:, 8] = DY
    return model, J
