"""Benchmark of the safety supervisor: e-stop latency under load, and the tick cost with meshes.

1. E-stop latency: 10 000 times, ``reset()`` + ``acknowledge_alarms()``, then the time from calling
   ``estop()`` until the caller observes ``sup.mode == fault`` (``time.perf_counter_ns``), p50 / p99 /
   max — idle, and while 4 other threads flood ``request("active")``, ``request("standby")`` and
   ``tick()`` (with fresh pose observations, so requests really enter and leave active). The flood
   is also run with the interpreter's GIL switch interval lowered from 5 ms to 0.1 ms, to show
   which part of the latency is Python thread scheduling rather than the supervisor.
2. Tick cost: ``tick()`` in active with every guard green and nothing changing (the steady state of
   a control loop: all guards computed, nothing logged), median / p99, with 0, 10 and 100 mesh
   regions (icospheres of 80 and 320 triangles, 40–150 mm around the tool), and 100 spheres.

    python benchmarks/bench_supervisor.py [--quick] [--output DIR]

The full run writes ``benchmarks/results/supervisor.md`` and ``supervisor.json``; ``--quick``
(1 000 e-stops, fewer ticks) writes nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # `app` is not part of the installed distribution's mapping

from app.supervisor import (
    AuditLog,
    CalibrationInForce,
    Mesh,
    Sphere,
    Supervisor,
    SupervisorConfig,
)
from app.supervisor.regions import icosphere as library_icosphere
from app.supervisor.table import Mode
from calib_core.formats import default_robot
from calib_core.se3 import exp_se3
from calib_core.simulate import TABLE1_IDENTIFIED_XI_A, TABLE1_IDENTIFIED_XI_B

Q_SERIAL = np.array([0.1, 0.5, -0.5, 0.2, 0.0])
P_PARALLEL = np.array([30.0, 30.0, 30.0])
FLOOD_THREADS = 4
AUDIT_ROTATE = 1000  # a fresh audit log every so many e-stops (the flood would fill memory otherwise)


# ------------------------------------------------------------------------------- the rig
def green_supervisor(regions=None) -> tuple[Supervisor, np.ndarray]:
    """A supervisor on the real monotonic clock with every guard true (as the tests' Rig)."""
    robot = default_robot()
    T_a, T_b = exp_se3(TABLE1_IDENTIFIED_XI_A), exp_se3(TABLE1_IDENTIFIED_XI_B)
    T = robot.forward(Q_SERIAL, P_PARALLEL, T_a, T_b)
    tool = T[:3, 3]
    if regions is None:
        regions = [Sphere(tool + np.array([120.0, 0, 0]), 20.0)]
    sup = Supervisor(SupervisorConfig(), robot=robot, regions=regions)
    sup.observe_joints(Q_SERIAL, P_PARALLEL)
    sup.observe_pose(T, time.monotonic())
    sup.observe_handles(False)
    sup.set_calibration(CalibrationInForce(T_a, T_b, time.monotonic(), 0.03, "bench"))
    sup.T = T  # for the flood threads' observations
    return sup, tool


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere vertices and faces."""
    m = library_icosphere(np.zeros(3), 1.0, subdivisions)
    return m.vertices, m.faces


def mesh_regions(tool: np.ndarray, n: int, seed: int = 0) -> list[Mesh]:
    """n icospheres (alternately 80 and 320 faces), radius 10–25 mm, surfaces 40–150 mm from the tool."""
    rng = np.random.default_rng(seed)
    shapes = [icosphere(1), icosphere(2)]
    out = []
    for i in range(n):
        v, f = shapes[i % 2]
        r = rng.uniform(10.0, 25.0)
        d = rng.normal(size=3)
        centre = tool + d / np.linalg.norm(d) * (r + rng.uniform(40.0, 150.0))
        out.append(Mesh(v * r + centre, f, f"mesh{i}"))
    return out


def sphere_regions(tool: np.ndarray, n: int, seed: int = 0) -> list[Sphere]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        r = rng.uniform(10.0, 25.0)
        d = rng.normal(size=3)
        out.append(Sphere(tool + d / np.linalg.norm(d) * (r + rng.uniform(40.0, 150.0)), r, f"sphere{i}"))
    return out


# ------------------------------------------------------------------------------ measures
def percentiles(ns: list[int] | np.ndarray) -> dict:
    """n, p50, p90, p99, max, mean of durations given in ns, in µs (``p50_us``, …)."""
    return common.summary(ns, unit="us", scale=1e-3)


def estop_latency(n: int, *, flood: bool, switch_interval: float | None = None, button: bool = False) -> dict:
    """``button=False``: the caller times its own ``estop()`` call. ``button=True``: a dedicated thread
    blocks on an event (as a button handler would) and calls ``estop()`` when it is set; the latency
    runs from ``set()`` to that thread seeing fault, so it includes its wake-up and getting the GIL."""
    sup, _ = green_supervisor()
    stop = threading.Event()
    flood_counts = [0] * FLOOD_THREADS

    def flooder(k: int):
        ops = 0
        while not stop.is_set():
            sup.observe_pose(sup.T, time.monotonic())
            sup.request("active", actor=f"flood{k}")
            sup.tick()
            sup.request("standby", actor=f"flood{k}")
            ops += 3
        flood_counts[k] = ops

    pressed, done = threading.Event(), threading.Event()
    seen = {"t": 0, "out": None}

    def button_thread():
        while True:
            pressed.wait()
            pressed.clear()
            if stop.is_set():
                return
            out = sup.estop(actor="button")
            while sup.mode is not Mode.FAULT:
                pass
            seen["t"], seen["out"] = time.perf_counter_ns(), out
            done.set()

    old_interval = sys.getswitchinterval()
    if switch_interval is not None:
        sys.setswitchinterval(switch_interval)
    threads = [threading.Thread(target=flooder, args=(k,), daemon=True) for k in range(FLOOD_THREADS)] if flood else []
    waiter = threading.Thread(target=button_thread, daemon=True) if button else None
    for t in threads + ([waiter] if waiter else []):
        t.start()
    time.sleep(0.05 if flood else 0.0)
    lat = np.empty(n, dtype=np.int64)
    call = np.empty(n, dtype=np.int64)
    lost = 0
    try:
        with common.gc_paused():
            t_start = time.perf_counter()
            for i in range(n):
                if i % AUDIT_ROTATE == 0:
                    sup.audit = AuditLog()
                sup.reset(actor="bench")
                sup.acknowledge_alarms(actor="bench")
                if button:
                    done.clear()
                    t0 = time.perf_counter_ns()
                    pressed.set()
                    done.wait()
                    out, t1 = seen["out"], seen["t"]
                    lat[i] = call[i] = t1 - t0
                else:
                    t0 = time.perf_counter_ns()
                    out = sup.estop(actor="bench")
                    t1 = time.perf_counter_ns()
                    while sup.mode is not Mode.FAULT:  # what the caller observes (it is fault on return)
                        pass
                    t2 = time.perf_counter_ns()
                    lat[i], call[i] = t2 - t0, t1 - t0
                lost += out.mode is not Mode.FAULT
            wall = time.perf_counter() - t_start
    finally:
        stop.set()
        pressed.set()
        for t in threads + ([waiter] if waiter else []):
            t.join()
        sys.setswitchinterval(old_interval)
    return {
        "flood": flood,
        "button": button,
        "switch_interval_s": switch_interval if switch_interval is not None else old_interval,
        "latency": percentiles(lat),
        "estop_call": percentiles(call),
        "lost": int(lost),
        "flood_ops": int(sum(flood_counts)),
        "flood_ops_per_s": float(sum(flood_counts) / wall) if flood else 0.0,
        "wall_s": wall,
        "audit_ok": bool(sup.audit.verify().ok),
    }


def tick_cost(label: str, regions, n_ticks: int, every: int = 1) -> dict:
    """``tick()`` in the steady state; every ``every``-th tick also times ``clearance()`` and the
    consistency check (the two parts of the guards that cost)."""
    sup, _ = green_supervisor(regions)
    out = sup.request("active")
    assert out.accepted, out.reason
    sup.tick()  # first tick logs freshness and risk once
    ticks = np.empty(n_ticks, dtype=np.int64)
    clear, consistency = [], []
    n_entries = len(sup.audit)
    with common.gc_paused():
        for i in range(n_ticks):
            sup.observe_pose(sup.T, time.monotonic())
            t0 = time.perf_counter_ns()
            sup.tick()
            ticks[i] = time.perf_counter_ns() - t0
            if i % every == 0:
                t1 = time.perf_counter_ns()
                sup.clearance()
                t2 = time.perf_counter_ns()
                sup._consistency_error()
                t3 = time.perf_counter_ns()
                clear.append(t2 - t1)
                consistency.append(t3 - t2)
    assert sup.mode is Mode.ACTIVE and len(sup.audit) == n_entries, "the steady state changed something"
    triangles = sum(len(r.faces) for r in regions if isinstance(r, Mesh))
    g = sup.guard_values(entering=False)
    return {
        "label": label,
        "regions": len(regions),
        "triangles": int(triangles),
        "distance_mm": float(g["distance_mm"]),
        "tick": percentiles(ticks),
        "clearance": percentiles(clear),
        "consistency": percentiles(consistency),
    }


def mesh_distance_calls(tool: np.ndarray, n: int) -> list[dict]:
    """One ``Mesh.distance`` call by triangle count, outside and inside the bounding box."""
    rows = []
    for sub in (1, 2, 4):
        v, f = icosphere(sub)
        for where, mesh in (
            ("outside its bounding box", Mesh(v * 20.0 + tool + np.array([100.0, 0, 0]), f)),
            ("inside its bounding box (winding number)", Mesh(v * 20.0 + tool - np.array([15.0, 15, 15]), f)),
        ):
            assert mesh.distance(tool) > 0  # outside the mesh; in the second case inside its box
            inside_box = bool(np.all(tool >= mesh._lo) and np.all(tool <= mesh._hi))
            assert inside_box == where.startswith("inside")
            ns = []
            for _ in range(n):
                t0 = time.perf_counter_ns()
                mesh.distance(tool)
                ns.append(time.perf_counter_ns() - t0)
            rows.append({"triangles": len(f), "where": where, "call": percentiles(ns)})
    return rows


# ----------------------------------------------------------------------------- reporting
def machine_info() -> dict:
    """The common record, the interpreter and its GIL switch interval, and the load before the run."""
    return common.machine_info(
        implementation=platform.python_implementation(),
        numpy=np.__version__,
        switch_interval_s=sys.getswitchinterval(),
        load_average_1min=os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    )


def us(x: float) -> str:
    return f"{x:,.1f}" if x < 1000 else f"{x:,.0f}"


def latency_row(name: str, n: int, r: dict) -> list[str]:
    lat = r["latency"]
    return [
        name,
        f"{n:,}",
        us(lat["p50_us"]),
        us(lat["p90_us"]),
        us(lat["p99_us"]),
        us(lat["max_us"]),
        str(r["lost"]),
        f"{r['flood_ops_per_s']:,.0f}" if r["flood"] else "–",
    ]


def render_markdown(res: dict) -> str:
    mach, src, e = res["machine"], res["source"], res["estop"]
    idle, flood, fast, b_idle, b_flood = (
        e[k] for k in ("idle", "flood", "flood_fast_switch", "button_idle", "button_flood")
    )
    n, n2 = e["n"], e["n_extra"]
    ratio = lambda a, b, k: a["latency"][k] / b["latency"][k]  # noqa: E731
    all_ok = all(r["audit_ok"] for r in (idle, flood, fast, b_idle, b_flood))
    lost = sum(r["lost"] for r in (idle, flood, fast, b_idle, b_flood))
    t100 = next(r for r in res["tick"] if r["label"] == "100 meshes")
    outside = sorted(
        (c["triangles"], c["call"]["p50_us"]) for c in res["mesh_distance"] if c["where"].startswith("out")
    )
    slope = (outside[-1][1] - outside[0][1]) / (outside[-1][0] - outside[0][0])  # µs per triangle
    fixed = outside[0][1] - slope * outside[0][0]
    share = min(100 * fixed / t100["clearance"]["p50_us"], 1.0)
    lines = [
        "# Supervisor benchmark: e-stop latency under load, tick cost with mesh regions",
        "",
        f"Generated by `python benchmarks/bench_supervisor.py` on {res['date']} in {res['wall_s']:.0f} s.",
        "",
        f"- Machine: nproc = {mach['nproc']} ({mach['processor']}, {mach['platform']}), shared and noisy "
        f"(1-min load average {mach['load_average_1min']:.1f} before the run, "
        f"{res['load_average_1min_after']:.1f} after: other jobs ran alongside); "
        f"{mach['implementation']} {mach['python']} (GIL; default switch interval "
        f"{mach['switch_interval_s'] * 1e3:g} ms), numpy {mach['numpy']}.",
        f"- Code: commit {src['git_commit']}"
        + (" with uncommitted changes to app/" if src["app_modified"] else "")
        + f", sha256 of app/**/*.py {src['app_sha256']}.",
        "- Supervisor: default `SupervisorConfig`, the shipped robot with the seed's identified T_a, T_b, every "
        "guard green (as the tests' rig), `time.monotonic` clock. Times from `time.perf_counter_ns`, "
        "garbage collector off while timing.",
        "",
        "## 1. E-stop latency",
        "",
        "Each call: `reset()` + `acknowledge_alarms()`, then from calling `estop()` until the caller sees "
        '`sup.mode == fault`. Flood: 4 threads looping `observe_pose`, `request("active")`, `tick()`, '
        '`request("standby")` (fresh poses, so the requests really enter and leave active; each computes '
        "its guards and writes an audit entry). A fresh audit log every "
        f"{AUDIT_ROTATE} e-stops keeps the flood's entries from filling memory.",
        "",
        common.md_table(
            ["scenario", "calls", "p50 (µs)", "p90 (µs)", "p99 (µs)", "max (µs)", "e-stops lost", "flood events/s"],
            [
                latency_row("idle", n, idle),
                latency_row("flood, switch interval 5 ms (default)", n, flood),
                latency_row("flood, switch interval 0.1 ms", n2, fast),
            ],
        ),
        "",
        f"**Ratio flood / idle** (default switch interval): p50 {ratio(flood, idle, 'p50_us'):.2f}×, "
        f"p99 {ratio(flood, idle, 'p99_us'):.2f}×, max {ratio(flood, idle, 'max_us'):.2f}×; with the 0.1 ms "
        f"switch interval: p50 {ratio(fast, idle, 'p50_us'):.2f}×, p99 {ratio(fast, idle, 'p99_us'):.2f}×.",
        "",
        "The caller of `estop()` already holds the GIL when it calls, so the first table is the supervisor's "
        "own path (table lookup, one alarm, one hash-chained audit entry: canonical JSON + SHA-256 of ~20 "
        "guard values), plus waiting for the supervisor lock whenever a flood thread holds it for its own "
        "lookup + append. With the default 5 ms switch interval the main thread usually gets the GIL back "
        "in `reset()`/`acknowledge_alarms()` (they compute guards) and then runs the whole e-stop inside its "
        "time slice; a shorter interval preempts it inside `estop()` more often, hence the longer tail. "
        "A real e-stop comes from a thread that is *waiting* (a button or a network handler); it must wake "
        "up and get the GIL first:",
        "",
        common.md_table(
            [
                "e-stop from a waiting thread",
                "calls",
                "p50 (µs)",
                "p90 (µs)",
                "p99 (µs)",
                "max (µs)",
                "e-stops lost",
                "flood events/s",
            ],
            [latency_row("idle", n2, b_idle), latency_row("flood, switch interval 5 ms", n2, b_flood)],
        ),
        "",
        f"(from `Event.set()` in the main thread to the button thread seeing fault after its `estop()` "
        f"returned). Ratio flood / idle: p50 {ratio(b_flood, b_idle, 'p50_us'):.1f}×, "
        f"p99 {ratio(b_flood, b_idle, 'p99_us'):.1f}×. The e-stop never waits for a guard computation "
        "(it logs the last evaluation's values; see tests/app/supervisor/test_concurrency.py for a 300 ms guard), "
        "but in CPython it does wait for the GIL, i.e. up to a switch interval per runnable thread ahead of "
        "it: a hard real-time e-stop belongs in hardware or a separate process, with the supervisor "
        "recording it.",
        "",
        f"E-stops lost (an `estop()` whose `Outcome.mode` was not fault, or a caller that did not see fault on "
        f"return): {lost} in {n * 2 + n2 * 3:,} calls. Final audit logs verified: {'yes' if all_ok else 'NO'}.",
        "",
        "## 2. Tick cost",
        "",
        "`tick()` in active with every guard green and nothing changing (all guards computed, no event, "
        "no audit entry), after a fresh `observe_pose`. Parts, timed separately after the tick: "
        "`clearance` = `sup.clearance()` (the region distances), `consistency` = the kinematic "
        "prediction (`robot.forward`) compared with the tracked pose.",
        "",
        common.md_table(
            [
                "regions",
                "triangles",
                "ticks",
                "tick median (µs)",
                "tick p99 (µs)",
                "clearance median (µs)",
                "consistency median (µs)",
                "tick rate at the median (Hz)",
            ],
            [
                [
                    r["label"],
                    f"{r['triangles']:,}",
                    f"{r['tick']['n']:,}",
                    us(r["tick"]["p50_us"]),
                    us(r["tick"]["p99_us"]),
                    us(r["clearance"]["p50_us"]),
                    us(r["consistency"]["p50_us"]),
                    f"{1e6 / r['tick']['p50_us']:,.0f}",
                ]
                for r in res["tick"]
            ],
        ),
        "",
        "Meshes: icospheres, alternately 80 and 320 triangles (100 meshes: 20 000 triangles), radius "
        f"10–25 mm, surfaces 40–150 mm from the tool (nearest {t100['distance_mm']:.1f} mm), so the tool is "
        "outside every bounding box and the winding number is skipped. Spheres: the same layout.",
        "",
        "One `Mesh.distance` call by size. A line through the medians outside the box gives a fixed "
        f"cost of ~{fixed:.0f} µs per call (numpy dispatch of ~30 small array operations) plus "
        f"~{slope * 1e3:.0f} ns per triangle: the 100 meshes of the tick table spend "
        f"~{share * 100:.0f} % of their clearance time on the per-call part, so batching all triangles "
        f"into one array (one call) would make it ~{1 / max(1 - share, 1e-9):.1f}× faster; the per-triangle "
        "part stays.",
        "",
        common.md_table(
            ["triangles", "tool", "median (µs)", "p99 (µs)"],
            [
                [f"{c['triangles']:,}", c["where"], us(c["call"]["p50_us"]), us(c["call"]["p99_us"])]
                for c in res["mesh_distance"]
            ],
        ),
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 000 e-stops, fewer ticks; nothing written")
    ap.add_argument("--output", type=Path, default=None, help="directory for supervisor.md/.json")
    args = ap.parse_args(argv)
    n_estop, n_extra = (1000, 300) if args.quick else (10_000, 1000)
    n_tick_small, n_tick_big = (500, 100) if args.quick else (2000, 400)
    t0 = time.perf_counter()

    machine = machine_info()  # load average before the run
    _, tool = green_supervisor()
    estop = {"n": n_estop, "n_extra": n_extra}
    for key, n, kw in (
        ("idle", n_estop, {"flood": False}),
        ("flood", n_estop, {"flood": True}),
        ("flood_fast_switch", n_extra, {"flood": True, "switch_interval": 1e-4}),
        ("button_idle", n_extra, {"flood": False, "button": True}),
        ("button_flood", n_extra, {"flood": True, "button": True}),
    ):
        estop[key] = estop_latency(n, **kw)
        r = estop[key]
        print(
            f"estop {key:18s} p50 {r['latency']['p50_us']:8.1f} µs  p99 {r['latency']['p99_us']:9.1f} µs  "
            f"max {r['latency']['max_us']:9.1f} µs  lost {r['lost']}  ({r['wall_s']:.1f} s)",
            flush=True,
        )
    ticks = []
    for label, regions, n, every in (
        ("0", [], n_tick_small, 1),
        ("10 meshes", mesh_regions(tool, 10), n_tick_small, 1),
        ("100 meshes", mesh_regions(tool, 100), n_tick_big, 5),
        ("100 spheres", sphere_regions(tool, 100), n_tick_small, 1),
    ):
        ticks.append(tick_cost(label, regions, n, every))
        r = ticks[-1]
        print(f"tick {label:12s} median {r['tick']['p50_us']:8.1f} µs  p99 {r['tick']['p99_us']:8.1f} µs", flush=True)
    calls = mesh_distance_calls(tool, 50 if args.quick else 300)

    res = {
        "date": common.utc_stamp(),
        "machine": machine,
        "load_average_1min_after": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "source": common.source_info("app"),
        "estop": estop,
        "tick": ticks,
        "mesh_distance": calls,
        "wall_s": time.perf_counter() - t0,
    }
    out_dir = common.results_dir(args.output, args.quick)
    if out_dir is not None:
        common.write_results(out_dir, "supervisor", render_markdown(res), res)
    else:
        print(render_markdown(res))
    return 0 if all(r["lost"] == 0 for r in estop.values() if isinstance(r, dict)) else 1


if __name__ == "__main__":
    sys.exit(main())
