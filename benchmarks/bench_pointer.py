"""Benchmark of the tracked pointer (issue 11): pivot calibration and digitising accuracy from rendered
stereo images of its ChArUco board, at the simulated patient's distance, and the time a digitise takes.

The pointer is the service's (:func:`calib_core.anatomy.pointer.default_pointer_tool`: 4 × 5
squares of 10 mm, DICT_4X4_50, tip 120 mm from the board's centre), simulated by
:class:`app.pointer.SimulatedPointer` (the project's renderer with the simulated rig's blur and
sensor noise, fresh noise each frame; its true tip 1.8 mm off the drawing's) and measured by the
real ChArUco front end (:func:`calib_core.anatomy.pointer.measure_pointer`), as ``POST
/pointer/pivot`` and ``POST /pointer/digitise`` do.

1. Pivot calibrations: 16 poses each (a ±25° cone about a divot ~800 mm away), 12 times
   with fresh poses: pivot RMS, the tip offset's error against the truth and its predicted σ.
2. FLE: 40 touches of points on the phantom's exposed distal femur (its default pose, ~800 mm
   from the camera), each digitised from 8 frames with each calibration (a session has one, its
   error common to every touch; pooled over the calibrations): the 3-D RMS of the digitised tip
   against the truth, split into lateral (across the line of sight, 2-D) and depth (along it);
   the same with the true tip offset (the front end's share alone) and from 1 frame; the
   propagated covariance against the errors (mean Mahalanobis²; 3 when calibrated). Target:
   pooled FLE ≤ 0.25 mm.
3. Time: one digitise (8 frames rendered and measured) and its measurement alone, one pivot
   calibration (16 poses), medians.

    python benchmarks/bench_pointer.py [--quick] [--output DIR]

The full run writes ``benchmarks/results/pointer.md`` and ``pointer.json``; ``--quick`` writes
nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # this checkout's calib_core and app

import cv2

from app.pointer import SimulatedPointer
from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.phantom import Patient, bone_mesh
from calib_core.anatomy.pointer import (
    FRAME_CORRELATION,
    measure_pointer,
    pivot_calibration,
    tip_in_camera,
)
from calib_core.vision.camera import default_stereo_camera
from calib_core.vision.measure import MeasurementError

FRAMES = 8
PIVOT_POSES = 16
FLE_TARGET_MM = 0.25


def fmt(x: float, d: int = 3) -> str:
    return f"{x:.{d}f}"


def split_errors(err: np.ndarray, truth: np.ndarray) -> dict:
    """3-D, lateral (2-D, across the line of sight from the camera's origin) and depth RMS (mm)."""
    u = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    depth = np.sum(err * u, axis=1)
    lateral2 = np.sum(err**2, axis=1) - depth**2
    return {
        "rms_3d_mm": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
        "rms_lateral_mm": float(np.sqrt(np.mean(lateral2))),
        "rms_depth_mm": float(np.sqrt(np.mean(depth**2))),
        "max_3d_mm": float(np.max(np.linalg.norm(err, axis=1))),
        "mean_mm": err.mean(axis=0).tolist(),
    }


def tips_of(poses, offset, offset_cov=None, frames=FRAMES):
    """The digitised tip (mean of the frames' tips) and covariance, as :func:`measure_tip` forms them."""
    tips = [tip_in_camera(p.T_camera_pointer, offset, p.covariance) for p in poses[:frames]]
    n = len(tips)
    point = np.mean([t.point for t in tips], axis=0)
    cov = np.mean([t.covariance for t in tips], axis=0) * (FRAME_CORRELATION + (1 - FRAME_CORRELATION) / n)
    if offset_cov is not None:
        R = np.mean([p.T_camera_pointer[:3, :3] for p in poses[:frames]], axis=0)
        cov = cov + R @ offset_cov @ R.T
    return point, cov


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smoke check: fewer trials, nothing written")
    ap.add_argument("--output", type=Path, default=None, help="directory for pointer.md/.json")
    args = ap.parse_args()
    n_pivots, n_touches = (2, 8) if args.quick else (12, 40)
    load_before = os.getloadavg()[0]
    t_start = time.perf_counter()

    camera = default_stereo_camera()
    sim = SimulatedPointer(camera, seed=21)
    spec = sim.tool.spec
    rng = np.random.default_rng(2026)
    patient = Patient(mesh=bone_mesh(max_edge_mm=4.0), seed=0)
    true_offset = sim.tip_offset_mm

    # 1. pivot calibrations about a divot near the patient
    divot = transform_points(patient.T_camera_model, patient.fiducials_model.mean(axis=0)[None])[0]
    pivots, pivot_times, failed_pivot_poses = [], [], 0
    for _ in range(n_pivots):
        t0 = time.perf_counter()
        measured = []
        for T in sim.pivot_poses(divot, PIVOT_POSES, rng):
            try:
                measured.append(measure_pointer(camera, *sim.render(T), spec).T_camera_pointer)
            except MeasurementError:
                failed_pivot_poses += 1
        res = pivot_calibration(np.asarray(measured))
        pivot_times.append(time.perf_counter() - t0)
        pivots.append(res)
    pivot_rows = [
        {
            "rms_mm": r.rms_mm,
            "n_poses": r.n_poses,
            "spread_deg": r.spread_deg,
            "tip_offset_error_mm": float(np.linalg.norm(r.tip_offset_mm - true_offset)),
            "tip_offset_sigma_mm": float(np.sqrt(np.trace(r.tip_offset_covariance))),
            "pivot_error_mm": float(np.linalg.norm(r.pivot_camera_mm - divot)),
        }
        for r in pivots
    ]

    # 2. touches on the exposed bone, each measured in FRAMES frames (kept: every calibration reuses them)
    points = transform_points(patient.T_camera_model, patient.surface_points_model(n_touches, rng))
    touches, digitise_times, measure_times, missed, corners = [], [], [], 0, []
    for p in points:
        sim.touch(p, rng)
        t0 = time.perf_counter()
        pairs = [sim.pair() for _ in range(FRAMES)]
        t1 = time.perf_counter()
        poses = []
        for left, right in pairs:
            try:
                poses.append(measure_pointer(camera, left, right, spec))
            except MeasurementError:
                missed += 1
        t2 = time.perf_counter()
        digitise_times.append(t2 - t0)
        measure_times.append(t2 - t1)
        if poses:
            touches.append((p, poses))
            corners += [q.n_corners for q in poses]
    truth = np.array([p for p, _ in touches])

    def fle(offset, cov=None, frames=FRAMES):
        est = [tips_of(poses, offset, cov, frames) for _, poses in touches]
        err = np.array([e[0] for e in est]) - truth
        m2 = [e @ np.linalg.solve(c, e) for e, (_, c) in zip(err, est, strict=True)]
        pred = float(np.sqrt(np.mean([np.trace(c) for _, c in est])))
        return {**split_errors(err, truth), "mean_mahalanobis2": float(np.mean(m2)), "predicted_rms_mm": pred}

    main_fle = fle(pivots[0].tip_offset_mm, pivots[0].tip_offset_covariance)
    per_pivot = [fle(r.tip_offset_mm, r.tip_offset_covariance) for r in pivots]
    # Over sessions: every calibration's touches pooled (a session's pivot error is common to its touches).
    pooled = {
        key: float(np.sqrt(np.mean([f[key] ** 2 for f in per_pivot])))
        for key in ("rms_3d_mm", "rms_lateral_mm", "rms_depth_mm", "predicted_rms_mm")
    }
    pooled["max_3d_mm"] = max(f["max_3d_mm"] for f in per_pivot)
    pooled["mean_mahalanobis2"] = float(np.mean([f["mean_mahalanobis2"] for f in per_pivot]))
    offset_err = np.array([r["tip_offset_error_mm"] for r in pivot_rows])
    offset_sigma = np.array([r["tip_offset_sigma_mm"] for r in pivot_rows])
    true_tip = fle(true_offset)
    single = fle(true_offset, frames=1)
    nominal = fle(sim.tool.tip_offset_mm)

    elapsed = time.perf_counter() - t_start
    load_after = os.getloadavg()[0]
    machine = common.machine_info(numpy=np.__version__, opencv=cv2.__version__)
    src = common.source_info("calib_core")
    dig = common.summary(digitise_times, ("n", "median", "max"), scale=1e3)
    mea = common.summary(measure_times, ("n", "median", "max"), scale=1e3)
    piv = common.summary(pivot_times, ("n", "median", "max"), scale=1e3)
    ok_fle = pooled["rms_3d_mm"] <= FLE_TARGET_MM
    ok_cov = 2.0 <= pooled["mean_mahalanobis2"] <= 4.5
    ok_time = dig["median_ms"] < 1000

    def fle_row(name, f):
        return [
            name,
            fmt(f["rms_3d_mm"]),
            fmt(f["rms_lateral_mm"]),
            fmt(f["rms_depth_mm"]),
            fmt(f["max_3d_mm"]),
            fmt(f["predicted_rms_mm"]),
            fmt(f["mean_mahalanobis2"], 2),
        ]

    fle_header = [
        "tip offset",
        "FLE 3-D RMS (mm)",
        "lateral (2-D)",
        "depth",
        "max",
        "predicted RMS",
        "mean Mahalanobis²",
    ]
    md = [
        "# Tracked pointer benchmark: pivot calibration and FLE from rendered stereo images",
        "",
        f"Generated by `python benchmarks/bench_pointer.py` on {common.utc_stamp()} in {elapsed:.0f} s.",
        "",
        f"- Machine: nproc = {machine['nproc']} ({machine['processor']}, {machine['platform']}), shared "
        f"(1-min load average {load_before:.1f} before the run, {load_after:.1f} after); CPython "
        f"{machine['python']}, numpy {np.__version__}, OpenCV {cv2.__version__}.",
        f"- Code: commit {src['git_commit']}, calib_core modified: {src['calib_core_modified']}, sha256 of "
        f"calib_core/**/*.py {src['calib_core_sha256']}.",
        f"- Pointer: ChArUco {spec.rows} × {spec.cols} squares of {spec.square_mm:g} mm, {spec.marker_mm:g} mm "
        f"{spec.dictionary} markers ({spec.n_corners} inner corners), tip {np.linalg.norm(true_offset):.1f} mm "
        f"from the board's centre (true offset {np.round(true_offset, 2).tolist()} mm, the drawing's "
        f"{sim.tool.tip_offset_mm.tolist()}). Camera: the simulator's rig (1280 × 960, f 1800 px, 200 mm "
        "baseline), blur 0.6 px, sensor noise σ 2 grey levels, fresh each frame.",
        f"- Touches: {len(touches)} points on the phantom's exposed distal femur at its default pose "
        f"({np.linalg.norm(truth, axis=1).min():.0f}–{np.linalg.norm(truth, axis=1).max():.0f} mm from the "
        f"camera), the board facing the camera tilted ≤ 30°, the shaft within ±35° of straight down "
        f"(or of the direction that keeps the board in view); {FRAMES} "
        f"frames each; {missed} of {FRAMES * len(points)} frames without a measurable board; corners used: "
        f"median {np.median(corners):.0f} of {spec.n_corners} (min {min(corners)}).",
        "",
        f"## 1. Pivot calibration ({PIVOT_POSES} poses, ±25° cone about a divot {np.linalg.norm(divot):.0f} mm away)",
        "",
        common.md_table(
            [
                "run",
                "pivot RMS (mm)",
                "rotation spread (°)",
                "tip offset error (mm)",
                "predicted σ (mm, 3-D)",
                "pivot point error (mm)",
            ],
            [
                [
                    i + 1,
                    fmt(r["rms_mm"]),
                    fmt(r["spread_deg"], 1),
                    fmt(r["tip_offset_error_mm"]),
                    fmt(r["tip_offset_sigma_mm"]),
                    fmt(r["pivot_error_mm"]),
                ]
                for i, r in enumerate(pivot_rows)
            ],
        ),
        "",
        f"{failed_pivot_poses} of {n_pivots * PIVOT_POSES} pivot poses without a measurable board. Tip offset "
        f"error over the runs: RMS {np.sqrt(np.mean(offset_err**2)):.3f} mm against a predicted "
        f"{np.sqrt(np.mean(offset_sigma**2)):.3f} mm (the residuals cannot see an error the poses share "
        "in the pointer's frame, such as a tilt bias common to similar views: it moves the tip offset "
        "and the pivot point together).",
        "",
        f"## 2. FLE: the digitised tip against the truth ({len(touches)} touches, {FRAMES} frames each)",
        "",
        common.md_table(
            fle_header,
            [
                fle_row(f"**all {n_pivots} pivot calibrations, pooled**", pooled),
                *[fle_row(f"pivot calibration {i + 1}", f) for i, f in enumerate(per_pivot)],
                fle_row("the true offset (front end alone)", true_tip),
                fle_row("the true offset, 1 frame", single),
                fle_row("the drawing's (no pivot calibration)", nominal),
            ],
        ),
        "",
        "Lateral: across the line of sight from the camera (2-D RMS); depth: along it. The error is "
        "mostly the board's tilt (depth) seen at the 120 mm lever of the tip; averaging frames shrinks "
        "it little (1 → 8 frames above), since a still board's corner errors come mostly from its pose "
        f"in the images, not from the sensor's noise: the digitised covariance counts frames as correlated "
        f"(ρ = {FRAME_CORRELATION}). Predicted RMS: √(trace) of the propagated covariance (the pose's and "
        "the pivot's), averaged over the touches; a calibrated covariance gives a mean Mahalanobis² of 3.",
        "",
        "## 3. Time",
        "",
        common.md_table(
            ["operation", "median (ms)", "max (ms)", "n"],
            [
                [
                    f"digitise: {FRAMES} frames rendered and measured",
                    fmt(dig["median_ms"], 0),
                    fmt(dig["max_ms"], 0),
                    dig["n"],
                ],
                [
                    f"digitise: the {FRAMES} frames' measurement alone",
                    fmt(mea["median_ms"], 0),
                    fmt(mea["max_ms"], 0),
                    mea["n"],
                ],
                [
                    f"pivot calibration: {PIVOT_POSES} poses rendered and measured",
                    fmt(piv["median_ms"], 0),
                    fmt(piv["max_ms"], 0),
                    piv["n"],
                ],
            ],
        ),
        "",
        "## Targets",
        "",
        common.md_table(
            ["target", "result"],
            [
                [
                    f"FLE ≤ {FLE_TARGET_MM} mm (3-D RMS, pooled over {n_pivots} pivot calibrations) at ~800 mm",
                    common.verdict(ok_fle),
                ],
                ["propagated covariance calibrated (mean Mahalanobis², pooled, in [2, 4.5])", common.verdict(ok_cov)],
                ["a digitise (8 frames) in < 1 s (median)", common.verdict(ok_time)],
            ],
        ),
        "",
    ]
    res = {
        "machine": machine,
        "code": src,
        "date": common.utc_stamp(),
        "elapsed_s": elapsed,
        "load_average": [load_before, load_after],
        "settings": {
            "board": spec.to_json(),
            "true_tip_offset_mm": true_offset,
            "frames": FRAMES,
            "pivot_poses": PIVOT_POSES,
            "touches": len(touches),
            "frame_correlation": FRAME_CORRELATION,
        },
        "pivots": pivot_rows,
        "fle": {
            "pooled": pooled,
            "first_pivot": main_fle,
            "per_pivot": per_pivot,
            "true_offset": true_tip,
            "true_offset_one_frame": single,
            "nominal_offset": nominal,
        },
        "detection": {
            "frames_missed": missed,
            "pivot_poses_missed": failed_pivot_poses,
            "corners_median": float(np.median(corners)),
        },
        "time": {"digitise": dig, "digitise_measure_only": mea, "pivot": piv},
        "targets": {"fle": ok_fle, "covariance": ok_cov, "time": ok_time},
    }
    text = "\n".join(md)
    print(text)
    common.write_results(common.results_dir(args.output, args.quick), "pointer", text, common.to_jsonable(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
