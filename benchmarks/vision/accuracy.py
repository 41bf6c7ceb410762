"""Part 2, 3D corner and pose error of ``measure_pair`` (classic, sb) against a plain OpenCV pipeline.

Plain: ``findChessboardCornersSB`` on both images, ``undistortPoints``, ``triangulatePoints``, no
``correctMatches``; its corners are put into the truth's order by nearest truth corner, in each
image, before triangulation. Rendered pairs at random visible poses; errors in mm (3D) and px (2D).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.distance import cdist

from calib_core.registration import umeyama
from calib_core.vision import MeasurementError, measure_pair
from calib_core.vision.camera import StereoCamera
from calib_core.vision.pose import pose_from_points
from calib_core.vision.render import render_pair

from common import timed  # benchmarks/common.py (the entry point's folder is on sys.path)
from vision.scene import (
    COLS,
    PATTERN,
    ROWS,
    SQUARE,
    Array,
    Log,
    corners_in_camera,
    ms_stats,
    pose_error,
    random_visible_pose,
    rms,
)


def plain_triangulate(camera: StereoCamera, left: Array, right: Array) -> Array:
    """Plain OpenCV: ``undistortPoints`` (default criteria) + ``triangulatePoints``, no ``correctMatches``."""
    ul = cv2.undistortPoints(left.reshape(-1, 1, 2), camera.M1, camera.D1, P=camera.M1).reshape(-1, 2)
    ur = cv2.undistortPoints(right.reshape(-1, 1, 2), camera.M2, camera.D2, P=camera.M2).reshape(-1, 2)
    P1, P2 = camera.projection_matrices
    Xh = cv2.triangulatePoints(P1, P2, ul.T, ur.T)
    return (Xh[:3] / Xh[3]).T


def order_to_truth(detected: Array, truth: Array) -> tuple[Array | None, Array | None]:
    """Detected corners put in the truth's order by nearest truth corner; the permutation, or None."""
    nearest = cdist(detected, truth).argmin(axis=1)
    if len(np.unique(nearest)) != len(truth):
        return None, None
    out = np.empty_like(detected)
    out[nearest] = detected
    return out, nearest


def opencv_plain(camera: StereoCamera, left_img: Array, right_img: Array, truth_l: Array, truth_r: Array) -> dict:
    """The plain pipeline of the issue; its corner order aligned to the truth (benchmark only)."""
    found_l, cl = cv2.findChessboardCornersSB(left_img, (COLS, ROWS))
    found_r, cr = cv2.findChessboardCornersSB(right_img, (COLS, ROWS))
    if not (found_l and found_r):
        return {"ok": False, "why": "not found"}
    cl, cr = cl.reshape(-1, 2).astype(float), cr.reshape(-1, 2).astype(float)
    al, pl = order_to_truth(cl, truth_l)
    ar, pr = order_to_truth(cr, truth_r)
    if al is None or ar is None:
        return {"ok": False, "why": "order alignment failed"}
    X = plain_triangulate(camera, al, ar)
    return {
        "ok": True,
        "left": al,
        "right": ar,
        "points": X,
        "raw_orders_agree": bool(np.array_equal(pl, pr)),
        "raw_order_is_pattern": bool(np.array_equal(pl, np.arange(len(pl))) and np.array_equal(pr, np.arange(len(pr)))),
    }


