"""Benchmark of the live simulator's per-frame loop: visible check, render, track (one core).

The loop is ``_worker`` of ``app/tracking_worker.py``, reproduced here line for line: the
shipped robot with the simulator's truth (``SimulationConfig()``'s ``T_a``, ``T_b``),
``default_stereo_camera()``, ``LiveRenderer(..., seed=11)`` with default options,
``Tracker(camera, pattern, rows, cols)`` with default settings, the visibility check
``visible(robot, T[None], SimulationConfig(stereo=camera, image_margin_px=5.0))`` (a blank frame of
grey 40 when it fails) and ``cv2.setNumThreads(1)``. Per frame it times

- *visible*: ``robot.forward`` + ``visible`` (the worker's first two steps),
- *render*: ``LiveRenderer.render_pair(T)`` (or the blank pair),
- *track*: ``Tracker.process(StereoFrame(left, right, t))``,

in wall time (what the worker sees) and in this thread's CPU time (``time.thread_time``: the
loop's own cost, without the time the shared machine gave other processes), and scores each
valid pose against the true ``T`` (translation of the platform origin, mm; rotation angle, rad),
against the baseline's pose of the same frame, and — both trackers on the same frames — the
tracker's numerics alone.

Trajectory (built once, the same joints for every variant): the simulator's robot
(``app.hardware.SimulatedRobot``: home from ``sample_poses`` with ``TRACKABLE_VIEW``, straight
joint-space moves at 1.2 rad/s and 50 mm/s, stepped at 30 Hz) stands still at home, then moves to
targets drawn as the capture planner draws them (``sample_poses`` with ``TRACKABLE_VIEW`` and the
stereo rig, kept only when ``app.calibration.path_in_view`` says the straight path keeps the board
in view) and stands still ``HOLD_S`` at each, as during a capture.

Variants: ``baseline``, a frozen copy of ``calib_core`` taken with ``git archive`` from
``--baseline`` (by default ``137cc39``, the code before the simulator was made cheap) and imported under another name
(the package imports itself only relatively), and ``new``, the working tree. Both run in this
process, frame by frame in turn (the order rotating every frame), each with its own worker state,
so a slow spell of the shared machine hits both alike; ``--rounds`` repeats the trajectory with
fresh loops. A third line, ``new, worker reuses T``, is a proposed change to the worker loop
(``app/`` is not edited here): when the joints are those of the last frame, keep ``T`` and the
visibility instead of recomputing them. It changes nothing else (same ``T``, same images), so it
is derived from ``new``'s frames: the visible part becomes the comparison of the joints, timed.

Run (from the repository root, with the project's venv):

    .venv/bin/python benchmarks/bench_simulator.py [--quick] [--output DIR] [--baseline REV]

The full run (≈ 3 min) writes ``benchmarks/results/simulator.md`` and ``simulator.json``;
``--quick`` (≈ 1 min) writes nothing unless ``--output`` is given. One core: the script re-executes
itself under ``taskset -c 0`` (``--core N``; ``--no-pin`` turns it off) with one BLAS/OpenMP thread.
"""

from __future__ import annotations

import os
import sys

from vision.pinning import pin_to_one_core  # the standard library only: numpy is not loaded yet

PIN_ENV = "BENCH_SIMULATOR_PINNED"


if __name__ == "__main__":
    pin_to_one_core(sys.argv, env_var=PIN_ENV)

import argparse  # noqa: E402
import datetime as dt  # noqa: E402
import importlib  # noqa: E402
import importlib.util  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path[:0] = [str(HERE)]
from common import git, machine_info, source_info, write_results  # noqa: E402

