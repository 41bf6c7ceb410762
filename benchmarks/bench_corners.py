"""Benchmark of sub-pixel chessboard corners: ours against OpenCV, on renders we did not tune to and
on real photographs (one core).

Detectors, on the same images:

- *ours*: ``detect_board(img, rows, cols)`` (classic detection, ``cornerSubPix``, then the
  blurred-saddle fit of ``calib_core/vision/subpixel.py``),
- *SB*: ``cv2.findChessboardCornersSB(img, (cols, rows), CALIB_CB_EXHAUSTIVE | CALIB_CB_ACCURACY)``,
- *classic*: ``detect_board(img, rows, cols, refine="cornersubpix")`` (``findChessboardCorners`` +
  ``cornerSubPix`` with the project's window of 0.4 squares, what ``detect_board`` did before).

Part 1, an **independent renderer** (this file; it shares nothing with ``calib_core.vision.render``):
a 7 × 10-inner-corner board (8 × 11 squares, a white margin of one square, on a grey background)
seen by a pinhole camera (960 × 720, f = 1000 px) with radial-tangential distortion (OpenCV's
model; the image is computed from the exact inverse, ``cv2.undistortPoints`` iterated to 1e-14, on a
grid of pixel corners, bilinearly interpolated inside each pixel). Each pixel is integrated over
its area on an 8 × 8 sub-pixel grid whose samples are themselves box-filtered across the board's
edges (exact for an edge, so the integration is exact up to the corner's own sample), the optical
blur is a Gaussian applied on that sub-pixel grid before the integration, then vignetting
(``1 − 0.4 (r / r_max)²``), grey levels (black, white), Gaussian read noise plus shot noise
(variance ``gain · I``, gain 0.01 grey levels), rounding to 8 bit, and optionally JPEG
(``cv2.imencode``). Truth: ``cv2.projectPoints`` of the true corners. Conditions vary one thing at a
time around a base (blur 0.8 px, noise 3, squares 20 px, mild distortion, full contrast); each has
``POSES`` random board poses (tilt ≤ 35°, any spin). Errors are against the nearest true corner
(every detector's order is its own); the RMS is over the images every detector found.

The Cramér–Rao bound: per true corner, the Fisher information of the corner position in the pixels
around it, ``FIM = Σ_p ∇I_p ∇I_pᵀ / σ_p²`` with ``I`` the locally separable blurred saddle (the
blur ``√(σ_optics² + 1/12)`` includes the pixel's area; exact for perpendicular edges), ``σ_p²`` the
read, shot and quantisation noise, and the edge angles, blur, grey level and contrast as nuisance
parameters (the Schur complement: the corner block of ``FIM⁻¹``); the bound on the RMS corner error
is ``√(mean trace)``. *CRB (cell)*: all pixels nearer than the neighbouring corners' blurred zones
(``spacing − 3.5 px``, the most any one-corner estimator can use); *CRB (window)*: the pixels of our
fit's window (radius capped at 12 px). JPEG's error is not in the bound.

Part 2, the same comparison on the project's renderer (``calib_core.vision.render.render_view``),
the same poses and conditions where it has the knob (no vignetting or shot noise; JPEG applied after).

Part 3, the real photographs ``/work/shared/realdata/kuka_2`` (28 images, 1920 × 1200, 17 × 24 inner
corners, 15 mm): ``cv2.calibrateCameraExtended`` per detector on the views every detector found
(SB's and classic's corners put into ours' order by nearest corner), and the per-view RMS
reprojection error.

Part 4, tracking cost: ``Tracker.process`` with ``subpixel="model"`` against ``"cornersubpix"``, the
two trackers on the same pre-rendered frames (the vision benchmark's moderate trajectory), frame by
frame in turn.

Run (from the repository root, with the project's venv):

    .venv/bin/python benchmarks/bench_corners.py [--quick] [--output DIR]

The full run writes ``benchmarks/results/corners.md`` and ``corners.json``; ``--quick`` writes nothing
unless ``--output`` is given. One core: the script re-executes itself under ``taskset -c 0``.
"""

from __future__ import annotations

import os
import sys

from vision.pinning import pin_to_one_core  # the standard library only: numpy is not loaded yet

PIN_ENV = "BENCH_CORNERS_PINNED"

if __name__ == "__main__":
    pin_to_one_core(sys.argv, env_var=PIN_ENV)

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE), str(ROOT)]
from calib_core.robot import pattern_grid  # noqa: E402
from calib_core.vision.camera import StereoCamera  # noqa: E402
from calib_core.vision.detect import detect_board  # noqa: E402
from calib_core.vision.subpixel import _model, grid_spacing, window_radius  # noqa: E402

import common  # noqa: E402
from common import md_table, source_info, utc_stamp, verdict, write_results  # noqa: E402

