"""Benchmark of the stereo vision front end: tracking speed, 3D accuracy against plain OpenCV, rigid CPD.

Board: 6 × 9 inner corners (7 × 10 squares), 10 mm squares; camera: ``default_stereo_camera()``
(1280 × 960, f = 1800 px, 200 mm baseline); images from ``calib_core.vision.render`` (default
options: 0.6 px optical blur, 2 grey levels of noise).

1. Tracking speed on one core. All frames are rendered first (``SyntheticSource``), then only the
   tracker's work is timed: (a) the steady-state ``predicted`` path, (b) the ``window`` path
   (``detect_board(roi=…)`` on both images + ``measure_detections``, on consecutive frames, and
   the tracker's own window frames), (c) a full-frame search with ``classic``, (d) with ``sb``,
   the ``sb``/``classic`` detection ratio, the path mix of a smooth trajectory, and a check of what
   the tracker returns when the board jumps between two frames.
2. 3D corner and pose error of ``measure_pair`` (classic, sb) against a plain OpenCV pipeline
   (``findChessboardCornersSB`` on both images, ``undistortPoints``, ``triangulatePoints``, no
   ``correctMatches``; its corners are put into the truth's order by nearest truth corner, in each
   image, before triangulation), on rendered pairs at random visible poses.
3. Rigid CPD: ``calib_core.registration.rigid_cpd`` against pycpd and probreg on the chessboard
   points (ordered, shuffled, shuffled + 10 % outliers), same initial guess for all.

Run (from the repository root, with the project's venv):

    .venv/bin/python benchmarks/bench_vision.py [--quick] [--output DIR]

The full run (≈ 2 min) writes ``benchmarks/results/vision.md`` and ``vision.json``; ``--quick``
(a smoke check, ≈ 30 s) writes nothing unless ``--output`` is given.

Part 3 needs pycpd and probreg, which live in a benchmark-only venv (not project dependencies):

    .venv/bin/python -m venv benchmarks/.venv-cpd
    benchmarks/.venv-cpd/bin/pip install numpy scipy opencv-python-headless pycpd probreg
    benchmarks/.venv-cpd/bin/pip install -e .
    apt-get install libusb-1.0-0   # probreg imports open3d, whose library links libusb-1.0.so.0

The main script runs parts 1–2 itself and part 3 in that venv, as

    benchmarks/.venv-cpd/bin/python benchmarks/bench_vision.py --cpd-worker OUT.json --trials 50

(``--cpd-python PATH`` picks another interpreter; run from an interpreter that has pycpd, the whole
script runs in-process). Without the venv, part 3 reports ours only.

One core: the script re-executes itself under ``taskset -c 0`` (``--core N`` picks another core;
``os.sched_setaffinity`` when taskset is missing) with ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS``,
``MKL_NUM_THREADS`` = 1 set before numpy is imported, and calls ``cv2.setNumThreads(1)``; the
part-3 worker inherits all of it. ``--no-pin`` turns this off. The machine is shared and noisy:
every figure is a median, and compared methods are timed interleaved in the same run.

The parts live in ``benchmarks/vision/``: ``tracking.py`` (part 1), ``accuracy.py`` (2), ``cpd.py``
(3, and the worker's launch), ``targets.py`` (the issue's targets), ``report.py`` (``vision.md``),
``scene.py`` (the board, poses and errors they share) and ``pinning.py`` (one core, the machine
record); this script runs them and writes the results.
"""

from __future__ import annotations

import sys

from vision.pinning import pin_to_one_core  # the standard library only: numpy is not loaded yet

if __name__ == "__main__":
    pin_to_one_core(sys.argv)

import argparse
import json
import os
import time
from pathlib import Path

import cv2

import calib_core
from calib_core.vision import default_stereo_camera

import common  # benchmarks/common.py (this script's folder is on sys.path)
from vision.accuracy import accuracy_benchmark
from vision.cpd import CPD_PYTHON, cpd_benchmark, run_cpd_part
from vision.pinning import machine_info
from vision.report import render_markdown
from vision.targets import targets
from vision.tracking import tracking_benchmark

SIZES = {
    "full": {
        "traj_frames": 240,  # 4 s at 60 fps, moderate speed
        "fast_frames": 120,  # 2 s at 60 fps, twice the speed
        "passes": 3,  # timed passes over the moderate trajectory
        "n_window": 40,
        "n_full": 40,
        "n_sb": 8,
        "jump_bases": 4,
        "n_pairs": 40,
        "cpd_trials": 50,
    },
    "quick": {
        "traj_frames": 60,
        "fast_frames": 30,
        "passes": 1,
        "n_window": 8,
        "n_full": 8,
        "n_sb": 2,
        "jump_bases": 1,
        "n_pairs": 6,
        "cpd_trials": 10,
    },
}


def source_info() -> dict:
    """Which calib_core was measured: the imported package's folder (wherever it comes from: the
    CPD venv installs the project too), the git state of its checkout and a hash of its sources."""
    pkg = Path(calib_core.__file__).resolve().parent
    return {"calib_core_path": str(pkg), **common.source_info("calib_core", root=pkg.parent)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (smoke check); writes nothing without --output")
    ap.add_argument("--output", type=Path, help=f"directory for vision.md / vision.json (default {common.RESULTS_DIR})")
    ap.add_argument("--core", default="0", help="the core to pin to (taskset -c CORE)")
    ap.add_argument("--no-pin", action="store_true", help="do not pin to one core")
    ap.add_argument("--cpd-python", type=Path, default=CPD_PYTHON, help="interpreter with pycpd and probreg (part 3)")
    ap.add_argument("--cpd-worker", type=Path, help=argparse.SUPPRESS)  # internal: run part 3 only, write JSON
    ap.add_argument("--trials", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    if args.cpd_worker:
        res = cpd_benchmark(args.trials or SIZES["full"]["cpd_trials"], log)
        args.cpd_worker.write_text(json.dumps(common.to_jsonable(res)))
        return 0

    sizes = SIZES["quick" if args.quick else "full"]
    t_start = time.perf_counter()
    res: dict = {
        "date": common.utc_stamp(),
        "config": {"quick": args.quick, "sizes": sizes},
        "machine": machine_info(),
        "source": source_info(),
    }
    camera = default_stereo_camera()
    res["tracking"] = tracking_benchmark(camera, sizes, log)
    res["accuracy"] = accuracy_benchmark(camera, sizes["n_pairs"], log)
    res["cpd"] = run_cpd_part(args.trials or sizes["cpd_trials"], args.cpd_python, log, script=Path(__file__).resolve())
    res["targets"] = targets(res)
    res["runtime_s"] = time.perf_counter() - t_start
    res["loadavg_end"] = list(os.getloadavg())
    checkout = Path(res["source"]["calib_core_path"]).parent
    res["calib_core_sha256_end"] = common.source_digest("calib_core", root=checkout)  # did it change meanwhile?
    md = render_markdown(res)
    print(md)
    # indent=1: as vision.json has always been written (a diff against the committed results stays readable)
    out_dir = common.results_dir(args.output, args.quick)
    common.write_results(out_dir, "vision", md, common.to_jsonable(res), indent=1, log=log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