RESULTS_DIR = HERE / "results"
RATE_HZ = 30.0  # app.runtime.TRACK_HZ: the worker's frame rate, and the simulator's step
HOLD_S = 1.0  # standing still at each target (a capture)
HOME_HOLD_S = 2.0  # standing still at home before the first move
WRONG_MM = 1.0  # a valid pose farther than this from the truth is counted as wrong
TARGET_MS = 8.0  # the goal: median visible + render + track per frame
BASELINE = "137cc39"  # main before the simulator was made cheap (issue 9)
SIZES = {"full": {"targets": 12, "rounds": 2}, "quick": {"targets": 3, "rounds": 1}}
REUSE = "new, worker reuses T"  # the proposed worker change (see with_reuse)
PARTS = ("visible", "render", "track", "total")
SAME_IMAGES_FRAMES = 300  # frames of the trajectory on which both trackers see the same images


# ------------------------------------------------------------------------------ trajectory
def build_trajectory(n_targets: int, seed: int = 5) -> dict:
    """Joints per frame at 30 Hz: ``q_serial`` (F, n), ``q_parallel`` (F, 3), ``moving`` (F,) bool.

    Home as the service starts (``SimulatedRobot``), then ``n_targets`` planner-like targets.
    """
    from app.hardware import SimulatedRobot
    from calib_core.formats import default_robot
    from calib_core.simulate import SimulationConfig
    from calib_core.vision.camera import default_stereo_camera
    from calib_core.workspace import TRACKABLE_VIEW, path_in_view, sample_poses

    robot = default_robot()
    truth = SimulationConfig()
    sim = SimulatedRobot(robot, truth.T_a, truth.T_b)
    view = TRACKABLE_VIEW.seen_by(default_stereo_camera())
    rng = np.random.default_rng(seed)
    qs, ps, moving = [], [], []

    def record(n: int, is_moving: bool) -> None:
        for _ in range(n):
            if is_moving:
                sim.step(1.0 / RATE_HZ)
            q, p = sim.joints()
            qs.append(q)
            ps.append(p)
            moving.append(is_moving)

    record(round(HOME_HOLD_S * RATE_HZ), False)
    for _ in range(n_targets):
        cq, cp = sample_poses(robot, 200, view=view, T_a=truth.T_a, T_b=truth.T_b, rng=rng)
        keep = np.flatnonzero(path_in_view(robot, sim.joints(), cq, cp, view=view, T_a=truth.T_a, T_b=truth.T_b))
        if keep.size == 0:
            raise RuntimeError("no target reachable with the board in view")
        sim.command(cq[keep[0]], cp[keep[0]])
        while sim.moving:
            record(1, True)
        record(round(HOLD_S * RATE_HZ), False)
    return {"q_serial": np.array(qs), "q_parallel": np.array(ps), "moving": np.array(moving)}