def accuracy_benchmark(camera: StereoCamera, n_pairs: int, log: Log) -> dict:
    """Part 2 on ``n_pairs`` rendered pairs: corner (mm, px) and pose (mm, rad) errors of every method."""
    rng = np.random.default_rng(2024)
    render_rng = np.random.default_rng(7)
    rows: list[dict] = []
    log(f"[2] {n_pairs} random pairs (≈ 1.5 s each: the sb detector dominates) …")
    for k in range(n_pairs):
        T = random_visible_pose(camera, rng)
        X = corners_in_camera(T)
        tl, tr = camera.project(X)
        left, right = render_pair(camera, T, ROWS, COLS, SQUARE, rng=render_rng)
        row = {"T": T, "X": X, "truth_l": tl, "truth_r": tr, "tilt_deg": None}
        los = T[:3, 3] / np.linalg.norm(T[:3, 3])
        row["tilt_deg"] = float(np.degrees(np.arccos(np.clip(T[:3, 2] @ los, -1, 1))))
        for det in ("classic", "sb"):
            try:
                s, m = timed(
                    lambda det=det, left=left, right=right: measure_pair(
                        camera, left, right, ROWS, COLS, PATTERN, detector=det
                    )
                )
            except MeasurementError as exc:
                row[det] = {"ok": False, "why": f"{exc.status}: {exc}"}
                continue
            pfp = pose_from_points(PATTERN, m.points_camera, m.covariance)
            row[det] = {
                "ok": True,
                "s": s,
                "left": m.left_px,
                "right": m.right_px,
                "points": m.points_camera,
                "T_refined": m.T_camera_pattern,
                "T_pfp": pfp.T,
                "T_umeyama": umeyama(PATTERN, m.points_camera),
                "points_plain_tri": plain_triangulate(camera, m.left_px, m.right_px),
            }
        s, pl = timed(lambda left=left, right=right, tl=tl, tr=tr: opencv_plain(camera, left, right, tl, tr))
        pl["s"] = s
        if pl["ok"]:
            pl["T_umeyama"] = umeyama(PATTERN, pl["points"])
        row["plain"] = pl
        rows.append(row)
        if (k + 1) % 10 == 0:
            log(f"    {k + 1}/{n_pairs}")
    common = [r for r in rows if r["classic"]["ok"] and r["sb"]["ok"] and r["plain"]["ok"]]

    def corner_stats(get_pts, get_px=None) -> dict:
        err, lat, dep = [], [], []
        px = []
        clean = []  # corner errors of the pairs with no corner > 5 mm off
        for r in common:
            e = get_pts(r) - r["X"]
            los = r["X"] / np.linalg.norm(r["X"], axis=1, keepdims=True)
            d = np.sum(e * los, axis=1)
            err.append(np.linalg.norm(e, axis=1))
            if err[-1].max() <= 5.0:
                clean.append(err[-1])
            dep.append(d)
            lat.append(np.linalg.norm(e - d[:, None] * los, axis=1))
            if get_px is not None:
                left, right = get_px(r)
                px += [np.linalg.norm(left - r["truth_l"], axis=1), np.linalg.norm(right - r["truth_r"], axis=1)]
        err, lat, dep = np.concatenate(err), np.concatenate(lat), np.concatenate(dep)
        return {
            "rms_mm": rms(err),
            "rms_mm_clean_pairs": rms(np.concatenate(clean)) if clean else float("nan"),
            "pair_rms_median_mm": float(np.median([rms(e) for e in np.split(err, len(common))])),
            "lateral_rms_mm": rms(lat),
            "depth_rms_mm": rms(dep),
            "max_mm": float(err.max()),
            "pairs_corner_over_5mm": int(
                sum(np.max(np.linalg.norm(get_pts(r) - r["X"], axis=1)) > 5.0 for r in common)
            ),
            "corners_over_1px": int(sum(np.sum(e > 1.0) for e in px)) if px else -1,
            "px_rms": rms(np.concatenate(px)) if px else float("nan"),
        }

    corners = {
        "ours_classic": corner_stats(
            lambda r: r["classic"]["points"], lambda r: (r["classic"]["left"], r["classic"]["right"])
        ),
        "ours_sb": corner_stats(lambda r: r["sb"]["points"], lambda r: (r["sb"]["left"], r["sb"]["right"])),
        "plain": corner_stats(lambda r: r["plain"]["points"], lambda r: (r["plain"]["left"], r["plain"]["right"])),
        "classic_corners_plain_tri": corner_stats(lambda r: r["classic"]["points_plain_tri"]),
        "sb_corners_plain_tri": corner_stats(lambda r: r["sb"]["points_plain_tri"]),
    }
    corners["ours_classic"]["time"] = ms_stats([r["classic"]["s"] for r in common])
    corners["ours_sb"]["time"] = ms_stats([r["sb"]["s"] for r in common])
    corners["plain"]["time"] = ms_stats([r["plain"]["s"] for r in common])

    def pose_stats(get_T) -> dict:
        e = np.array([pose_error(get_T(r), r["T"]) for r in common])
        return {
            "trans_rms_mm": rms(e[:, 0]),
            "trans_median_mm": float(np.median(e[:, 0])),
            "rot_rms_rad": rms(e[:, 1]),
            "rot_median_rad": float(np.median(e[:, 1])),
        }

    poses = {
        "plain_umeyama": pose_stats(lambda r: r["plain"]["T_umeyama"]),
        "classic_umeyama": pose_stats(lambda r: r["classic"]["T_umeyama"]),
        "classic_pfp": pose_stats(lambda r: r["classic"]["T_pfp"]),
        "classic_refined": pose_stats(lambda r: r["classic"]["T_refined"]),
        "sb_umeyama": pose_stats(lambda r: r["sb"]["T_umeyama"]),
        "sb_pfp": pose_stats(lambda r: r["sb"]["T_pfp"]),
        "sb_refined": pose_stats(lambda r: r["sb"]["T_refined"]),
    }
    failures = {
        m: [f"pair {i}: {r[m]['why']}" for i, r in enumerate(rows) if not r[m]["ok"]]
        for m in ("classic", "sb", "plain")
    }
    plain_ok = [r["plain"] for r in rows if r["plain"]["ok"]]
    pose_keys = {"plain_umeyama": ("plain", "T_umeyama")} | {
        f"{d}_{k}": (d, f"T_{k}") for d in ("classic", "sb") for k in ("umeyama", "pfp", "refined")
    }
    per_pair = [
        {
            "depth_mm": float(r["T"][2, 3]),
            "tilt_deg": r["tilt_deg"],
            "pose_errors_mm_rad": {
                k: pose_error(r[d][t], r["T"]) if r[d]["ok"] else None for k, (d, t) in pose_keys.items()
            },
            "corner_rms_mm": {
                k: rms(np.linalg.norm(r[k]["points"] - r["X"], axis=1)) if r[k]["ok"] else None
                for k in ("classic", "sb", "plain")
            },
        }
        for r in rows
    ]
    return {
        "per_pair": per_pair,
        "pairs": len(rows),
        "common": len(common),
        "failures": failures,
        "corners": corners,
        "poses": poses,
        "plain_raw_orders_disagree": int(sum(not p["raw_orders_agree"] for p in plain_ok)),
        "plain_raw_order_not_pattern": int(sum(not p["raw_order_is_pattern"] for p in plain_ok)),
        "plain_ok": len(plain_ok),
        "depth_mm": [float(min(r["T"][2, 3] for r in rows)), float(max(r["T"][2, 3] for r in rows))],
        "tilt_deg_max": float(max(r["tilt_deg"] for r in rows)),
    }
