"""Part 1, tracking speed on one core: ``Tracker.process`` on pre-rendered frames, path by path.

(a) the steady-state ``predicted`` path, (b) the ``window`` path (the tracker's own window frames,
and ``detect_board(roi=…)`` × 2 + ``measure_detections`` on consecutive frames, step by step),
(c) a full-frame search with ``classic``, (d) with ``sb``; the ``sb``/``classic`` ratio, the path
mix of a smooth trajectory, and what the tracker returns when the board jumps between two frames.
Times in s inside, ms in the results (:func:`vision.scene.ms_stats`); distances in mm.
"""

from __future__ import annotations

import inspect
import itertools
from collections.abc import Callable

import cv2
import numpy as np

from calib_core.vision import Tracker, detect_board
from calib_core.vision.camera import StereoCamera
from calib_core.vision.detect import board_roi, corner_sharpness
from calib_core.vision.measure import measure_detections
from calib_core.vision.render import default_background, render_pair
from calib_core.vision.tracking import StereoFrame, SyntheticSource

from common import timed  # benchmarks/common.py (the entry point's folder is on sys.path)
from vision.scene import (
    COLS,
    PATTERN,
    ROWS,
    SQUARE,
    TAU,
    Array,
    Log,
    corners_in_camera,
    image_margin,
    ms_stats,
    pose,
    pose_error,
)

FPS = 60.0  # frame rate of the rendered trajectories (and the target)
TARGET_FPS = 60.0
TRACKER_REFINE = inspect.signature(Tracker).parameters["subpixel"].default
"""The tracker's own sub-pixel step (``cornerSubPix``: the saddle fit costs ~10× a frame), which the
step-by-step rows use too; ``detect_board``'s one-shot default is the fit."""
SB_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY  # what detect_board(detector="sb") uses
WRONG_MM = 1.0  # a valid tracked pose farther than this from the truth is counted as wrong
JUMPS = ((0.2, 0.0), (0.35, 0.0), (0.5, 0.0), (0.5, 0.5), (0.75, 0.0), (1.0, 0.0), (0.0, 1.0), (2.0, 0.0))
"""Board displacements between two frames, in squares along the board's (x, y) axes."""


def spacing_px(corners: Array) -> float:
    """Median distance (px) between neighbouring detected corners (N, 2), the smaller of rows and columns."""
    g = corners.reshape(ROWS, COLS, 2)
    return float(
        min(
            np.median(np.linalg.norm(np.diff(g, axis=1), axis=2)),
            np.median(np.linalg.norm(np.diff(g, axis=0), axis=2)),
        )
    )


def trajectory(speed: float, occlusion: tuple[float, float] | None) -> Callable[[float], Array | None]:
    """A smooth Lissajous motion of the board ~0.8–1.2 m deep, tilted ≤ ~30°, spun ≤ ~35°.

    ``speed`` scales time (1: median ≈ 160 mm/s of the board centre); the board is hidden
    (``None``, an empty frame) during ``occlusion`` (seconds).
    """

    def pose_at(t: float) -> Array | None:
        if occlusion is not None and occlusion[0] <= t < occlusion[1]:
            return None
        s = speed * t
        x = 100 + 110 * np.sin(TAU * 0.21 * s)
        y = 60 * np.sin(TAU * 0.29 * s + 0.5)
        z = 1000 + 180 * np.sin(TAU * 0.16 * s + 1.0)
        rvec = [0.35 * np.sin(TAU * 0.19 * s), 0.30 * np.sin(TAU * 0.23 * s + 1.0), 0.6 * np.sin(TAU * 0.11 * s + 0.3)]
        return pose(rvec, [x, y, z])

    return pose_at


def render_sequence(camera: StereoCamera, pose_at, n: int, seed: int) -> tuple[list[StereoFrame], list]:
    """``n`` frames at 60 fps from a :class:`SyntheticSource` (rendered now, timed never)."""
    times = iter(np.arange(n) / FPS)
    src = SyntheticSource(camera, ROWS, COLS, SQUARE, pose_at, clock=lambda: float(next(times)), seed=seed)
    frames = [src.read() for _ in range(n)]
    truths = [pose_at(f.timestamp) for f in frames]
    return frames, truths