# --------------------------------------------------------------------------------- worker
def import_frozen(root: Path, name: str = "calib_core_baseline"):
    """The package ``root/calib_core`` imported as ``name`` (it imports itself relatively only)."""
    init = root / "calib_core" / "__init__.py"
    spec = importlib.util.spec_from_file_location(name, init, submodule_search_locations=[str(init.parent)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


class WorkerLoop:
    """``app/tracking_worker.py::_worker``'s set-up and per-frame work, on one ``calib_core`` package."""

    def __init__(self, package: str):
        mod = lambda name: importlib.import_module(f"{package}.{name}")  # noqa: E731
        self.package = sys.modules[package]
        self.se3 = mod("se3")
        SimulationConfig = mod("simulate").SimulationConfig
        self.StereoFrame = mod("vision.tracking").StereoFrame
        truth = SimulationConfig()
        # ---- as _worker sets up (the baseline has its view limits in simulate, today's in workspace)
        formats = mod("formats")
        describe = getattr(formats, "default_robot_description", None) or mod("robot").default_robot_description
        self.robot = robot = formats.parse_robot(describe())
        self.T_a, self.T_b = np.asarray(truth.T_a), np.asarray(truth.T_b)
        camera = mod("vision.camera").default_stereo_camera()
        square = float(np.linalg.norm(robot.pattern[1] - robot.pattern[0]))
        self.renderer = mod("vision.render").LiveRenderer(
            camera, robot.pattern_rows, robot.pattern_cols, square, seed=11
        )
        self.tracker = mod("vision.tracking").Tracker(camera, robot.pattern, robot.pattern_rows, robot.pattern_cols)
        try:
            workspace = mod("workspace")
        except ModuleNotFoundError:  # the baseline
            self.visible, self.view = mod("simulate").visible, SimulationConfig(stereo=camera, image_margin_px=5.0)
        else:
            self.visible, self.view = workspace.visible, workspace.IN_IMAGES.seen_by(camera)
        w, h = camera.image_size
        self.blank = np.full((h, w), 40, np.uint8)
        self.n_serial = robot.serial.dof
        # The pixel-ray grids (≈ 0.5 s once per camera) are the worker's start-up, not its frames.
        for side in ("left", "right"):
            mod("vision.render").normalized_grid(camera, side)
        self.last_q: np.ndarray | None = None

    def frame(self, q: np.ndarray) -> dict:
        """One frame at joints ``q`` (serial, then parallel): times (wall and CPU, s), path, error."""
        t0, c0 = time.perf_counter(), time.thread_time()
        qs, qp = q[: self.n_serial], q[self.n_serial :]
        T = self.robot.forward(qs, qp, self.T_a, self.T_b)
        vis = bool(self.visible(self.robot, T[None], self.view)[0])
        t1, c1 = time.perf_counter(), time.thread_time()
        if vis:
            left, right = self.renderer.render_pair(T)
        else:
            left, right = self.blank, self.blank
        t2, c2 = time.perf_counter(), time.thread_time()
        tp = self.tracker.process(self.StereoFrame(left, right, t2))
        t3, c3 = time.perf_counter(), time.thread_time()
        # The proposed worker change: skip forward + visible when the joints are those of the last
        # frame. Only its test is timed here; what it saves is this frame's visible time.
        t4 = time.perf_counter()
        still = self.last_q is not None and np.array_equal(q, self.last_q)
        reuse_s = time.perf_counter() - t4
        self.last_q = q
        rec = {
            "visible_s": t1 - t0,
            "render_s": t2 - t1,
            "track_s": t3 - t2,
            "visible_cpu_s": c1 - c0,  # CPU time of this thread: what the part costs, less the
            "render_cpu_s": c2 - c1,  # time the shared machine ran other processes on this core
            "track_cpu_s": c3 - c2,
            "unchanged_joints": still,
            "reuse_check_s": reuse_s,
            "shown": vis,
            "valid": bool(tp.valid),
            "method": tp.method if tp.valid else tp.status,
        }
        if tp.valid:
            T_est = np.asarray(tp.T_camera_platform)
            rec["T_est"] = T_est.tolist()  # for the frame-by-frame comparison with the baseline
            rec["trans_mm"] = float(np.linalg.norm(T_est[:3, 3] - T[:3, 3]))
            rec["rot_rad"] = float(self.se3.rotation_angle(T_est[:3, :3] @ T[:3, :3].T))
        return rec


def same_images_check(traj: dict, packages: dict[str, str], n_frames: int) -> dict:
    """Both trackers on the same frames (rendered by the first package's LiveRenderer): the
    largest difference of their poses (mm, rad), which isolates the tracker's numerics from the
    renderer's."""
    import cv2

    cv2.setNumThreads(1)
    names = list(packages)
    loops = {name: WorkerLoop(pkg) for name, pkg in packages.items()}
    render = loops[names[0]]
    q_all = np.concatenate([traj["q_serial"], traj["q_parallel"]], axis=1)[:n_frames]
    trans, rot, valid_differs = [], [], 0
    for q in q_all:
        T = render.robot.forward(q[: render.n_serial], q[render.n_serial :], render.T_a, render.T_b)
        if not render.visible(render.robot, T[None], render.view)[0]:
            continue
        left, right = render.renderer.render_pair(T)
        poses = [loops[n].tracker.process(loops[n].StereoFrame(left, right, 0.0)) for n in names]
        if poses[0].valid != poses[1].valid:
            valid_differs += 1
        elif poses[0].valid:
            Ta, Tb = (np.asarray(p.T_camera_platform) for p in poses)
            trans.append(float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])))
            rot.append(float(render.se3.rotation_angle(Ta[:3, :3] @ Tb[:3, :3].T)))
    return {
        "frames": len(trans),
        "valid_differs": valid_differs,
        "trans_max_mm": max(trans, default=float("nan")),
        "rot_max_rad": max(rot, default=float("nan")),
    }


