"""Benchmark of the viser 3D viewer: per-frame update cost, bytes per second to a client, loop rate.

1. Frame cost: a :class:`app.viewer.Viewer` with ``loop=False`` on a simulator :class:`app.runtime.Runtime`
   that is not started (no tracking process, no ticks). Between frames, outside the timed region, the
   benchmark plays the tick's part: it steps the robot by 1/30 s, observes its true platform pose
   as the tracked one (plus 0.01 mm of Gaussian jitter per axis, as measured on the running
   service's tracker) and refreshes the supervisor's guard values. ``viewer.update()`` is timed
   with ``time.perf_counter_ns`` (garbage collector off while timing), median and p99, for the
   robot standing still and moving, with 0 / 10 / 100 mesh regions (icospheres of 320 triangles,
   40–150 mm around the tool), and moving with a selected pose (54 corners). One-off costs:
   ``select_pose`` (54 corners), a residual-scale change from the panel, redrawing the regions.
2. Bytes per second to one client: a real websocket client (``websockets``, subprotocol
   ``viser-v<version>``) connected to the viewer's server counts the payload bytes of the
   messages it receives while ``update()`` runs paced at 30 Hz (viser sends uncompressed
   websocket messages: payload ≈ wire bytes less 2–14 bytes of framing each).
3. Loop rate: the full service (``create_app`` under a ``TestClient``: tracking process, the
   supervisor's ticks, the viewer's own thread), frames per second over the window with the robot
   standing still and moving, against the 20 Hz requirement (30 Hz target), with a websocket
   client connected and counting bytes as in 2.

    python benchmarks/bench_viewer.py [--quick] [--output DIR]

The full run writes ``benchmarks/results/viewer.md`` and ``viewer.json``; ``--quick`` writes
nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # `app` is not part of the installed distribution's mapping

HOST = "127.0.0.1"
RATE_HZ = 30.0
JITTER_MM = 0.01


# ---------------------------------------------------------------------------- the client
class ByteCounter:
    """A websocket client of a viser server counting the payload bytes it receives, with times."""

    def __init__(self, port: int):
        import viser
        from websockets.sync.client import connect

        self.ws = connect(f"ws://{HOST}:{port}", subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.received: list[tuple[float, int]] = []
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._thread.start()

    def _receive(self) -> None:
        try:
            while True:
                self.received.append((time.perf_counter(), len(self.ws.recv())))
        except Exception:  # closed
            return

    def bytes_between(self, t0: float, t1: float) -> tuple[int, int]:
        """Payload bytes and messages received in ``[t0, t1)``."""
        sel = [n for t, n in list(self.received) if t0 <= t < t1]
        return sum(sel), len(sel)

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=2)


# ------------------------------------------------------------------------------ the rig
class Rig:
    """The viewer on a simulator runtime that is not started; the benchmark drives the robot."""

    def __init__(self, tmp: Path):
        from app.db import open_database
        from app.events import EventHub
        from app.runtime import Runtime
        from app.services.audit import AuditStore
        from app.settings import Settings
        from app.viewer import Viewer

        self.port = common.free_port(HOST)
        settings = Settings(data_dir=tmp, sim=True, viewer_port=self.port)
        self.db = open_database(settings.url)
        self.rt = Runtime(settings, hub=EventHub(), audit_store=AuditStore(self.db, robot_id=settings.robot_id))
        self.viewer = Viewer(self.rt, HOST, self.port, loop=False)
        hw = self.rt.hardware.robot
        q0, p0 = hw.home
        lo, hi = self.rt.robot.parallel.stroke
        self.targets = [(q0, p0), (q0 + np.array([0.3, 0.1, 0.1, 0.1, 0.4]), np.clip(p0 + 10.0, lo, hi))]
        self._next = 1
        self.rng = np.random.default_rng(0)
        self.moving = False
        self.observe()

    def observe(self) -> None:
        """The tick's part: the (moved) robot's joints, its platform tracked with jitter, the guards."""
        hw, sup = self.rt.hardware.robot, self.rt.supervisor
        if self.moving:
            if not hw.moving:
                hw.command(*self.targets[self._next])
                self._next = 1 - self._next
            hw.step(1.0 / RATE_HZ)
        T = hw.true_platform_pose()
        T[:3, 3] += self.rng.normal(0.0, JITTER_MM, 3)
        sup.observe_joints(*hw.joints())
        sup.observe_pose(T, time.monotonic())
        sup.guard_values(entering=False)

    def set_regions(self, n: int) -> float:
        """``n`` icospheres (320 triangles) 40–150 mm around the tool; the redraw's time (ms)."""
        from app.supervisor.regions import icosphere

        tool = self.rt.supervisor.tool_position()
        rng = np.random.default_rng(n)
        regions = []
        for i in range(n):
            d = rng.normal(size=3)
            regions.append(icosphere(tool + rng.uniform(70, 180) * d / np.linalg.norm(d), 30.0, 2, f"ico{i}"))
        self.rt.supervisor.set_regions(regions)
        self.observe()
        t0 = time.perf_counter_ns()
        self.viewer.update()
        return (time.perf_counter_ns() - t0) / 1e6

    def close(self) -> None:
        self.viewer.stop()
        self.db.close()