def sequence_info(camera: StereoCamera, truths: list) -> dict:
    vis = [T for T in truths if T is not None]
    speeds = [
        np.linalg.norm(b[:3, 3] - a[:3, 3]) * FPS
        for a, b in itertools.pairwise(truths)
        if a is not None and b is not None
    ]
    return {
        "frames": len(truths),
        "hidden_frames": len(truths) - len(vis),
        "depth_mm": [float(min(T[2, 3] for T in vis)), float(max(T[2, 3] for T in vis))],
        "speed_mm_s_median": float(np.median(speeds)),
        "speed_mm_s_max": float(np.max(speeds)),
        "min_margin_px": float(min(image_margin(camera, T) for T in vis)),
    }


def run_tracker(tracker: Tracker, frames: list[StereoFrame], truths: list) -> list[dict]:
    """Every frame in order through one tracker (reset first): wall time, path, error vs truth."""
    tracker.reset()
    out = []
    for frame, T in zip(frames, truths, strict=True):
        sec, res = timed(lambda frame=frame: tracker.process(frame))
        rec = {"s": sec, "method": res.method if res.valid else "lost", "status": res.status, "visible": T is not None}
        if res.valid and T is not None:
            rec["trans_mm"], rec["rot_rad"] = pose_error(res.T_camera_platform, T)
        out.append(rec)
    return out


def summarize_run(passes: list[list[dict]]) -> dict:
    """Path mix (first pass; the tracker is deterministic) and per-path times (all passes).

    Frames with the board in view are split by the path that produced the pose (``lost``: no
    valid pose); frames with the board hidden are one group, whatever the tracker answered.
    """
    first = passes[0]
    n = len(first)
    allrec = [r for p in passes for r in p]
    paths = {}
    for m in ("predicted", "window", "full", "lost"):
        recs = [r for r in first if r["visible"] and r["method"] == m]
        errs = [r["trans_mm"] for r in recs if "trans_mm" in r]
        paths[m] = {
            "frames": len(recs),
            "fraction": len(recs) / n,
            "time": ms_stats([r["s"] for r in allrec if r["visible"] and r["method"] == m]),
            "trans_err_median_mm": float(np.median(errs)) if errs else float("nan"),
            "trans_err_max_mm": float(np.max(errs)) if errs else float("nan"),
            "wrong": int(sum(e > WRONG_MM for e in errs)),
        }
    hidden = [r for r in first if not r["visible"]]
    paths["hidden"] = {
        "frames": len(hidden),
        "fraction": len(hidden) / n,
        "time": ms_stats([r["s"] for r in allrec if not r["visible"]]),
        "trans_err_median_mm": float("nan"),
        "trans_err_max_mm": float("nan"),
        "wrong": int(sum(r["method"] != "lost" for r in hidden)),  # a valid pose with no board in view
        "answers": {m: sum(r["method"] == m for r in hidden) for m in {r["method"] for r in hidden}},
    }
    per_pass_mean = [float(np.mean([r["s"] for r in p])) for p in passes]
    return {
        "paths": paths,
        "all": ms_stats([r["s"] for r in allrec]),
        "mean_ms": 1e3 * float(np.median(per_pass_mean)),
        "fps_of_mean": 1.0 / float(np.median(per_pass_mean)),
        "passes": len(passes),
    }