def pose_differences(runs: list[list[dict]], base: list[list[dict]]) -> dict:
    """Frame by frame, how far this variant's valid poses are from the baseline's (mm, rad)."""
    trans, rot = [], []
    for r, b in zip(runs[0], base[0], strict=True):
        if "T_est" in r and "T_est" in b:
            Ta, Tb = np.asarray(r["T_est"]), np.asarray(b["T_est"])
            trans.append(float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])))
            R = Ta[:3, :3] @ Tb[:3, :3].T  # the angle from sin and cos: arccos alone loses ~1e-8 rad near 0
            sin = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
            rot.append(float(np.arctan2(sin, (np.trace(R) - 1) / 2)))
    t, w = np.asarray(trans), np.asarray(rot)
    return {
        "trans_median_mm": float(np.median(t)) if t.size else float("nan"),
        "trans_max_mm": float(t.max()) if t.size else float("nan"),
        "rot_median_rad": float(np.median(w)) if w.size else float("nan"),
        "rot_max_rad": float(w.max()) if w.size else float("nan"),
    }


def run_rounds(traj: dict, packages: dict[str, str], rounds: int) -> dict[str, list[list[dict]]]:
    """Every variant's loop over the trajectory, frame by frame in turn (the order rotating each
    frame), so a slow spell of the shared machine hits them all alike; fresh loops each round."""
    import cv2

    cv2.setNumThreads(1)  # as the worker
    runs: dict[str, list[list[dict]]] = {name: [] for name in packages}
    q_all = np.concatenate([traj["q_serial"], traj["q_parallel"]], axis=1)
    names = list(packages)
    for k in range(rounds):
        loops = {name: WorkerLoop(pkg) for name, pkg in packages.items()}
        recs: dict[str, list[dict]] = {name: [] for name in names}
        t0 = time.perf_counter()
        for i, q in enumerate(q_all):
            for j in range(len(names)):
                name = names[(i + j) % len(names)]
                recs[name].append(loops[name].frame(q.copy()))
        for name in names:
            runs[name].append(recs[name])
            c = [r["visible_cpu_s"] + r["render_cpu_s"] + r["track_cpu_s"] for r in recs[name]]
            w = [r["visible_s"] + r["render_s"] + r["track_s"] for r in recs[name]]
            print(
                f"round {k + 1}/{rounds} {name:10s} median {1e3 * np.median(w):6.2f} ms wall, "
                f"{1e3 * np.median(c):6.2f} ms CPU",
                flush=True,
            )
        print(f"round {k + 1}: {time.perf_counter() - t0:.0f} s", flush=True)
    return runs


# ----------------------------------------------------------------------------- statistics
def ms(values) -> dict:
    a = 1e3 * np.asarray(values, float)
    if a.size == 0:
        return {"n": 0, "median_ms": float("nan"), "p90_ms": float("nan"), "p99_ms": float("nan")}
    return {
        "n": int(a.size),
        "median_ms": float(np.median(a)),
        "p90_ms": float(np.quantile(a, 0.9)),
        "p99_ms": float(np.quantile(a, 0.99)),
        "mean_ms": float(a.mean()),
    }