ROWS, COLS = 7, 10  # inner corners of the benchmark's board (not the project's 6 × 9)
SQUARE_MM = 20.0
IMAGE_SIZE = (960, 720)
FOCAL = 1000.0
PRINCIPAL = (483.1, 357.3)
DISTORTION = {
    "none": np.zeros(5),
    "mild": np.array([-0.08, 0.02, 2e-4, -3e-4, 0.0]),
    "strong": np.array([-0.35, 0.15, 1e-3, -1e-3, 0.0]),
}
CONTRAST = {"full": (40.0, 210.0), "low": (95.0, 145.0), "high": (8.0, 250.0)}
BACKGROUND = 0.45  # the background's reflectance (between black 0 and white 1)
SHOT_GAIN = 0.01  # shot noise variance per grey level
VIGNETTE = 0.4  # 1 − VIGNETTE (r / r_max)² at the image's corner
SUPER = 8  # sub-pixel samples per pixel along each axis
POSES = 6
MAX_TILT = math.radians(35.0)
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
TARGET_RMS = 0.05  # px, at the base condition
KUKA = Path("/work/shared/realdata/kuka_2")
KUKA_ROWS, KUKA_COLS, KUKA_SQUARE = 17, 24, 15.0

BASE = {"blur": 0.8, "noise": 3.0, "square": 20, "dist": "mild", "contrast": "full", "vignette": False, "jpeg": None}
CONDITIONS = [
    ("base (blur 0.8, noise 3, 20 px, mild dist.)", {}),
    ("blur 0.5", {"blur": 0.5}),
    ("blur 1.0", {"blur": 1.0}),
    ("blur 1.5", {"blur": 1.5}),
    ("noise 1", {"noise": 1.0}),
    ("noise 5", {"noise": 5.0}),
    ("squares 12 px", {"square": 12}),
    ("squares 40 px", {"square": 40}),
    ("distortion none", {"dist": "none"}),
    ("distortion strong", {"dist": "strong"}),
    ("contrast low (95/145)", {"contrast": "low"}),
    ("contrast high (8/250)", {"contrast": "high"}),
    ("vignetting 40 %", {"vignette": True}),
    ("JPEG q95", {"jpeg": 95}),
    ("JPEG q75", {"jpeg": 75}),
]
DETECTORS = ("ours", "sb", "classic")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def camera_matrix() -> np.ndarray:
    return np.array([[FOCAL, 0, PRINCIPAL[0]], [0, FOCAL, PRINCIPAL[1]], [0, 0, 1.0]])


# ------------------------------------------------------------------------------ poses
def random_poses(n: int, square_px: float, dist: np.ndarray, seed: int) -> list[np.ndarray]:
    """``n`` poses T_camera_board (4, 4) of the board (centred on its origin), squares of ≈
    ``square_px`` at the centre, tilted ≤ 35°, spun freely; every corner ≥ 25 px inside the image."""
    rng = np.random.default_rng(seed)
    grid = pattern_grid(ROWS, COLS, SQUARE_MM)
    out: list[np.ndarray] = []
    while len(out) < n:
        axis = rng.normal(size=2)
        axis /= np.linalg.norm(axis)
        tilt = MAX_TILT * math.sqrt(rng.uniform(0.05, 1.0))
        spin = rng.uniform(-np.pi, np.pi)
        R = cv2.Rodrigues(np.array([axis[0], axis[1], 0.0]) * tilt)[0] @ cv2.Rodrigues(np.array([0, 0, spin]))[0]
        z = FOCAL * SQUARE_MM / square_px
        t = np.array([rng.uniform(-0.08, 0.08) * z, rng.uniform(-0.06, 0.06) * z, z])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        px = project(T, grid, dist)
        w, h = IMAGE_SIZE
        # the whole board with its margin must be in view, the corners well inside
        outline = board_outline(T, dist)
        if px.min() < 25 or px[:, 0].max() > w - 26 or px[:, 1].max() > h - 26:
            continue
        if outline.min() < 2 or outline[:, 0].max() > w - 3 or outline[:, 1].max() > h - 3:
            continue
        out.append(T)
    return out


def project(T: np.ndarray, points: np.ndarray, dist: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(T[:3, :3])[0]
    px, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, T[:3, 3], camera_matrix(), dist)
    return px.reshape(-1, 2)


def board_outline(T: np.ndarray, dist: np.ndarray) -> np.ndarray:
    hx, hy = (COLS + 3) / 2 * SQUARE_MM, (ROWS + 3) / 2 * SQUARE_MM  # squares + a square of margin
    s = np.linspace(-1, 1, 21)
    pts = np.concatenate(
        [np.stack([s * hx, np.full_like(s, v * hy)], 1) for v in (-1, 1)]
        + [np.stack([np.full_like(s, v * hx), s * hy], 1) for v in (-1, 1)]
    )
    return project(T, np.column_stack([pts, np.zeros(len(pts))]), dist)