def frame_costs(rig: Rig, frames: int) -> dict:
    """``update()`` timed over ``frames`` frames in the rig's current state (ms)."""
    v = rig.viewer
    for _ in range(10):  # warm-up: the state's first frame sends everything that changed
        rig.observe()
        v.update()
    sent0 = dict(v.sent)
    times = np.empty(frames)
    verdicts: set[tuple] = set()  # (nearest region, risk) seen: a change re-sends the tool's part
    gc.collect()
    with common.gc_paused():
        for i in range(frames):
            rig.observe()
            t0 = time.perf_counter_ns()
            v.update()
            times[i] = (time.perf_counter_ns() - t0) / 1e6
            st = rig.rt.tool_status()
            verdicts.add((st["nearest_region"], st["risk"]))
    sent = {k: v.sent[k] - sent0.get(k, 0) for k in ("robot", "tool", "regions", "mode")}
    stats = common.summary(times, ("median", "p99", "max"))
    return {
        "frames": frames,
        **stats,
        "rate_at_median_hz": 1e3 / stats["median_ms"],
        "parts_sent": sent,
        "verdicts_seen": sorted([str(a), str(b)] for a, b in verdicts),
    }


def paced_bytes(rig: Rig, client: ByteCounter, seconds: float) -> dict:
    """Bytes per second the client receives while update() runs at 30 Hz for ``seconds``."""
    period = 1.0 / RATE_HZ
    for _ in range(5):
        rig.observe()
        rig.viewer.update()
    time.sleep(0.3)  # let the state change's first frames reach the client before the window
    t0 = time.perf_counter()
    n = 0
    while time.perf_counter() - t0 < seconds:
        start = time.perf_counter()
        rig.observe()
        rig.viewer.update()
        n += 1
        time.sleep(max(period - (time.perf_counter() - start), 0.0))
    t1 = time.perf_counter()
    time.sleep(0.2)  # messages of the window still in flight
    nbytes, msgs = client.bytes_between(t0, t1 + 0.05)
    return {
        "seconds": t1 - t0,
        "frames": n,
        "bytes_per_s": nbytes / (t1 - t0),
        "bytes_per_frame": nbytes / max(n, 1),
        "messages_per_s": msgs / (t1 - t0),
    }


def select(rig: Rig, repeats: int = 20) -> tuple[float, float]:
    """Median ``select_pose`` (54 corners, replacing the last selection) and residual-scale change (ms)."""
    rt = rig.rt
    measured = rt.robot.pattern_in_camera(rt.hardware.robot.true_platform_pose())
    predicted = measured + np.random.default_rng(1).normal(0, 0.1, measured.shape)
    sel, scale = [], []
    for i in range(repeats):
        t0 = time.perf_counter_ns()
        rig.viewer.select_pose(f"bench {i}", measured, predicted)
        t1 = time.perf_counter_ns()
        rig.viewer.gui_magnification.value = "300" if i % 2 else "30"
        t2 = time.perf_counter_ns()
        sel.append((t1 - t0) / 1e6)
        scale.append((t2 - t1) / 1e6)
    return float(np.median(sel)), float(np.median(scale))