def rms(values) -> float:
    a = np.asarray(values, float)
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def with_reuse(records: list[dict]) -> list[dict]:
    """The records as the worker would time them if it kept ``T`` and the visibility while the
    joints stay the same: on such frames the visible part is only the comparison of the joints
    (render and track are unchanged: same ``T``, same images)."""
    out = []
    for r in records:
        r = dict(r)
        if r["unchanged_joints"]:
            r["visible_s"] = r["visible_cpu_s"] = r["reuse_check_s"]
        else:
            r["visible_s"] += r["reuse_check_s"]
            r["visible_cpu_s"] += r["reuse_check_s"]
        out.append(r)
    return out


def paired_speedup(runs: list[list[dict]], base: list[list[dict]], clock: str) -> float:
    """Median over frames of baseline total / this total, frame by frame (the same frame was
    timed back to back, so a slow spell of the machine mostly cancels)."""
    key = [f"{p}{clock}_s" for p in PARTS[:-1]]
    ratios = [
        sum(b[k] for k in key) / max(sum(r[k] for k in key), 1e-9)
        for run, brun in zip(runs, base, strict=True)
        for r, b in zip(run, brun, strict=True)
    ]
    return float(np.median(ratios))


def summarize(runs: list[list[dict]], moving: np.ndarray, base: list[list[dict]]) -> dict:
    """Times over every round's frames (all, moving, still); paths and accuracy of the first round."""
    allrec = [(r, m) for run in runs for r, m in zip(run, moving, strict=True)]

    def times(select, clock: str = "") -> dict:
        recs = [r for r, m in allrec if select(m)]
        out = {p: ms([r[f"{p}{clock}_s"] for r in recs]) for p in PARTS[:-1]}
        out["total"] = ms([sum(r[f"{p}{clock}_s"] for p in PARTS[:-1]) for r in recs])
        return out

    first = runs[0]
    valid = [r for r in first if r["valid"]]
    paths: dict[str, int] = {}
    for r in first:
        paths[r["method"]] = paths.get(r["method"], 0) + 1
    trans, rot = [r["trans_mm"] for r in valid], [r["rot_rad"] for r in valid]
    return {
        "times": times(lambda m: True),
        "times_moving": times(lambda m: m),
        "times_still": times(lambda m: not m),
        "cpu": times(lambda m: True, "_cpu"),
        "cpu_moving": times(lambda m: m, "_cpu"),
        "cpu_still": times(lambda m: not m, "_cpu"),
        "pose_difference_to_baseline": pose_differences(runs, base),
        "paired_speedup_cpu": paired_speedup(runs, base, "_cpu"),
        "paired_speedup_wall": paired_speedup(runs, base, ""),
        "paths": paths,
        "frames": len(first),
        "shown": sum(r["shown"] for r in first),
        "valid": len(valid),
        "lost_while_shown": sum(r["shown"] and not r["valid"] for r in first),
        "wrong": sum(t > WRONG_MM for t in trans),
        "accuracy": {
            "trans_rms_mm": rms(trans),
            "trans_max_mm": float(np.max(trans)) if trans else float("nan"),
            "rot_rms_rad": rms(rot),
            "rot_max_rad": float(np.max(rot)) if rot else float("nan"),
        },
        # Same images in every round (fixed seeds): the rounds must agree pose for pose.
        "rounds_agree": all([r.get("trans_mm") for r in run] == [r.get("trans_mm") for r in first] for run in runs[1:]),
    }