# --------------------------------------------------------------------------- renderer
def _checker_axis(x: np.ndarray, n_inner: int, half_width: np.ndarray | float) -> np.ndarray:
    """±1 square parity along one board axis (mm), box-filtered across the square edges over
    ``half_width`` mm (the sample's footprint): exact for the area of a sample crossing one edge."""
    t = x / SQUARE_MM + (n_inner - 1) / 2  # corner j at t = j
    k = np.floor(t)
    parity = 1.0 - 2.0 * (np.mod(k, 2.0))  # +1 on even k
    frac = t - k
    d = np.minimum(frac, 1.0 - frac) * SQUARE_MM  # distance to the nearest edge, mm
    return parity * np.minimum(d / half_width, 1.0)


def render_fine(T: np.ndarray, dist: np.ndarray, square_px: float) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """The board's reflectance (0 black, 1 white, ``BACKGROUND`` outside) on a sub-pixel grid of
    ``SUPER`` × ``SUPER`` samples per pixel over the board's bounding box (x0, y0, x1, y1), float32."""
    w, h = IMAGE_SIZE
    outline = board_outline(T, dist)
    pad = 12
    x0, y0 = max(int(outline[:, 0].min()) - pad, 0), max(int(outline[:, 1].min()) - pad, 0)
    x1, y1 = min(int(outline[:, 0].max()) + pad + 1, w), min(int(outline[:, 1].max()) + pad + 1, h)
    # Exact inverse of the lens at the pixel corners of the box: (x − ½, y − ½).
    gx, gy = np.meshgrid(np.arange(x0, x1 + 1) - 0.5, np.arange(y0, y1 + 1) - 0.5)
    pts = np.stack([gx.ravel(), gy.ravel()], 1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    und = cv2.undistortPoints(pts, camera_matrix(), dist, R=None, P=None, criteria=crit)
    und = und.reshape(y1 - y0 + 1, x1 - x0 + 1, 2)
    R, t = T[:3, :3], T[:3, 3]
    Rt_t = R.T @ t
    half_sample_mm = 0.5 * (t[2] / FOCAL) / SUPER  # a sub-pixel sample's half width on the board
    fr = (np.arange(SUPER) + 0.5) / SUPER  # sample positions inside a pixel, from its corner
    hb, wb = y1 - y0, x1 - x0
    out = np.empty((hb * SUPER, wb * SUPER), np.float32)
    strip = 16
    for r0 in range(0, hb, strip):
        r1 = min(r0 + strip, hb)
        c00, c01 = und[r0:r1, :-1], und[r0:r1, 1:]
        c10, c11 = und[r0 + 1 : r1 + 1, :-1], und[r0 + 1 : r1 + 1, 1:]
        a = fr[None, :, None, None, None]  # along y
        b = fr[None, None, None, :, None]  # along x
        ray = (
            (1 - a) * (1 - b) * c00[:, None, :, None]
            + (1 - a) * b * c01[:, None, :, None]
            + a * (1 - b) * c10[:, None, :, None]
            + a * b * c11[:, None, :, None]
        )  # (rows, SUPER, cols, SUPER, 2) normalised rays
        # The ray (xn, yn, 1) meets the board plane z_b = 0: X_b = Rᵀ(λ r − t), (Rᵀ r)_z λ = (Rᵀ t)_z.
        rx, ry = ray[..., 0], ray[..., 1]
        bz = R[0, 2] * rx + R[1, 2] * ry + R[2, 2]
        lam = Rt_t[2] / bz
        u = lam * (R[0, 0] * rx + R[1, 0] * ry + R[2, 0]) - Rt_t[0]
        v = lam * (R[0, 1] * rx + R[1, 1] * ry + R[2, 1]) - Rt_t[1]
        pu = _checker_axis(u, COLS, half_sample_mm)
        pv = _checker_axis(v, ROWS, half_sample_mm)
        refl = 0.5 * (1.0 - pu * pv)  # black (0) where the parities agree: square (0, 0) is black
        hx, hy = (COLS + 1) / 2 * SQUARE_MM, (ROWS + 1) / 2 * SQUARE_MM
        in_squares = (np.abs(u) <= hx) & (np.abs(v) <= hy)
        in_board = (np.abs(u) <= hx + SQUARE_MM) & (np.abs(v) <= hy + SQUARE_MM)
        val = np.where(in_squares, refl, np.where(in_board, 1.0, BACKGROUND))
        out[r0 * SUPER : r1 * SUPER] = val.reshape((r1 - r0) * SUPER, wb * SUPER)
    return out, (x0, y0, x1, y1)


def finish(fine: np.ndarray, box, blur: float) -> np.ndarray:
    """Optical blur on the sub-pixel grid, then each pixel's area: the reflectance image (H, W) float64."""
    x0, y0, x1, y1 = box
    f = cv2.GaussianBlur(fine, (0, 0), blur * SUPER, borderType=cv2.BORDER_REPLICATE) if blur > 0 else fine
    hb, wb = y1 - y0, x1 - x0
    pix = f.reshape(hb, SUPER, wb, SUPER).mean(axis=(1, 3), dtype=np.float64)
    w, h = IMAGE_SIZE
    img = np.full((h, w), BACKGROUND)
    img[y0:y1, x0:x1] = pix
    return img


def vignette_factor() -> np.ndarray:
    w, h = IMAGE_SIZE
    x, y = np.meshgrid(np.arange(w) - PRINCIPAL[0], np.arange(h) - PRINCIPAL[1])
    r2 = (x * x + y * y) / (max(PRINCIPAL[0], w - PRINCIPAL[0]) ** 2 + max(PRINCIPAL[1], h - PRINCIPAL[1]) ** 2)
    return 1.0 - VIGNETTE * r2


def expose(refl: np.ndarray, cond: dict, rng: np.random.Generator, *, shot: bool = True) -> np.ndarray:
    """Grey levels, vignetting, read + shot noise, 8-bit rounding, JPEG: the uint8 image."""
    lo, hi = CONTRAST[cond["contrast"]]
    img = lo + (hi - lo) * refl
    if cond["vignette"]:
        img = img * vignette_factor()
    var = cond["noise"] ** 2 + (SHOT_GAIN * np.maximum(img, 0) if shot else 0.0)
    img = img + np.sqrt(var) * rng.standard_normal(img.shape)
    out = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    if cond["jpeg"]:
        _, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(cond["jpeg"])])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return out


