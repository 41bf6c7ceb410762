"""Benchmark of the OpenIGTLink bridge: ToolTipToCamera's rate against the tracking's, and the
supervisor's tick with no client, a reading client and a slow one (ratios in the same run).

The full service on **real time** (``create_app`` under a ``TestClient``: the tracking process at
30 Hz, the tick thread at 50 Hz, the bridge's thread; no viewer), bridge on a free port. Each tick
(``Runtime._step``: robot, supervisor, motion) is timed with ``time.perf_counter`` around the
call, and its start recorded, so that both its duration and the period between ticks (how late a
tick comes) are measured; three phases of ``--seconds`` each:

1. no client connected;
2. a reading client: pyigtl's own ``OpenIGTLinkClient`` (the tests' ``RecordingClient``), counting
   ``ToolTipToCamera`` transforms per second against the tracking's rate (``GET /tracking``);
3. a slow client: a raw socket with a 4 kB receive buffer that reads 2 kB every 0.5 s (4 kB/s,
   a third of the stream; a client that reads nothing at all is disconnected after 5 s, this one
   stays connected), measured once the kernel's buffers are full and the bridge's queue drops its
   oldest messages (no region is added to fill them faster: a large mesh region costs the tick its
   clearance computation, which is not the bridge's cost).

    python benchmarks/bench_igtl.py [--quick] [--seconds S] [--output DIR]

The full run writes ``benchmarks/results/igtl.md`` and ``igtl.json``.
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))

HOST = "127.0.0.1"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 s phases; writes nothing without --output")
    ap.add_argument("--seconds", type=float, default=None, help="length of each phase (default 20; quick 3)")
    ap.add_argument("--output", type=Path, default=None)
    args = ap.parse_args(argv)
    seconds = args.seconds or (3.0 if args.quick else 20.0)

    from fastapi.testclient import TestClient

    from app.auth import create_token
    from app.db import open_database
    from app.main import create_app
    from app.runtime import TRACK_HZ
    from app.settings import Settings
    from tests.app.igtl.igtl_support import RecordingClient

    data = Path(tempfile.mkdtemp(prefix="bench-igtl-"))
    settings = Settings(data_dir=data, sim=True, viewer_port=0, igtl_port=0)
    app = create_app(settings)
    db = open_database(settings.url)
    token = create_token(db, "admin", "bench")
    db.close()
    headers = {"Authorization": f"Bearer {token}"}
    phases: dict[str, dict] = {}
    with TestClient(app) as http:
        rt = app.state.runtime
        starts: list[float] = []
        durations: list[float] = []
        step = rt._step

        def timed_step(dt, *, frame=False):  # the tick, timed where it runs (the tick thread)
            t0 = time.perf_counter()
            step(dt, frame=frame)
            starts.append(t0)
            durations.append(time.perf_counter() - t0)

        rt._step = timed_step
        port = http.get("/api/v1/igtl", headers=headers).json()["port"]
        deadline = time.monotonic() + 60
        while not http.get("/api/v1/tool", headers=headers).json()["tracking_fresh"] and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(2.0)  # the pose-age budget measured, start-up over

        def window(name: str, extra=lambda: {}) -> None:
            i0, w0 = len(starts), time.perf_counter()
            time.sleep(seconds)
            i1, w1 = len(starts), time.perf_counter()
            s, d = np.array(starts[i0:i1]), np.array(durations[i0:i1])
            phases[name] = {
                "ticks": int(i1 - i0),
                "elapsed_s": w1 - w0,
                "tick_ms": common.summary(d, ("n", "p50", "p99", "max"), scale=1e3),
                "period_ms": common.summary(np.diff(s), ("p50", "p99", "max"), scale=1e3),
                "tracking_rate_hz": http.get("/api/v1/tracking", headers=headers).json()["rate_hz"],
                **extra(),
            }

        window("no client")
        client = RecordingClient(HOST, port)
        while not client.latest("TRANSFORM", "ToolTipToCamera"):
            time.sleep(0.01)
        n0 = len(client.messages("TRANSFORM", "ToolTipToCamera"))
        window(
            "reading client", lambda: {"tooltip_transforms": len(client.messages("TRANSFORM", "ToolTipToCamera")) - n0}
        )
        client.stop()
        slow = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        slow.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.connect((HOST, port))
        stop_reading = threading.Event()

        def trickle() -> None:  # 2 kB every 0.5 s: a third of the stream, never "stalled" (5 s)
            while not stop_reading.wait(0.5):
                try:
                    slow.recv(2048)
                except OSError:
                    return

        reader = threading.Thread(target=trickle, daemon=True)
        reader.start()
        # Measured once its buffers are full and the bridge drops (the kernel's take some seconds at ~12 kB/s).
        fill = time.monotonic()
        while http.get("/api/v1/igtl", headers=headers).json()["send_dropped"] == 0 and time.monotonic() < fill + 120:
            time.sleep(0.1)
        before = http.get("/api/v1/igtl", headers=headers).json()["send_dropped"]
        window(
            "slow client",
            lambda: {
                "send_dropped": http.get("/api/v1/igtl", headers=headers).json()["send_dropped"] - before,
                "still_connected": http.get("/api/v1/igtl", headers=headers).json()["client_connected"],
            },
        )
        stop_reading.set()
        slow.close()
        status = http.get("/api/v1/igtl", headers=headers).json()
        rt._step = step

    base = phases["no client"]
    for name, ph in phases.items():
        ph["p99_ratio_to_no_client"] = ph["tick_ms"]["p99_ms"] / base["tick_ms"]["p99_ms"]
        ph["period_p99_ratio_to_no_client"] = ph["period_ms"]["p99_ms"] / base["period_ms"]["p99_ms"]
    reading = phases["reading client"]
    reading["tooltip_rate_hz"] = reading["tooltip_transforms"] / reading["elapsed_s"]
    rate_ratio = reading["tooltip_rate_hz"] / reading["tracking_rate_hz"]
    res = {
        "machine": common.machine_info(),
        "source": common.source_info("app"),
        "when": common.utc_stamp(),
        "seconds_per_phase": seconds,
        "track_hz": TRACK_HZ,
        "tick_hz": settings.tick_hz,
        "phases": phases,
        "tooltip_rate_over_tracking_rate": rate_ratio,
        "bridge_status": status,
    }
    rows = [
        (
            name,
            ph["ticks"],
            f"{ph['tick_ms']['p50_ms']:.2f}",
            f"{ph['tick_ms']['p99_ms']:.2f}",
            f"{ph['p99_ratio_to_no_client']:.2f}",
            f"{ph['period_ms']['p99_ms']:.1f}",
            f"{ph['period_ms']['max_ms']:.1f}",
            ph.get("tooltip_transforms", ph.get("send_dropped", "")),
        )
        for name, ph in phases.items()
    ]
    md = "\n".join(
        [
            "# OpenIGTLink bridge: stream rate and the supervisor's tick",
            "",
            f"{res['when']}, {res['machine']['processor']} ({res['machine']['nproc']} cores);"
            " `python benchmarks/bench_igtl.py`"
            f" ({seconds:g} s per phase, real time: tracking {TRACK_HZ:g} Hz, ticks {settings.tick_hz:g} Hz).",
            "",
            f"**ToolTipToCamera rate / tracking rate** (reading client): {rate_ratio:.3f} "
            f"({reading['tooltip_rate_hz']:.1f} Hz received; the tracking's {reading['tracking_rate_hz']:.1f} Hz"
            " over its last 10 s, GET /tracking).",
            "",
            common.md_table(
                (
                    "phase",
                    "ticks",
                    "tick p50 ms",
                    "tick p99 ms",
                    "p99 / no client",
                    "period p99 ms",
                    "period max ms",
                    "transforms / send-dropped",
                ),
                rows,
            ),
            "",
            "The tick is timed around `Runtime._step` in the tick thread; the period is the time between "
            "two ticks' starts (50 Hz: 20 ms). The bridge runs in its own thread and only reads the runtime, "
            "so the ratios show what its CPU (and the GIL) cost the tick on this machine; the reading client "
            "(pyigtl's, which polls its socket every 10 ms) runs in the same process here, so its share is "
            "counted too. A p99 under 2 ms is a few ticks of 1000: read the ratios of one run, not across runs.",
            "",
        ]
    )
    print(md)
    common.write_results(common.results_dir(args.output, args.quick), "igtl", md, common.to_jsonable(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