def tracking_benchmark(camera: StereoCamera, n: dict, log: Log) -> dict:
    """Part 1 with the sizes ``n`` (``SIZES`` of the entry point): every path's times, the path mix, jumps."""
    res: dict = {}
    # --- the moderate trajectory, with a 0.2 s occlusion in the middle
    frames_total = n["traj_frames"]
    occ = (0.5 * frames_total / FPS, 0.5 * frames_total / FPS + 0.2)
    moderate = trajectory(1.0, occ)
    log(f"[1] rendering {frames_total} frames (moderate trajectory) …")
    frames, truths = render_sequence(camera, moderate, frames_total, seed=11)
    res["moderate_info"] = sequence_info(camera, truths)
    res["moderate_info"]["occlusion_s"] = list(occ)
    fast_pose = trajectory(2.0, None)
    log(f"[1] rendering {n['fast_frames']} frames (fast trajectory) …")
    fast_frames, fast_truths = render_sequence(camera, fast_pose, n["fast_frames"], seed=12)
    res["fast_info"] = sequence_info(camera, fast_truths)

    tracker = Tracker(camera, PATTERN, ROWS, COLS)  # classic, refine=False: the tracking defaults
    log("[1] realistic runs …")
    passes = [run_tracker(tracker, frames, truths) for _ in range(n["passes"])]
    res["moderate"] = summarize_run(passes)
    res["fast"] = summarize_run([run_tracker(tracker, fast_frames, fast_truths)])

    # --- (b) window path, component by component, on consecutive frames of the moderate run
    visible = [i for i in range(len(frames) - 1) if truths[i] is not None and truths[i + 1] is not None]
    idx = [visible[k] for k in np.linspace(0, len(visible) - 1, n["n_window"]).round().astype(int)]
    size = camera.image_size
    comp = {k: [] for k in ("detect_roi", "measure", "window_total", "findcb_roi", "sharp_full", "sharp_crop")}
    sharp_diff = 0.0
    window_fail = 0
    log(f"[1] window path on {len(idx)} consecutive pairs …")
    for i in idx:
        prev = [
            detect_board(img, ROWS, COLS, thorough=False, refine=TRACKER_REFINE)
            for img in (frames[i].left, frames[i].right)
        ]
        if not all(d.ok for d in prev):
            window_fail += 1
            continue
        rois = [board_roi(d.corners, size) for d in prev]
        cur = (frames[i + 1].left, frames[i + 1].right)
        t_det, dets = [], []
        for img, roi in zip(cur, rois, strict=True):
            s, d = timed(
                lambda img=img, roi=roi: detect_board(img, ROWS, COLS, roi=roi, thorough=False, refine=TRACKER_REFINE)
            )
            t_det.append(s)
            dets.append(d)
        if not all(d.ok for d in dets):
            window_fail += 1
            continue
        s_meas, _ = timed(
            lambda dets=dets: measure_detections(camera, PATTERN, dets[0].corners, dets[1].corners, refine=False)
        )
        comp["detect_roi"] += t_det
        comp["measure"].append(s_meas)
        comp["window_total"].append(sum(t_det) + s_meas)
        # Where the window detection's time goes (left image): the search, and the sharpness check.
        x, y, w, h = rois[0]
        view = cur[0][y : y + h, x : x + w]
        comp["findcb_roi"].append(timed(lambda view=view: cv2.findChessboardCorners(view, (COLS, ROWS), flags=0))[0])
        c, sp = dets[0].corners, spacing_px(dets[0].corners)
        s_full, v_full = timed(lambda c=c, sp=sp, img=cur[0]: corner_sharpness(img, c, sp))
        s_crop, v_crop = timed(lambda c=c - (x, y), sp=sp, view=view: corner_sharpness(view, c, sp))
        comp["sharp_full"].append(s_full)
        comp["sharp_crop"].append(s_crop)
        sharp_diff = max(sharp_diff, abs(float(v_full) - float(v_crop)))
    res["window_components"] = {k: ms_stats(v) for k, v in comp.items()}
    res["window_components"]["sharpness_crop_vs_full_max_abs_diff"] = sharp_diff
    res["window_components"]["failed_pairs"] = window_fail

    # --- (c) full frame, classic: the tracker after reset(); (d) the same with detector="sb"
    idx_full = [visible[k] for k in np.linspace(0, len(visible) - 1, n["n_full"]).round().astype(int)]
    log(f"[1] full-frame classic on {len(idx_full)} frames …")
    full_s, full_methods = [], []
    det_full = []
    for i in idx_full:
        tracker.reset()
        s, r = timed(lambda i=i: tracker.process(frames[i]))
        full_methods.append(r.method if r.valid else "lost")
        if r.valid and r.method == "full":
            full_s.append(s)
        det_full.append(
            timed(lambda i=i: detect_board(frames[i].left, ROWS, COLS, thorough=False, refine=TRACKER_REFINE))[0]
        )
    res["full_classic"] = ms_stats(full_s)
    res["full_classic"]["methods"] = {m: full_methods.count(m) for m in set(full_methods)}
    res["detect_full_classic"] = ms_stats(det_full)

    idx_sb = [visible[k] for k in np.linspace(0, len(visible) - 1, n["n_sb"]).round().astype(int)]
    log(f"[1] full-frame sb on {len(idx_sb)} frames (≈ 1 s each) …")
    tracker_sb = Tracker(camera, PATTERN, ROWS, COLS, detector="sb")
    sb_s, sb_methods = [], []
    det_c, det_sb, det_plain_sb = [], [], []
    for i in idx_sb:
        tracker_sb.reset()
        s, r = timed(lambda i=i: tracker_sb.process(frames[i]))
        sb_methods.append(r.method if r.valid else "lost")
        if r.valid and r.method == "full":
            sb_s.append(s)
        for img in (frames[i].left, frames[i].right):  # detection only, interleaved, same images
            det_c.append(
                float(
                    np.median(
                        [
                            timed(lambda img=img: detect_board(img, ROWS, COLS, thorough=False, refine=TRACKER_REFINE))[
                                0
                            ]
                            for _ in range(3)
                        ]
                    )
                )
            )
            det_sb.append(timed(lambda img=img: detect_board(img, ROWS, COLS, detector="sb"))[0])
            det_plain_sb.append(timed(lambda img=img: cv2.findChessboardCornersSB(img, (COLS, ROWS)))[0])
    res["full_sb"] = ms_stats(sb_s)
    res["full_sb"]["methods"] = {m: sb_methods.count(m) for m in set(sb_methods)}
    res["detect_classic"] = ms_stats(det_c)
    res["detect_sb"] = ms_stats(det_sb)
    res["detect_plain_sb"] = ms_stats(det_plain_sb)
    res["sb_over_classic_detect"] = float(np.median(det_sb) / np.median(det_c))
    res["sb_over_classic_per_image_median"] = float(np.median(np.asarray(det_sb) / np.asarray(det_c)))
    res["sb_over_classic_pipeline"] = res["full_sb"]["median_ms"] / res["full_classic"]["median_ms"]

    # --- what the tracker returns when the board jumps between two frames
    log("[1] jump check …")
    bases = [
        truths[visible[k]] for k in np.linspace(0, len(visible) - 1, n["jump_bases"] + 2)[1:-1].round().astype(int)
    ]
    rng = np.random.default_rng(5)
    jumps = []
    for jx, jy in JUMPS:
        rows = []
        for T0 in bases:
            T1 = T0.copy()
            T1[:3, 3] += SQUARE * (jx * T0[:3, 0] + jy * T0[:3, 1])
            a = StereoFrame(*render_pair(camera, T0, ROWS, COLS, SQUARE, rng=rng), 0.0)
            b = StereoFrame(*render_pair(camera, T1, ROWS, COLS, SQUARE, rng=rng), 1 / FPS)
            tracker.reset()
            tracker.process(a)
            r = tracker.process(b)
            px = np.median(
                np.linalg.norm(
                    camera.project(corners_in_camera(T1))[0] - camera.project(corners_in_camera(T0))[0], axis=1
                )
            )
            row = {"method": r.method if r.valid else "lost", "shift_px": float(px)}
            if r.valid:
                row["err_new_mm"] = pose_error(r.T_camera_platform, T1)[0]
                row["err_old_mm"] = pose_error(r.T_camera_platform, T0)[0]
            rows.append(row)
        errs = [r["err_new_mm"] for r in rows if "err_new_mm" in r]
        jumps.append(
            {
                "label": f"({jx:g}, {jy:g})",
                "squares": [jx, jy],
                "shift_mm": float(SQUARE * np.hypot(jx, jy)),
                "shift_px_median": float(np.median([r["shift_px"] for r in rows])),
                "methods": {m: sum(r["method"] == m for r in rows) for m in {r["method"] for r in rows}},
                "err_new_max_mm": float(max(errs)) if errs else float("nan"),
                "err_old_min_mm": float(min(r["err_old_mm"] for r in rows if "err_old_mm" in r))
                if errs
                else float("nan"),
                "wrong": int(sum(e > WRONG_MM for e in errs)),
                "cases": len(rows),
            }
        )
    # The board leaves the view: SyntheticSource's empty frame (uniform grey), and a background
    # with the renderer's noise (what a camera would see).
    w, h = camera.image_size
    noisy = np.clip(np.asarray(default_background(w, h)) + rng.normal(0.0, 2.0, (h, w)), 0, 255).astype(np.uint8)
    empties = {
        "hidden: uniform grey frame (SyntheticSource's empty frame)": np.full((h, w), 40, np.uint8),
        "hidden: smooth background + noise σ 2": noisy,
    }
    for label, img in empties.items():
        rows = []
        for T0 in bases:
            a = StereoFrame(*render_pair(camera, T0, ROWS, COLS, SQUARE, rng=rng), 0.0)
            tracker.reset()
            tracker.process(a)
            answers = [tracker.process(StereoFrame(img, img.copy(), (k + 1) / FPS)) for k in range(3)]
            rows.append([r.method if r.valid else "lost" for r in answers])
        flat = [m for r in rows for m in r]
        jumps.append(
            {
                "label": label,
                "squares": None,
                "shift_mm": float("nan"),
                "shift_px_median": float("nan"),
                "methods": {m: flat.count(m) for m in set(flat)},
                "err_new_max_mm": float("nan"),
                "err_old_min_mm": float("nan"),
                "wrong": sum(m != "lost" for m in flat),
                "cases": len(flat),
            }
        )
    res["jumps"] = jumps
    res["image"] = {"width": camera.width, "height": camera.height}
    return res