# ------------------------------------------------------------------------------- detectors
def run_detectors(img: np.ndarray, rows: int, cols: int) -> dict[str, tuple[np.ndarray | None, float]]:
    """Corners (N, 2) or None, and the seconds each took."""
    out: dict[str, tuple[np.ndarray | None, float]] = {}
    t0 = time.perf_counter()
    d = detect_board(img, rows, cols)
    out["ours"] = (d.corners if d.ok else None, time.perf_counter() - t0)
    t0 = time.perf_counter()
    found, c = cv2.findChessboardCornersSB(img, (cols, rows), flags=SB_FLAGS)
    out["sb"] = (c.reshape(-1, 2).astype(float) if found and c is not None else None, time.perf_counter() - t0)
    t0 = time.perf_counter()
    d = detect_board(img, rows, cols, refine="cornersubpix")
    out["classic"] = (d.corners if d.ok else None, time.perf_counter() - t0)
    return out


def nearest_errors(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distance (N,) from each true corner to the nearest detected one, px."""
    d = np.linalg.norm(truth[:, None, :] - found[None, :, :], axis=2)
    return d.min(axis=1)


# ------------------------------------------------------------------------------------ CRB
def crb_rms(
    truth_px: np.ndarray, T: np.ndarray, dist: np.ndarray, cond: dict, *, capped: bool, shot: bool = True
) -> np.ndarray:
    """Per corner (N,), √trace of the Cramér–Rao bound (px²) of its position (see the module docstring);
    ``shot``: the image has shot noise (the project's renderer has none)."""
    lo, hi = CONTRAST[cond["contrast"]]
    grid = pattern_grid(ROWS, COLS, SQUARE_MM)
    eps = 0.25 * SQUARE_MM
    du = project(T, grid + [eps, 0, 0], dist) - project(T, grid - [eps, 0, 0], dist)
    dv = project(T, grid + [0, eps, 0], dist) - project(T, grid - [0, eps, 0], dist)
    angles = np.stack([np.arctan2(du[:, 1], du[:, 0]), np.arctan2(dv[:, 1], dv[:, 0])], 1)
    spacing = grid_spacing(truth_px, ROWS, COLS)
    radius = window_radius(spacing) if capped else np.maximum(spacing - 3.5, 3.0)
    vig = vignette_factor() if cond["vignette"] else None
    s = math.sqrt(cond["blur"] ** 2 + 1.0 / 12.0)
    out = np.empty(len(truth_px))
    for k, (c, ang, r) in enumerate(zip(truth_px, angles, radius, strict=True)):
        ci = np.rint(c).astype(int)
        half = math.ceil(r)
        ys, xs = np.mgrid[ci[1] - half : ci[1] + half + 1, ci[0] - half : ci[0] + half + 1]
        keep = np.hypot(xs - c[0], ys - c[1]) <= r
        X, Y = xs[keep][None].astype(float), ys[keep][None].astype(float)
        f = vig[ci[1], ci[0]] if vig is not None else 1.0
        # The saddle's sign: white where the two parities differ; +a for E1 E2 > 0 is the white side.
        q = np.array([[c[0], c[1], ang[0], ang[1], math.log(s), f * (lo + hi) / 2, f * (hi - lo) / 2, 0.0, 0.0]])
        model, J = _model(q, X, Y, X - ci[0], Y - ci[1], jacobian=True)
        var = cond["noise"] ** 2 + (SHOT_GAIN * np.maximum(model[0], 0) if shot else 0.0 * model[0]) + 1.0 / 12.0
        Jn = J[0, :7, :].T  # cx, cy, θ1, θ2, log s, m, a (no illumination gradient)
        fim = (Jn / var[:, None]).T @ Jn
        cov = np.linalg.inv(fim)[:2, :2]  # = the inverse of the Schur complement
        out[k] = math.sqrt(np.trace(cov))
    return out


# -------------------------------------------------------------------------- part 1 and 2
def project_renderer_image(T: np.ndarray, dist: np.ndarray, cond: dict, rng: np.random.Generator) -> np.ndarray:
    from calib_core.vision.render import board_texture, render_view

    K = camera_matrix()
    cam = StereoCamera.from_arrays(IMAGE_SIZE, K, dist, K, dist, np.eye(3), [-100.0, 0, 0])
    tex = board_texture(ROWS, COLS, SQUARE_MM)
    lo, hi = CONTRAST[cond["contrast"]]
    img = render_view(
        cam,
        "left",
        T,
        tex,
        background=lo + BACKGROUND * (hi - lo),
        blur_sigma_px=cond["blur"],
        noise_sigma=cond["noise"],
        levels=(lo, hi),
        rng=rng,
    )
    if cond["jpeg"]:
        _, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(cond["jpeg"])])
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    return img