# ------------------------------------------------------------------------------- report
def fmt(x: float, digits: int = 2) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def report(res: dict) -> str:
    sums = res["variants"]
    base = sums["baseline"]
    t = res["trajectory"]
    same = res["same_images"]

    def part_rows(key: str) -> list[list[str]]:
        rows = []
        for name, s in sums.items():
            for p in PARTS:
                st, b = s[key][p], base[key][p]
                ratio = b["median_ms"] / st["median_ms"] if st["median_ms"] > 0 else float("nan")
                rows.append([name, p, fmt(st["median_ms"]), fmt(st["p90_ms"]), fmt(st["p99_ms"]), fmt(ratio) + "×"])
        return rows

    def split_rows(key: str) -> list[list[str]]:
        return [
            [
                name,
                fmt(s[f"{key}_moving"]["total"]["median_ms"]),
                fmt(s[f"{key}_moving"]["total"]["p90_ms"]),
                fmt(s[f"{key}_still"]["total"]["median_ms"]),
                fmt(s[f"{key}_still"]["total"]["p90_ms"]),
                fmt(s["paired_speedup_cpu" if key == "cpu" else "paired_speedup_wall"]) + "×",
            ]
            for name, s in sums.items()
        ]

    acc = [
        [
            name,
            str(s["valid"]),
            str(s["lost_while_shown"]),
            str(s["wrong"]),
            fmt(s["accuracy"]["trans_rms_mm"], 4),
            fmt(s["accuracy"]["trans_max_mm"], 4),
            f"{s['accuracy']['rot_rms_rad']:.2e}",
            f"{s['accuracy']['rot_max_rad']:.2e}",
            f"{fmt(s['pose_difference_to_baseline']['trans_median_mm'], 4)} / "
            f"{fmt(s['pose_difference_to_baseline']['trans_max_mm'], 4)}",
            f"{s['pose_difference_to_baseline']['rot_median_rad']:.1e} / "
            f"{s['pose_difference_to_baseline']['rot_max_rad']:.1e}",
            ", ".join(f"{k} {v}" for k, v in sorted(s["paths"].items(), key=lambda kv: -kv[1])),
        ]
        for name, s in sums.items()
    ]
    head = ["variant", "part", "median", "p90", "p99", "speed-up (median)"]
    split_head = ["variant", "moving: median", "p90", "standing still: median", "p90", "paired speed-up"]
    clocks = (("CPU", "cpu"), ("wall", "times"))
    verdicts = {clock: {n: sums[n][key]["total"]["median_ms"] for n in sums} for clock, key in clocks}
    goal = "; ".join(
        f"{clock}: " + ", ".join(f"{n} {fmt(v)} ms{' ✓' if v <= TARGET_MS else ''}" for n, v in vals.items())
        for clock, vals in verdicts.items()
    )
    return "\n".join(
        [
            "# Live simulator: the tracking worker's per-frame loop",
            "",
            f"{res['date']}, `{res['source']['git_commit']}` (calib_core modified: "
            f"{res['source']['calib_core_modified']}) against baseline `{res['baseline']}`; "
            f"{res['machine']['pinned']}, {res['machine']['processor']}, Python {res['machine']['python']}, "
            f"OpenCV {res['machine']['opencv']}, numpy {res['machine']['numpy']}; load average "
            f"{res['machine']['load_average']} on {res['machine']['cpu_count']} cores. {res['rounds']} round(s) per "
            "variant, order alternating. Produced by `benchmarks/bench_simulator.py`"
            + (" --quick" if res["quick"] else "")
            + ".",
            "",
            f"Trajectory: {t['frames']} frames at {RATE_HZ:.0f} Hz ({t['moving']} moving, {t['still']} standing "
            f"still; {t['targets']} targets, {HOLD_S:.0f} s at each); the board shown in "
            f"{base['shown']} frames (a blank pair otherwise).",
            "",
            f"**Goal: median visible + render + track ≤ {TARGET_MS:.0f} ms.** {goal}.",
            "",
            "Wall time is what the worker sees; on a shared, busy machine it includes the time other processes",
            "ran on this core. CPU time (``time.thread_time``) is the loop's own cost: on an idle core the two agree.",
            "",
            "## CPU time per frame (ms, all frames of all rounds)",
            "",
            md_table(head, part_rows("cpu")),
            "",
            "## Wall time per frame (ms)",
            "",
            md_table(head, part_rows("times")),
            "",
            "## Total, moving and standing still (ms)",
            "",
            "Paired speed-up: the median over frames of the baseline's total / this total for the same frame.",
            "",
            "CPU time:",
            "",
            md_table(split_head, split_rows("cpu")),
            "",
            "Wall time:",
            "",
            md_table(split_head, split_rows("times")),
            "",
            "## Tracking (first round; the rounds agree pose for pose: "
            + ", ".join(f"{n} {'yes' if s['rounds_agree'] else 'NO'}" for n, s in sums.items())
            + ")",
            "",
            f"Error of each valid pose against the true pose; wrong = farther than {WRONG_MM:.0f} mm. "
            "Δ baseline: how far each valid pose is from the baseline's pose of the same frame "
            "(median / max); the two renderers' frames differ by at most a grey level or so.",
            "",
            md_table(
                [
                    "variant",
                    "valid",
                    "lost (board shown)",
                    "wrong",
                    "trans RMS mm",
                    "trans max mm",
                    "rot RMS rad",
                    "rot max rad",
                    "Δ baseline mm",
                    "Δ baseline rad",
                    "paths",
                ],
                acc,
            ),
            "",
            f"Both trackers on the same frames (the baseline renderer's, first {same['frames']} tracked frames): "
            f"poses differ by at most {fmt(same['trans_max_mm'], 6)} mm and {same['rot_max_rad']:.1e} rad; "
            f"validity differs in {same['valid_differs']} frames.",
            "",
        ]
    )