# ------------------------------------------------------------------------------ service
def service_rate(tmp: Path, seconds: float) -> dict:
    """The viewer's own loop in the running service: frames/s and client bytes/s, still and moving."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    port = common.free_port(HOST)
    app = create_app(Settings(data_dir=tmp, sim=True, viewer_port=port))
    out: dict = {}
    with TestClient(app):
        rt, viewer = app.state.runtime, app.state.viewer
        hw = rt.hardware.robot
        client = ByteCounter(port)
        time.sleep(1.0)  # the initial scene
        out["initial_scene_bytes"] = client.bytes_between(0.0, time.perf_counter())[0]
        q0, p0 = hw.home
        lo, hi = rt.robot.parallel.stroke
        targets = [(q0, p0), (q0 + np.array([0.3, 0.1, 0.1, 0.1, 0.4]), np.clip(p0 + 10.0, lo, hi))]
        for state in ("still", "moving"):
            stop = threading.Event()

            def drive(stop=stop) -> None:
                k = 1
                while not stop.is_set():
                    if not hw.moving:
                        hw.command(*targets[k])
                        k = 1 - k
                    stop.wait(0.005)

            driver = threading.Thread(target=drive, daemon=True)
            if state == "moving":
                driver.start()
                time.sleep(0.5)
            f0, e0, s0, t0 = viewer.frames, viewer.errors, dict(viewer.sent), time.perf_counter()
            time.sleep(seconds)
            f1, e1, t1 = viewer.frames, viewer.errors, time.perf_counter()
            stop.set()
            if driver.is_alive():
                driver.join()
            time.sleep(0.2)
            nbytes, msgs = client.bytes_between(t0, t1)
            out[state] = {
                "seconds": t1 - t0,
                "frames": f1 - f0,
                "rate_hz": (f1 - f0) / (t1 - t0),
                "errors": e1 - e0,
                "bytes_per_s": nbytes / (t1 - t0),
                "messages_per_s": msgs / (t1 - t0),
                "parts_sent": {k: viewer.sent[k] - s0.get(k, 0) for k in ("robot", "tool", "regions", "mode")},
            }
            print(f"service, {state}: {out[state]['rate_hz']:.1f} Hz, {out[state]['bytes_per_s']:,.0f} B/s", flush=True)
            while hw.moving:
                time.sleep(0.02)
        client.close()
    return out


# -------------------------------------------------------------------------------- report
def render_markdown(res: dict) -> str:
    m, src, svc = res["machine"], res["source"], res["service"]
    frame_rows = []
    for row in res["frame_cost"]:
        r = row["result"]
        frame_rows.append(
            [
                row["robot"],
                row["regions"],
                row["selection"],
                f"{r['frames']:,}",
                f"{r['median_ms']:.3f}",
                f"{r['p99_ms']:.3f}",
                f"{r['max_ms']:.2f}",
                f"{r['rate_at_median_hz']:,.0f}",
                r["parts_sent"]["robot"],
                r["parts_sent"]["tool"],
                ", ".join("(" + ", ".join(x) + ")" for x in r["verdicts_seen"]),
            ]
        )
    loop_rows = []
    for state in ("still", "moving"):
        r = svc[state]
        loop_rows.append(
            [
                state,
                f"{r['seconds']:.1f}",
                r["frames"],
                f"{r['rate_hz']:.1f}",
                "meets" if r["rate_hz"] >= 20 else "**misses**",
                r["errors"],
                f"{r['bytes_per_s']:,.0f}",
                f"{r['messages_per_s']:.1f}",
            ]
        )
    lines = [
        "# Viewer benchmark: frame cost, bytes to a client, loop rate",
        "",
        f"Generated by `python benchmarks/bench_viewer.py` on {res['generated']} in {res['seconds']:.0f} s.",
        "",
        f"- Machine: nproc = {m['nproc']} ({m['processor']}, {m['platform']}), shared and noisy "
        f"(1-min load average {res['load_before'][0]:.1f} before the run, {res['load_after'][0]:.1f} after); "
        f"CPython {m['python']}, viser {res['viser']}.",
        f"- Code: commit {src['git_commit']}, app/ modified: {src['app_modified']}, "
        f"sha256 of app/**/*.py {src['app_sha256']}.",
        f"- Rig (sections 1–2): `Viewer(loop=False)` on the simulator runtime, not started; between frames the "
        f"benchmark steps the robot by 1/30 s, observes its true platform pose as the tracked one with "
        f"{JITTER_MM} mm of jitter per axis (the running tracker's, measured) and refreshes the guard values. "
        "Moving: the robot shuttles between its home pose and one 0.3 rad / 10 mm away, so every frame moves it.",
        "",
        "## 1. Frame cost (`Viewer.update()`)",
        "",
        "Timed with `time.perf_counter_ns`, garbage collector off while timing; *parts sent* = frames in which "
        "the robot / tool part assigned anything (the rest of the frames compared and sent nothing). Standing "
        "still, the tool part sends when the tracked tip moved more than the 0.05 mm deadband from where it was "
        "last drawn (5 σ of the jitter: rare) or the supervisor's verdict (nearest region, risk) changed.",
        "",
        common.md_table(
            [
                "robot",
                "regions",
                "selection",
                "frames",
                "median (ms)",
                "p99 (ms)",
                "max (ms)",
                "rate at the median (Hz)",
                "robot sent",
                "tool sent",
                "(nearest region, risk) seen",
            ],
            frame_rows,
        ),
    ]
    one = res["one_off_ms"]
    lines += [
        "",
        f"One-off (medians of 20): `select_pose` with 54 corners {one['select_pose']:.2f} ms; a residual-scale "
        f"change from the panel {one['residual_scale']:.2f} ms. Redrawing the regions on a change: 10 meshes "
        f"{one['regions_10']:.1f} ms, 100 meshes {one['regions_100']:.1f} ms (the frame in which they change).",
        "",
        "## 2. Bytes per second to one client",
        "",
        "A real websocket client connected to the viewer's viser server (subprotocol `viser-v<version>`), "
        "counting the payload bytes of the messages it receives while `update()` runs paced at 30 Hz "
        f"(viser sends uncompressed messages). Initial scene on connecting: {res['initial_scene_bytes']:,} bytes.",
        "",
        common.md_table(
            ["scenario", "seconds", "frames", "bytes/s", "messages/s", "bytes/frame", "bytes/s at 30 Hz"],
            [
                [
                    name,
                    f"{r['seconds']:.1f}",
                    r["frames"],
                    f"{r['bytes_per_s']:,.0f}",
                    f"{r['messages_per_s']:.1f}",
                    f"{r['bytes_per_frame']:,.0f}",
                    f"{30 * r['bytes_per_frame']:,.0f}",
                ]
                for name, r in res["bytes"].items()
            ],
        ),
    ]
    lines += [
        "",
        "With 100 regions the rig's own guard evaluation (the supervisor's distances to 100 meshes, ~14 ms, "
        "done here in the frame's thread; the service does it in its tick thread) keeps the paced loop below "
        "30 Hz: bytes per frame is the comparable figure.",
    ]
    lines += [
        "",
        "## 3. Loop rate in the running service",
        "",
        "The full service (`create_app` under a `TestClient` lifespan: tracking process at 30 Hz, supervisor "
        "ticks at 50 Hz, the viewer's own thread at its 30 Hz target), a websocket client connected. "
        f"Initial scene on connecting: {svc['initial_scene_bytes']:,} bytes.",
        "",
        common.md_table(
            [
                "robot",
                "seconds",
                "frames",
                "loop rate (Hz)",
                "vs 20 Hz required",
                "failed parts",
                "bytes/s",
                "messages/s",
            ],
            loop_rows,
        ),
        "",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=1000, help="timed frames per scenario")
    ap.add_argument("--seconds", type=float, default=5.0, help="window of each bytes and rate measurement")
    ap.add_argument("--quick", action="store_true", help="short phases (a smoke check); writes nothing by default")
    ap.add_argument("--output", type=Path, default=None, help="directory for viewer.md/.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.seconds = 100, 1.5
    out_dir = common.results_dir(args.output, args.quick)
    import viser

    t_start = time.perf_counter()
    res: dict = {
        "generated": common.utc_stamp(),
        "machine": common.machine_info(),
        "source": common.source_info("app"),
        "viser": viser.__version__,
        "load_before": list(os.getloadavg()),
        "jitter_mm": JITTER_MM,
    }
    with tempfile.TemporaryDirectory(prefix="bench-viewer-") as tmp:
        rig = Rig(Path(tmp) / "rig")
        try:
            client = ByteCounter(rig.port)
            time.sleep(1.0)
            res["initial_scene_bytes"] = client.bytes_between(0.0, time.perf_counter())[0]
            fc, bytes_, one = [], {}, {}
            for n in (0, 10, 100):
                ms = rig.set_regions(n)
                if n:
                    one[f"regions_{n}"] = ms
                for moving in (False, True):
                    rig.moving = moving
                    r = frame_costs(rig, args.frames)
                    label = "moving" if moving else "still"
                    fc.append({"robot": label, "regions": n, "selection": "–", "result": r})
                    print(f"{label}, {n} regions: median {r['median_ms']:.3f} ms, p99 {r['p99_ms']:.3f} ms", flush=True)
                    if n in (0, 100):
                        bytes_[f"{label}, {n} regions"] = paced_bytes(rig, client, args.seconds)
            rig.set_regions(0)
            one["select_pose"], one["residual_scale"] = select(rig)
            rig.moving = True
            r = frame_costs(rig, args.frames)
            fc.append({"robot": "moving", "regions": 0, "selection": "54 corners", "result": r})
            bytes_["moving, 0 regions, a pose selected"] = paced_bytes(rig, client, args.seconds)
            rig.moving = False
            bytes_["still, 0 regions, a pose selected"] = paced_bytes(rig, client, args.seconds)
            for name, b in bytes_.items():
                print(f"bytes, {name}: {b['bytes_per_s']:,.0f} B/s", flush=True)
            client.close()
            res.update(frame_cost=fc, bytes=bytes_, one_off_ms=one)
        finally:
            rig.close()
        res["service"] = service_rate(Path(tmp) / "service", args.seconds)
    res["load_after"] = list(os.getloadavg())
    res["seconds"] = time.perf_counter() - t_start
    md = render_markdown(res)
    print(md)
    common.write_results(out_dir, "viewer", md, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