def accuracy_part(n_poses: int, conditions: list, *, renderer: str) -> list[dict]:
    """Per condition: RMS error (px) per detector over the images all found, detection rates, CRB."""
    grid = pattern_grid(ROWS, COLS, SQUARE_MM)
    fine_cache: dict = {}
    rows_out = []
    for ci, (name, change) in enumerate(conditions):
        cond = BASE | change
        if renderer == "project" and (cond["vignette"]):
            continue
        dist = DISTORTION[cond["dist"]]
        poses = random_poses(n_poses, cond["square"], dist, seed=100 + cond["square"] + 7 * len(cond["dist"]))
        errs = {d: [] for d in DETECTORS}
        found_n = dict.fromkeys(DETECTORS, 0)
        crb_cell, crb_win, secs = [], [], {d: [] for d in DETECTORS}
        t_cond = time.perf_counter()
        for pi, T in enumerate(poses):
            rng = np.random.default_rng(1000 * ci + pi)
            truth = project(T, grid, dist)
            if renderer == "ours":
                key = (cond["square"], cond["dist"], pi)
                if key not in fine_cache:
                    fine_cache.clear() if len(fine_cache) > 8 else None
                    fine_cache[key] = render_fine(T, dist, cond["square"])
                fine, box = fine_cache[key]
                img = expose(finish(fine, box, cond["blur"]), cond, rng)
            else:
                img = project_renderer_image(T, dist, cond, rng)
            res = run_detectors(img, ROWS, COLS)
            for d, (c, sec) in res.items():
                secs[d].append(sec)
                found_n[d] += c is not None
            if all(c is not None for c, _ in res.values()):
                for d, (c, _) in res.items():
                    errs[d].append(nearest_errors(c, truth))
            shot = renderer == "ours"
            crb_cell.append(crb_rms(truth, T, dist, cond, capped=False, shot=shot))
            crb_win.append(crb_rms(truth, T, dist, cond, capped=True, shot=shot))
        rec = {"condition": name, "settings": cond, "images": len(poses), "common_images": len(errs["ours"])}
        for d in DETECTORS:
            e = np.concatenate(errs[d]) if errs[d] else np.zeros(0)
            rec[d] = {
                "rms_px": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                "max_px": float(e.max()) if e.size else float("nan"),
                "detected": found_n[d],
                "median_ms": float(np.median(secs[d]) * 1e3),
            }
        rec["crb_cell_px"] = float(np.sqrt(np.mean(np.concatenate(crb_cell) ** 2)))
        rec["crb_window_px"] = float(np.sqrt(np.mean(np.concatenate(crb_win) ** 2)))
        rows_out.append(rec)
        log(
            f"[{renderer}] {name}: ours {rec['ours']['rms_px']:.4f} sb {rec['sb']['rms_px']:.4f} "
            f"classic {rec['classic']['rms_px']:.4f} crb {rec['crb_cell_px']:.4f}/{rec['crb_window_px']:.4f} "
            f"found {found_n} ({time.perf_counter() - t_cond:.0f} s)"
        )
    return rows_out