# --------------------------------------------------------------------------------- main
def frozen_calib_core(rev: str, into: Path) -> Path:
    """``calib_core`` as of ``rev`` (``git archive``) extracted under ``into``; returns ``into``."""
    into.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(["git", "archive", rev, "calib_core"], cwd=ROOT, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--quick", action="store_true", help="a short run (writes nothing unless --output)")
    ap.add_argument("--output", type=Path, default=None, help="results folder (default benchmarks/results)")
    ap.add_argument("--baseline", default=BASELINE, help=f"git revision of the baseline (default {BASELINE})")
    ap.add_argument("--rounds", type=int, default=None)
    ap.add_argument("--core", default="0")
    ap.add_argument("--no-pin", action="store_true")
    args = ap.parse_args(argv)

    size = SIZES["quick" if args.quick else "full"]
    rounds = args.rounds or size["rounds"]
    out_dir = args.output if args.output is not None else (None if args.quick else RESULTS_DIR)
    baseline = args.baseline
    baseline = git("rev-parse", "--short", baseline) or baseline
    print(f"baseline {baseline}; building the trajectory …", flush=True)
    traj = build_trajectory(size["targets"])
    moving = traj["moving"]
    print(f"{len(moving)} frames ({int(moving.sum())} moving)", flush=True)

    with tempfile.TemporaryDirectory(prefix="bench_simulator_") as tmp:
        import_frozen(frozen_calib_core(baseline, Path(tmp)))
        import calib_core

        if Path(calib_core.__file__).resolve().parent != (ROOT / "calib_core").resolve():
            raise RuntimeError(f"calib_core is imported from {calib_core.__file__}, not from this tree")
        packages = {"baseline": "calib_core_baseline", "new": "calib_core"}
        runs = run_rounds(traj, packages, rounds)
        same_images = same_images_check(traj, packages, SAME_IMAGES_FRAMES)
    runs[REUSE] = [with_reuse(run) for run in runs["new"]]
    import cv2

    sums = {name: summarize(r, moving, runs["baseline"]) for name, r in runs.items()}
    res = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "quick": args.quick,
        "rounds": rounds,
        "baseline": baseline,
        "machine": machine_info()
        | {
            "pinned": os.environ.get(PIN_ENV, "not pinned"),
            "opencv": cv2.__version__,
            "numpy": np.__version__,
            "load_average": " / ".join(f"{v:.1f}" for v in os.getloadavg()),
        },
        "source": source_info("calib_core"),
        "trajectory": {
            "frames": len(moving),
            "moving": int(moving.sum()),
            "still": int((~moving).sum()),
            "targets": size["targets"],
            "hold_s": HOLD_S,
            "rate_hz": RATE_HZ,
        },
        "variants": sums,
        "same_images": same_images,
    }
    md = report(res)
    print(md)
    write_results(out_dir, "simulator", md, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
