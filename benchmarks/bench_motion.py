"""Benchmark of the motion cores: the forbidden-region velocity filter per tick, and the IK.

1. CPU per constraint solve (``VelocityFilter.filter``: bounding-sphere bounds, exact distances
   within the dampers' reach, the near ones' normals and dampers, the speed box and cuts, one
   quadprog QP, the exact step check) with 1, 10 and 100 regions (a mix of spheres, oriented boxes,
   capsules and 80-triangle meshes, centres 20–150 mm around the origin, the tool 15–40 mm from one
   of them, outside every margin), median and p99, against the
   baseline measured in the same run on the same positions: the plain signed-distance queries
   (``region.distance(p)`` for every region, what the supervisor's clearance costs today).
2. IK: ``solve_ik`` on targets made by forward kinematics (nominal and identified-like arms), and
   ``place_triglide`` on a 30 mm path (one placement) and a 120 mm one (split), median.

    python benchmarks/bench_motion.py [--quick] [--output DIR]

The full run writes ``benchmarks/results/motion.md`` and ``motion.json``; ``--quick`` writes nothing
unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # `app` is not part of the installed distribution's mapping

from app.motion.constraints import ConstraintConfig, VelocityFilter
from app.supervisor.regions import Box, Capsule, Sphere, icosphere
from calib_core import se3
from calib_core.formats import default_robot
from calib_core.inverse_kinematics import place_triglide, solve_ik
from calib_core.simulate import TABLE1_IDENTIFIED_XI_A, TABLE1_IDENTIFIED_XI_B, perturbed_arm

CFG = ConstraintConfig()  # d_safe 10 mm, η 5 /s, 50 mm/s: dampers reach 20 mm
DT = 0.002  # a 500 Hz control tick
REACH = CFG.d_safe_mm + CFG.max_speed_mm_s / CFG.eta_per_s  # beyond it no damper can bind


def make_regions(n: int, rng: np.random.Generator) -> list:
    """``n`` regions cycling sphere, box, capsule, mesh; centres 20–150 mm from the origin (the
    tool's neighbourhood), sizes 5–15 mm."""
    out = []
    for i in range(n):
        c = rng.normal(size=3)
        c *= rng.uniform(20, 150) / np.linalg.norm(c)
        size = rng.uniform(5, 15)
        kind = i % 4
        if kind == 0:
            out.append(Sphere(c, size, f"s{i}"))
        elif kind == 1:
            out.append(Box(c, rng.uniform(3, size, 3), se3.exp_so3(rng.normal(size=3)), f"b{i}"))
        elif kind == 2:
            out.append(Capsule(c, c + rng.normal(size=3) * size, size / 2, f"c{i}"))
        else:
            out.append(icosphere(c, size, 1, f"m{i}"))
    return out


def tool_positions(regions: list, m: int, rng: np.random.Generator) -> np.ndarray:
    """``m`` tool positions outside every margin, biased near the regions (so dampers bind)."""
    pts = []
    while len(pts) < m:
        r = regions[int(rng.integers(len(regions)))]
        centre = getattr(r, "centre", None)
        centre = r.a if centre is None and hasattr(r, "a") else centre
        centre = r.vertices.mean(axis=0) if centre is None else centre
        d = rng.normal(size=3)
        p = centre + d / np.linalg.norm(d) * rng.uniform(15, 40)
        if min(x.distance(p) for x in regions) >= CFG.d_safe_mm:
            pts.append(p)
    return np.array(pts)


def section_filter(counts: list[int], m: int, rng: np.random.Generator) -> list[dict]:
    rows = []
    for n in counts:
        regions = make_regions(n, rng)
        f = VelocityFilter(regions, CFG)
        P = tool_positions(regions, m, rng)
        V = rng.normal(size=(m, 3)) * 40.0
        base, full, near, bound = [], [], [], 0
        with common.gc_paused():
            for p, v in zip(P, V, strict=True):
                t0 = time.perf_counter()
                for r in regions:
                    r.distance(p)
                t1 = time.perf_counter()
                out = f.filter(p, v, DT)
                t2 = time.perf_counter()
                base.append(t1 - t0)
                full.append(t2 - t1)
                near.append(
                    sum(1 for r in regions if r.distance(p) < CFG.d_safe_mm + CFG.max_speed_mm_s / CFG.eta_per_s)
                )
                bound += bool(out.active)
        b = common.summary(base, ("n", "median", "p99"), unit="us", scale=1e6)
        s = common.summary(full, ("median", "p99"), unit="us", scale=1e6)
        rows.append(
            {
                "regions": n,
                "calls": m,
                "baseline_distance_queries": b,
                "filter": s,
                "ratio_median": s["median_us"] / b["median_us"],
                "near_regions_median": float(np.median(near)),
                "near_regions_max": int(np.max(near)),
                "calls_with_a_binding_damper": bound / m,
            }
        )
    return rows


def identified_like(arm):
    """The tests' identified-like arm: axes tilted 0.6°, joint points and the flange 1 mm off."""
    return perturbed_arm(arm, np.random.default_rng(7), joint_offset_deg=0.0, link_mm=1.0, axis_tilt_deg=0.6)


def section_ik(m: int, rng: np.random.Generator) -> dict:
    robot = default_robot()
    out = {}
    for name, arm in (("nominal", robot.serial), ("identified-like", identified_like(robot.serial))):
        lim = arm.limits
        times = []
        for _ in range(m):
            q = lim[:, 0] + rng.uniform(0.05, 0.95, 5) * (lim[:, 1] - lim[:, 0])
            T = arm.forward_kinematics(q)
            dt, _ = common.timed(lambda T=T, q=q, arm=arm: solve_ik(arm, T[:3, 3], T[:3, 2], q_current=q))
            times.append(dt)
        out[name] = common.summary(times, ("n", "median", "p99"), unit="ms", scale=1e3)
    T_a, T_b = se3.exp_se3(TABLE1_IDENTIFIED_XI_A), se3.exp_se3(TABLE1_IDENTIFIED_XI_B)
    q0 = np.array([0.2, 0.6, -0.6, -0.5, 0.3])
    centre = robot.tool_in_camera(q0, np.full(3, 30.0), T_a, T_b)
    approach = (T_a @ robot.serial.forward_kinematics(q0))[:3, 2]
    a = T_a[:3, :3].T @ approach
    h = np.array([a[0], a[1], 0.0]) / np.hypot(a[0], a[1])
    along = T_a[:3, :3] @ ((h + [0, 0, 0.5]) / np.linalg.norm(h + [0, 0, 0.5]))
    for length in (30.0, 120.0):
        path = np.array([centre - length / 2 * along, centre + length / 2 * along])
        times, segs = [], 0
        for _ in range(max(3, m // 40)):
            dt, plan = common.timed(
                lambda path=path: place_triglide(robot, path, approach, T_a=T_a, T_b=T_b, q_current=q0)
            )
            times.append(dt)
            segs = len(plan.segments)
        out[f"place_triglide {length:.0f} mm"] = {
            **common.summary(times, ("n", "median"), unit="ms", scale=1e3),
            "segments": segs,
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke check: fewer calls, nothing written")
    ap.add_argument("--output", type=Path, default=None, help="directory for motion.md/.json")
    args = ap.parse_args(argv)
    m = 200 if args.quick else 2000
    t_start = time.perf_counter()
    load_before = os.getloadavg()[0]
    rng = np.random.default_rng(2026)
    filt = section_filter([1, 10, 100], m, rng)
    ik = section_ik(20 if args.quick else 200, rng)
    elapsed = time.perf_counter() - t_start
    load_after = os.getloadavg()[0]

    import quadprog  # noqa: F401  (its version is not exposed; the pinned range is in pyproject.toml)

    machine = common.machine_info(numpy=np.__version__)
    src = common.source_info("app")
    src_core = common.source_info("calib_core")
    rows = [
        [
            r["regions"],
            f"{r['calls']:,}",
            f"{r['baseline_distance_queries']['median_us']:.1f}",
            f"{r['baseline_distance_queries']['p99_us']:.1f}",
            f"{r['filter']['median_us']:.1f}",
            f"{r['filter']['p99_us']:.1f}",
            f"{r['ratio_median']:.2f}×",
            f"{r['near_regions_median']:.0f} (max {r['near_regions_max']})",
            f"{100 * r['calls_with_a_binding_damper']:.0f} %",
        ]
        for r in filt
    ]
    ik_rows = [
        [k, v["n"], f"{v['median_ms']:.2f}", (f"{v['p99_ms']:.2f}" if "p99_ms" in v else "–"), v.get("segments", "–")]
        for k, v in ik.items()
    ]
    md = [
        "# Motion benchmark: the forbidden-region velocity filter per tick, and the inverse kinematics",
        "",
        f"Generated by `python benchmarks/bench_motion.py` on {common.utc_stamp()} in {elapsed:.0f} s.",
        "",
        f"- Machine: nproc = {machine['nproc']} ({machine['processor']}, {machine['platform']}), shared "
        f"(1-min load average {load_before:.1f} before the run, {load_after:.1f} after: other jobs ran alongside); "
        f"CPython {machine['python']}, numpy {np.__version__}, quadprog (Goldfarb–Idnani).",
        f"- Code: commit {src['git_commit']}, sha256 of app/**/*.py {src['app_sha256']}, of calib_core/**/*.py "
        f"{src_core['calib_core_sha256']}.",
        f"- Filter: default `ConstraintConfig` (d_safe {CFG.d_safe_mm:g} mm, η {CFG.eta_per_s:g} /s, "
        f"{CFG.max_speed_mm_s:g} mm/s: a damper can bind within {REACH:g} mm), "
        f"tick {DT * 1e3:g} ms, desired velocities N(0, 40 mm/s) per axis, tool positions 15–40 mm from a random "
        "region and outside every margin. Times from `time.perf_counter`, garbage collector off.",
        "",
        "## 1. CPU per constraint solve",
        "",
        "Baseline: the plain signed-distance queries of every region at the same position (what the supervisor's "
        "clearance already costs); filter: `VelocityFilter.filter` (bounding-sphere bounds of every region, exact "
        "distances where a bound is within the dampers' reach, normals of the near ones, the QP, the exact step "
        "check).",
        "",
        common.md_table(
            [
                "regions",
                "calls",
                "distances p50 (µs)",
                "distances p99 (µs)",
                "filter p50 (µs)",
                "filter p99 (µs)",
                "filter / distances (p50)",
                "regions in the QP",
                "calls with a binding damper",
            ],
            rows,
        ),
        "",
        "Far regions cannot bind (|v| ≤ s keeps their dampers), so the QP holds only the near ones, and a region "
        "whose bounding sphere is already beyond the reach gets no exact query: the filter can cost less than the "
        "plain distance queries. Its fixed cost (the QP, a few dozen numpy calls) is what the 1-region row shows; "
        "the exact queries of the regions within reach (a mesh's closest points and winding number) are the rest.",
        "",
        "## 2. Inverse kinematics and placement",
        "",
        common.md_table(["call", "calls", "median (ms)", "p99 (ms)", "segments"], ik_rows),
        "",
        "`solve_ik`: targets from forward kinematics of joint values drawn within the limits; the identified-like arm "
        "has its axes tilted ~0.6° and its joint points ~1 mm off (as the tests), so the closed-form seeds miss by "
        "mm and the POE refinement does the rest. `place_triglide`: a path along the arm's plane, resampled at 1 mm; "
        "the 120 mm path exceeds the ~60 mm stroke and is split (bisection over placements).",
        "",
    ]
    res = {
        "machine": machine,
        "source": {**src, **src_core},
        "load_average": [load_before, load_after],
        "filter": filt,
        "ik": ik,
        "config": dataclasses.asdict(CFG),
        "tick_s": DT,
    }
    print("\n".join(md))
    common.write_results(common.results_dir(args.output, args.quick), "motion", "\n".join(md), common.to_jsonable(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