# --------------------------------------------------------------------------------- part 3
def reorder_like(ref: np.ndarray, other: np.ndarray) -> np.ndarray | None:
    """``other``'s corners in ``ref``'s order (nearest corner); None if the match is not one-to-one."""
    d = np.linalg.norm(ref[:, None, :] - other[None, :, :], axis=2)
    idx = d.argmin(axis=1)
    if len(set(idx.tolist())) != len(ref) or d[np.arange(len(ref)), idx].max() > 3.0:
        return None
    return other[idx]


def kuka_part(limit: int | None) -> dict:
    files = sorted(KUKA.glob("im_*.png"))[:limit]
    obj = pattern_grid(KUKA_ROWS, KUKA_COLS, KUKA_SQUARE).astype(np.float32)
    per: dict[str, list] = {d: [] for d in DETECTORS}
    used, skipped = [], []
    size = None
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        size = img.shape[::-1]
        res = run_detectors(img, KUKA_ROWS, KUKA_COLS)
        ours = res["ours"][0]
        if any(c is None for c, _ in res.values()):
            skipped.append({"view": f.stem, "found": {d: res[d][0] is not None for d in DETECTORS}})
            log(f"[kuka_2] {f.stem}: skipped, found {skipped[-1]['found']}")
            continue
        others = {d: reorder_like(ours, res[d][0]) for d in ("sb", "classic")}
        if any(v is None for v in others.values()):
            skipped.append({"view": f.stem, "found": "orders could not be matched"})
            continue
        used.append(f.stem)
        per["ours"].append(ours)
        per["sb"].append(others["sb"])
        per["classic"].append(others["classic"])
        log(f"[kuka_2] {f.stem}: " + ", ".join(f"{d} {res[d][1] * 1e3:.0f} ms" for d in DETECTORS))
    out = {"views_used": used, "views_skipped": skipped, "detectors": {}}
    for d in DETECTORS:
        imgpts = [c.astype(np.float32).reshape(-1, 1, 2) for c in per[d]]
        rms, K, D, _, _, _, _, pve = cv2.calibrateCameraExtended([obj] * len(imgpts), imgpts, size, None, None)
        pve = pve.ravel()
        out["detectors"][d] = {
            "rms_px": float(rms),
            "per_view_px": pve.tolist(),
            "median_view_px": float(np.median(pve)),
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "dist": D.ravel().tolist(),
        }
    # A check that does not depend on each detector's own calibration: ours' calibration, every
    # detector's corners (the pose per view refitted).
    return out


# --------------------------------------------------------------------------------- part 4
def tracking_part(n_frames: int) -> dict:
    from calib_core.vision import Tracker
    from calib_core.vision.camera import default_stereo_camera

    from vision.scene import COLS as TC
    from vision.scene import PATTERN
    from vision.scene import ROWS as TR
    from vision.tracking import render_sequence, trajectory

    camera = default_stereo_camera()
    frames, truths = render_sequence(camera, trajectory(1.0, None), n_frames, seed=3)
    trackers = {m: Tracker(camera, PATTERN, TR, TC, subpixel=m) for m in ("model", "cornersubpix")}
    times: dict[str, list] = {m: [] for m in trackers}
    paths: dict[str, list] = {m: [] for m in trackers}
    errs: dict[str, list] = {m: [] for m in trackers}
    order = list(trackers)
    for i, (frame, T) in enumerate(zip(frames, truths, strict=True)):
        for m in order[i % 2 :] + order[: i % 2]:
            t0 = time.perf_counter()
            res = trackers[m].process(frame)
            times[m].append(time.perf_counter() - t0)
            paths[m].append(res.method if res.valid else "lost")
            if res.valid:
                errs[m].append(float(np.linalg.norm(res.T_camera_platform[:3, 3] - T[:3, 3])))
    out = {}
    for m in trackers:
        t = np.array(times[m][5:])  # after the first full detections
        p = np.array(paths[m][5:])
        pred = t[p == "predicted"]
        out[m] = {
            "frames": len(t),
            "median_ms": float(np.median(t) * 1e3),
            "mean_ms": float(np.mean(t) * 1e3),
            "p90_ms": float(np.percentile(t, 90) * 1e3),
            "predicted_frames": len(pred),
            "predicted_median_ms": float(np.median(pred) * 1e3) if pred.size else float("nan"),
            "fps_mean": float(1.0 / np.mean(t)),
            "paths": {k: int((p == k).sum()) for k in set(p.tolist())},
            "trans_err_median_mm": float(np.median(errs[m])) if errs[m] else float("nan"),
        }
    out["ratio_median"] = out["model"]["median_ms"] / out["cornersubpix"]["median_ms"]
    return out


# --------------------------------------------------------------------------------- report
def fmt(v: float, nd: int = 4) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


def accuracy_table(rows: list[dict]) -> str:
    header = [
        "condition",
        "images (common)",
        "ours RMS px",
        "SB RMS px",
        "classic RMS px",
        "found ours / SB / classic",
        "CRB cell px",
        "CRB window px",
        "ours / CRB cell",
        "ours ≤ SB",
    ]
    body = []
    for r in rows:
        o, s, c = r["ours"]["rms_px"], r["sb"]["rms_px"], r["classic"]["rms_px"]
        body.append(
            [
                r["condition"],
                f"{r['images']} ({r['common_images']})",
                fmt(o),
                fmt(s),
                fmt(c),
                f"{r['ours']['detected']} / {r['sb']['detected']} / {r['classic']['detected']}",
                fmt(r["crb_cell_px"]),
                fmt(r["crb_window_px"]),
                fmt(o / r["crb_cell_px"], 2),
                verdict(bool(o <= s)) if np.isfinite(o) and np.isfinite(s) else "–",
            ]
        )
    return md_table(header, body)


def report(res: dict) -> str:
    m = res["machine"]
    lines = [
        "# Sub-pixel chessboard corners: ours against OpenCV",
        "",
        f"Written by `benchmarks/bench_corners.py` on {res['when']} in {res['seconds']:.0f} s.",
        "",
        f"- Machine: {m['cpu']}, {m['nproc']} cores, shared; pinned by {m['pinned_by']}; load average "
        f"{m['loadavg_start'][0]:.2f} at start, {res['loadavg_end'][0]:.2f} at end. Python {m['python']}, "
        f"numpy {m['numpy']}, OpenCV {m['opencv']}.",
        f"- Code: commit {res['code']['git_commit']} (calib_core modified: {res['code']['calib_core_modified']}).",
        "- Detectors: *ours* = `detect_board` (classic + cornerSubPix + the blurred-saddle fit); *SB* = "
        "`findChessboardCornersSB` with `CALIB_CB_EXHAUSTIVE | CALIB_CB_ACCURACY`; *classic* = "
        '`detect_board(refine="cornersubpix")`. RMS = root mean square distance of every true corner to the '
        "nearest detected one, over the images all three detectors found.",
        "",
        "## 1. Independent renderer (area-integrated; distortion, blur, vignetting, read + shot noise, 8 bit, JPEG)",
        "",
        f"{POSES if not res['quick'] else res['poses']} poses per condition (tilt ≤ 35°), 7 × 10 inner corners, "
        "960 × 720, f = 1000 px. CRB: see the script's docstring (cell: every pixel a one-corner estimator "
        "can use; window: ours' pixels; JPEG's error is not in the bound).",
        "",
        accuracy_table(res["independent"]),
        "",
        "## 2. The project's renderer (`calib_core.vision.render.render_view`), same poses and conditions",
        "",
        "No vignetting or shot noise in that renderer (the vignetting row is left out); JPEG applied after.",
        "",
        accuracy_table(res["project"]),
        "",
    ]
    if res.get("kuka"):
        k = res["kuka"]
        lines += [
            "## 3. Real photographs: kuka_2 (28 × 1920 × 1200, 17 × 24 inner corners, 15 mm)",
            "",
            f"`cv2.calibrateCameraExtended` (default model: k1, k2, p1, p2, k3) per detector on the "
            f"{len(k['views_used'])} views all three found; skipped: "
            + (", ".join(f"{s['view']} ({s['found']})" for s in k["views_skipped"]) or "none")
            + ".",
            "",
            md_table(
                ["detector", "overall RMS px", "median per-view RMS px", "fx px", "fy px"],
                [
                    [
                        d,
                        fmt(k["detectors"][d]["rms_px"]),
                        fmt(k["detectors"][d]["median_view_px"]),
                        f"{k['detectors'][d]['fx']:.1f}",
                        f"{k['detectors'][d]['fy']:.1f}",
                    ]
                    for d in DETECTORS
                ],
            ),
            "",
            "Per view (RMS reprojection error, px):",
            "",
            md_table(
                ["view", "ours", "SB", "classic"],
                [
                    [v] + [fmt(k["detectors"][d]["per_view_px"][i]) for d in DETECTORS]
                    for i, v in enumerate(k["views_used"])
                ],
            ),
            "",
        ]
    if res.get("tracking"):
        t = res["tracking"]
        lines += [
            "## 4. Tracking cost (one core)",
            "",
            "`Tracker.process` on the same pre-rendered frames of the vision benchmark's moderate trajectory "
            "(project renderer, 1280 × 960, 6 × 9 corners), the two trackers frame by frame in turn; the first "
            "5 frames (full detections) left out.",
            "",
            md_table(
                [
                    "subpixel",
                    "frames",
                    "median ms",
                    "p90 ms",
                    "predicted-path median ms",
                    "mean fps",
                    "paths",
                    "median pose error mm",
                ],
                [
                    [
                        mth,
                        t[mth]["frames"],
                        fmt(t[mth]["median_ms"], 2),
                        fmt(t[mth]["p90_ms"], 2),
                        fmt(t[mth]["predicted_median_ms"], 2),
                        f"{t[mth]['fps_mean']:.0f}",
                        ", ".join(f"{a} {b}" for a, b in sorted(t[mth]["paths"].items())),
                        fmt(t[mth]["trans_err_median_mm"], 4),
                    ]
                    for mth in ("model", "cornersubpix")
                ],
            ),
            "",
            f"Cost ratio (median, model / cornersubpix): **{t['ratio_median']:.2f}×**.",
            "",
        ]
    lines += ["## Targets", "", md_table(["target", "result", "measured"], res["targets"]), ""]
    return "\n".join(lines)


def targets(res: dict) -> list[list[str]]:
    out = []
    for part, label in (("independent", "independent renderer"), ("project", "project renderer")):
        for r in res[part]:
            o, s = r["ours"]["rms_px"], r["sb"]["rms_px"]
            ok = np.isfinite(o) and np.isfinite(s) and o <= s
            out.append([f"ours ≤ SB, {label}: {r['condition']}", verdict(bool(ok)), f"{fmt(o)} vs {fmt(s)} px"])
        base = res[part][0]
        o = base["ours"]["rms_px"]
        out.append(
            [
                f"ours ≤ {TARGET_RMS} px RMS at blur 0.8 / noise 3, {label}",
                verdict(bool(np.isfinite(o) and o <= TARGET_RMS)),
                f"{fmt(o)} px (CRB {fmt(base['crb_cell_px'])} px, ratio {fmt(o / base['crb_cell_px'], 2)})",
            ]
        )
        rate = [r["ours"]["detected"] >= r["sb"]["detected"] for r in res[part]]
        out.append([f"ours detects as many images as SB at every condition, {label}", verdict(all(rate)), ""])
    if res.get("kuka"):
        k = res["kuka"]["detectors"]
        out.append(
            [
                "kuka_2: ours' median per-view RMS ≤ SB's",
                verdict(k["ours"]["median_view_px"] <= k["sb"]["median_view_px"]),
                f"{fmt(k['ours']['median_view_px'])} vs {fmt(k['sb']['median_view_px'])} px",
            ]
        )
    if res.get("tracking"):
        t = res["tracking"]["model"]
        out.append(
            ["tracking with the model refinement ≥ 60 fps (mean)", verdict(t["fps_mean"] >= 60), f"{t['fps_mean']:.0f}"]
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 poses, 4 conditions, 4 real views; writes nothing")
    ap.add_argument("--output", type=Path, help=f"directory for corners.md / .json (default {common.RESULTS_DIR})")
    ap.add_argument("--core", default="0", help="the core to pin to (taskset -c CORE)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    ap.add_argument("--parts", default="1234", help="which parts to run (digits)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    from vision.pinning import machine_info

    t0 = time.perf_counter()
    poses = 2 if args.quick else POSES
    conds = CONDITIONS[:1] + CONDITIONS[6:8] + CONDITIONS[9:10] if args.quick else CONDITIONS
    res: dict = {"machine": machine_info(), "when": utc_stamp(), "quick": args.quick, "poses": poses}
    res["machine"]["pinned_by"] = os.environ.get(PIN_ENV, "not pinned (--no-pin)")  # pinning's own reads its PIN_ENV
    res["code"] = source_info("calib_core", root=ROOT)
    res["independent"] = accuracy_part(poses, conds, renderer="ours") if "1" in args.parts else []
    res["project"] = accuracy_part(poses, conds, renderer="project") if "2" in args.parts else []
    res["kuka"] = kuka_part(4 if args.quick else None) if "3" in args.parts else None
    res["tracking"] = tracking_part(60 if args.quick else 240) if "4" in args.parts else None
    res["seconds"] = time.perf_counter() - t0
    res["loadavg_end"] = list(os.getloadavg())
    if res["independent"] and res["project"]:
        res["targets"] = targets(res)
    else:
        res["targets"] = []
    md = report(res) if res["independent"] and res["project"] else ""
    print(md or common.to_jsonable(res))
    write_results(common.results_dir(args.output, args.quick), "corners", md, common.to_jsonable(res), log=log)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
