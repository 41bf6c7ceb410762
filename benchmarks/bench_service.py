"""Benchmark of the running service: GET /mode throughput, e-stop → event latency, capture round trip.

Starts the real ``hybridcal serve --sim`` on loopback (free ports, a fresh data folder, tokens from
``hybridcal token create``) and measures it from outside, over HTTP and the WebSocket:

1. Throughput and latency of ``GET /api/v1/mode`` (bearer token, supervisor status with its guards)
   at 50 concurrent keep-alive connections, against ``GET /api/v1/health`` (no auth, no supervisor)
   measured in the same run: the framework's own cost. The two alternate, in two rounds each.
2. ``POST /api/v1/mode/estop`` → the ``mode`` event (``fault``) arriving on the WebSocket
   ``/api/v1/events?token=…``, ≥ 200 times with reset (technician) and acknowledge in between,
   idle and under the GET /mode load of 1.
3. A capture round trip on the simulator: ``POST /mode {calibrating}`` (surgeon), then
   ``POST /calibrations/{id}/capture`` × 10, split by the ``capture`` events (moving, measuring,
   stored) into planning, robot motion, measurement + storage, and the answer.

The load generator is a minimal HTTP/1.1 keep-alive client on plain asyncio streams, in its own
process; it shares the machine's two cores with the server (and its tracking process), and its
CPU time is reported next to the server's. It is measured against ``httpx.AsyncClient`` on
/health in the same run (client CPU per request).

    python benchmarks/bench_service.py [--duration 15] [--estops 200] [--captures 10] [--quick] [--output DIR]

The full run writes ``benchmarks/results/service.md`` and ``service.json``; ``--quick`` (short
phases, a smoke check) writes nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # `app` for the in-process part
HOST = "127.0.0.1"
_SCRIPT = Path(sys.executable).with_name("hybridcal")
HYBRIDCAL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "app.cli"]
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}

# Targets of the issue.
MODE_RPS = 1000.0  # GET /mode, 50 clients, this 2-core machine
ESTOP_P99_MS = 50.0  # e-stop → mode event on the WebSocket

CONCURRENCY = 50
CLK_TCK = os.sysconf("SC_CLK_TCK")


# ------------------------------------------------------------------------------ a raw HTTP client
class RawHTTP:
    """One keep-alive HTTP/1.1 connection on asyncio streams: ~10× less client CPU than httpx."""

    def __init__(self, host: str, port: int):
        self.host, self.port = host, port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def connect(self) -> RawHTTP:
        self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        return self

    @staticmethod
    def build(method: str, path: str, host: str, token: str | None = None, body: dict | None = None) -> bytes:
        head = f"{method} {path} HTTP/1.1\r\nHost: {host}\r\n"
        if token:
            head += f"Authorization: Bearer {token}\r\n"
        data = b"" if body is None else json.dumps(body).encode()
        if body is not None or method == "POST":
            head += f"Content-Type: application/json\r\nContent-Length: {len(data)}\r\n"
        return (head + "\r\n").encode() + data

    async def send(self, request: bytes) -> tuple[int, bytes]:
        self.writer.write(request)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        low = head.lower()
        i = low.find(b"content-length:")
        n = int(low[i + 15 : low.index(b"\r\n", i)]) if i >= 0 else 0
        body = await self.reader.readexactly(n) if n else b""
        return status, body

    async def request(
        self, method: str, path: str, token: str | None = None, body: dict | None = None
    ) -> tuple[int, dict]:
        status, data = await self.send(self.build(method, path, f"{self.host}:{self.port}", token, body))
        return status, (json.loads(data) if data else {})

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(Exception):
                await self.writer.wait_closed()


# --------------------------------------------------------------------------- the load generator
async def _load(host, port, path, token, concurrency, duration_s, warmup_s, stop, client) -> dict:
    t_start = time.perf_counter()
    t_measure, t_end = t_start + warmup_s, t_start + warmup_s + duration_s
    lat: list[float] = []
    statuses: dict[int, int] = {}
    errors: list[str] = []
    measured = [0]

    async def raw_conn():
        c = await RawHTTP(host, port).connect()
        req = RawHTTP.build("GET", path, f"{host}:{port}", token)
        try:
            while True:
                t0 = time.perf_counter()
                if t0 >= t_end or stop.is_set():
                    return
                status, _ = await c.send(req)
                t1 = time.perf_counter()
                if t0 >= t_measure:
                    lat.append(t1 - t0)
                    statuses[status] = statuses.get(status, 0) + 1
        except (OSError, asyncio.IncompleteReadError) as exc:
            errors.append(type(exc).__name__)
        finally:
            await c.close()

    async def httpx_conns():
        import httpx

        headers = {"Authorization": f"Bearer {token}"} if token else {}
        limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
        async with httpx.AsyncClient(base_url=f"http://{host}:{port}", limits=limits, headers=headers) as c:

            async def one():
                while True:
                    t0 = time.perf_counter()
                    if t0 >= t_end or stop.is_set():
                        return
                    r = await c.get(path)
                    t1 = time.perf_counter()
                    if t0 >= t_measure:
                        lat.append(t1 - t0)
                        statuses[r.status_code] = statuses.get(r.status_code, 0) + 1

            await asyncio.gather(*(one() for _ in range(concurrency)))

    async def cpu_at_measure():
        await asyncio.sleep(max(t_measure - time.perf_counter(), 0.0))
        measured[0] = time.process_time()

    cpu_task = asyncio.ensure_future(cpu_at_measure())
    if client == "raw":
        await asyncio.gather(*(raw_conn() for _ in range(concurrency)))
    else:
        await httpx_conns()
    t_done = time.perf_counter()
    await cpu_task
    window = max(min(t_done, t_end) - t_measure, 1e-9)
    return {
        "path": path,
        "client": client,
        "concurrency": concurrency,
        "window_s": window,
        "requests": len(lat),
        "latencies_s": lat,
        "statuses": statuses,
        "errors": errors,
        "client_cpu_s": time.process_time() - measured[0],
    }


def load_worker(host, port, path, token, concurrency, duration_s, warmup_s, stop, conn, client="raw") -> None:
    """The load generator's process: run, send the result back through ``conn``."""
    res = asyncio.run(_load(host, port, path, token, concurrency, duration_s, warmup_s, stop, client))
    conn.send(res)
    conn.close()


class Load:
    """A load generator process against one path (started now, result on ``result()``)."""

    def __init__(self, port, path, token, *, duration_s, warmup_s, concurrency=CONCURRENCY, client="raw"):
        ctx = mp.get_context("spawn")
        self.stop = ctx.Event()
        self._parent, child = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(
            target=load_worker,
            args=(HOST, port, path, token, concurrency, duration_s, warmup_s, self.stop, child, client),
            daemon=True,
        )
        self.proc.start()
        child.close()

    def result(self, timeout: float = 600.0) -> dict:
        if not self._parent.poll(timeout):
            raise RuntimeError("the load generator did not report")
        res = self._parent.recv()
        self.proc.join(10)
        return res

    def finish(self) -> dict:
        self.stop.set()
        return self.result()


# ------------------------------------------------------------------------------------- the server
class Server:
    def __init__(self, data_dir: Path, extra_path: str | None = None):
        self.data_dir = data_dir
        env = dict(ENV)
        if extra_path:  # e.g. httptools + uvloop installed elsewhere: uvicorn picks them up when importable
            env["PYTHONPATH"] = os.pathsep.join(p for p in (extra_path, env.get("PYTHONPATH")) if p)
        self.port, self.viewer_port = common.free_port(HOST), common.free_port(HOST)
        self.log = open(data_dir / "server.log", "wb")
        self.proc = subprocess.Popen(
            [*HYBRIDCAL, "serve", "--sim", "--port", str(self.port), "--viewer-port", str(self.viewer_port)]
            + ["--data-dir", str(data_dir)],
            env=env,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def wait_ready(self, timeout: float = 120.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited: {(self.data_dir / 'server.log').read_text()}")
            try:
                if httpx.get(f"http://{HOST}:{self.port}/api/v1/health", timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError("the server did not answer /health in time")

    def token(self, role: str) -> str:
        out = subprocess.run(
            [*HYBRIDCAL, "token", "create", "--role", role, "--label", f"bench-{role}"]
            + ["--data-dir", str(self.data_dir)],
            env=ENV,
            capture_output=True,
            text=True,
            check=True,
        )
        return out.stdout.strip()

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system) of the server process and of the rest of its process group."""
        out = {"server": 0.0, "children": 0.0}
        for d in Path("/proc").iterdir():
            if not d.name.isdigit():
                continue
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[2]) != self.proc.pid:  # field 5: the process group
                continue
            sec = (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14, 15: utime, stime
            out["server" if int(d.name) == self.proc.pid else "children"] += sec
        return out

    def stop(self) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        time.sleep(0.5)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # what is left of the group (the tracking worker)
        self.log.close()

    def log_problems(self) -> dict:
        """Tracebacks and error lines in the server's output (it logs at warning level)."""
        text = (self.data_dir / "server.log").read_text(errors="replace")
        lines = text.splitlines()
        bad = [ln for ln in lines if "Traceback" in ln or "ERROR" in ln or "Exception" in ln]
        return {"tracebacks": text.count("Traceback"), "error_lines": len(bad), "first": bad[:5]}


# ------------------------------------------------------------------------------------- statistics
def summary_ms(values_s: list[float]) -> dict:
    """n, p50, p90, p99, max, mean (ms) of durations in s; None for each but n when there are none."""
    return common.summary(values_s, scale=1e3)


def machine_busy_seconds() -> float:
    """CPU seconds all processes of the machine have used (the ``cpu`` line of /proc/stat)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return (v[0] + v[1] + v[2] + v[5] + v[6] + (v[7] if len(v) > 7 else 0)) / CLK_TCK  # all but idle, iowait


def other_cpu(srv: Server, fn, *args):
    """``fn(*args)`` and the share of a core the rest of the machine used meanwhile (not the server, its
    group, this process, nor a load generator whose ``client_cpu_s`` the result reports)."""
    cpu0, busy0, p0, t0 = srv.cpu_seconds(), machine_busy_seconds(), time.process_time(), time.perf_counter()
    out = fn(*args)
    cpu1, busy1, p1, t1 = srv.cpu_seconds(), machine_busy_seconds(), time.process_time(), time.perf_counter()
    load_cpu = out[1].get("client_cpu_s", 0.0) if isinstance(out, tuple) else 0.0
    ours = sum(cpu1.values()) - sum(cpu0.values()) + (p1 - p0) + load_cpu
    return out, max(busy1 - busy0 - ours, 0.0) / (t1 - t0)


def wait_quiet(srv: Server, max_other: float, timeout_s: float = 90.0, window_s: float = 2.0) -> float:
    """Wait (up to ``timeout_s``) until the rest of the machine uses at most ``max_other`` of a core."""
    deadline = time.monotonic() + timeout_s
    while True:
        _, other = other_cpu(srv, time.sleep, window_s)
        if other <= max_other or time.monotonic() > deadline:
            return other


def throughput_phase(srv: Server, path: str, token: str | None, duration_s: float, warmup_s: float, client="raw"):
    cpu0, busy0, t0 = srv.cpu_seconds(), machine_busy_seconds(), time.perf_counter()
    load = Load(srv.port, path, token, duration_s=duration_s, warmup_s=warmup_s, client=client)
    res = load.result()
    cpu1, busy1, t1 = srv.cpu_seconds(), machine_busy_seconds(), time.perf_counter()
    total = warmup_s + duration_s
    out = {k: v for k, v in res.items() if k != "latencies_s"}
    out["rps"] = res["requests"] / res["window_s"]
    out["latency"] = summary_ms(res["latencies_s"])
    out["client_cpu_us_per_request"] = res["client_cpu_s"] / max(res["requests"], 1) * 1e6
    out["client_cpu_share"] = res["client_cpu_s"] / res["window_s"]
    # Server CPU over warm-up + window (the /proc counters cannot be read at the window's start).
    out["server_cpu_share"] = (cpu1["server"] - cpu0["server"]) / total
    out["tracking_cpu_share"] = (cpu1["children"] - cpu0["children"]) / total
    # Everything else on the machine (other sessions' work; the load generator's start-up and warm-up):
    ours = sum(cpu1.values()) - sum(cpu0.values()) + res["client_cpu_s"]
    out["other_cpu_share"] = max(busy1 - busy0 - ours, 0.0) / (t1 - t0)
    out["_latencies_s"] = res["latencies_s"]
    return out


def merge_rounds(rounds: list[dict]) -> dict:
    lat = [x for r in rounds for x in r["_latencies_s"]]
    n, w = sum(r["requests"] for r in rounds), sum(r["window_s"] for r in rounds)
    statuses: dict[str, int] = {}
    for r in rounds:
        for k, v in r["statuses"].items():
            statuses[str(k)] = statuses.get(str(k), 0) + v
    return {
        "path": rounds[0]["path"],
        "requests": n,
        "window_s": w,
        "rps": n / w,
        "rps_rounds": [r["rps"] for r in rounds],
        "latency": summary_ms(lat),
        "statuses": statuses,
        "errors": sum(len(r["errors"]) for r in rounds),
        "client_cpu_share": sum(r["client_cpu_s"] for r in rounds) / w,
        "client_cpu_us_per_request": sum(r["client_cpu_s"] for r in rounds) / max(n, 1) * 1e6,
        "server_cpu_share": sum(r["server_cpu_share"] for r in rounds) / len(rounds),
        "tracking_cpu_share": sum(r["tracking_cpu_share"] for r in rounds) / len(rounds),
        "other_cpu_share": sum(r["other_cpu_share"] for r in rounds) / len(rounds),
    }


# ------------------------------------------------------------------------------ WebSocket helpers
class Events:
    """The WebSocket /api/v1/events: every message with the time it arrived (perf_counter, wall)."""

    def __init__(self, port: int, token: str):
        self.url = f"ws://{HOST}:{port}/api/v1/events?token={token}"
        self.queue: asyncio.Queue = asyncio.Queue()
        self.counts: dict[str, int] = {}

    async def __aenter__(self) -> Events:
        from websockets.asyncio.client import connect

        self.ws = await connect(self.url, max_queue=None, open_timeout=30)
        hello = json.loads(await self.ws.recv())
        assert hello["type"] == "hello", hello
        self.task = asyncio.ensure_future(self._read())
        return self

    async def _read(self) -> None:
        async for raw in self.ws:
            t, wall = time.perf_counter(), time.time()
            msg = json.loads(raw)
            self.counts[msg["type"]] = self.counts.get(msg["type"], 0) + 1
            if msg["type"] in ("mode", "capture", "dropped"):
                self.queue.put_nowait((t, wall, msg))

    def drain(self) -> None:
        while not self.queue.empty():
            self.queue.get_nowait()

    async def wait_for(self, predicate, timeout: float = 30.0):
        deadline = time.perf_counter() + timeout
        while True:
            t, wall, msg = await asyncio.wait_for(self.queue.get(), max(deadline - time.perf_counter(), 0.001))
            if predicate(msg):
                return t, wall, msg

    async def __aexit__(self, *exc) -> None:
        self.task.cancel()
        with contextlib.suppress(BaseException):
            await self.task
        await self.ws.close()


# ------------------------------------------------------------------------------------- e-stops
async def estop_phase(srv: Server, tokens: dict, n: int) -> dict:
    """``n`` × (reset, acknowledge, then e-stop → the fault 'mode' event on the WebSocket)."""
    e2e, resp, server_part, delivery, lost = [], [], [], [], 0
    refusals: dict[str, int] = {}
    c = await RawHTTP(HOST, srv.port).connect()
    try:
        async with Events(srv.port, tokens["observer"]) as ev:
            for i in range(n):
                for _ in range(20):  # a reset can be refused while the state changes: try again
                    status, body = await c.request("POST", "/api/v1/mode/reset", tokens["technician"], {})
                    if status == 200 or "nothing to reset" in body.get("detail", ""):
                        break
                    refusals[body.get("detail", "")[:80]] = refusals.get(body.get("detail", "")[:80], 0) + 1
                await c.request("POST", "/api/v1/alarms/acknowledge", tokens["technician"])
                await asyncio.sleep(0.005)
                ev.drain()
                wall0, t0 = time.time(), time.perf_counter()
                status, body = await c.request("POST", "/api/v1/mode/estop", tokens["observer"], {"reason": f"#{i}"})
                t_resp = time.perf_counter()
                if status != 200 or body.get("mode") != "fault":
                    lost += 1
                try:
                    t1, _, msg = await ev.wait_for(lambda m: m["type"] == "mode" and m["mode"] == "fault", 10.0)
                except TimeoutError:
                    lost += 1
                    continue
                e2e.append(t1 - t0)
                resp.append(t_resp - t0)
                server_part.append(msg["time"] - wall0)  # the server published it (its clock: same machine)
                delivery.append((t1 - t0) - (msg["time"] - wall0))
            await c.request("POST", "/api/v1/mode/reset", tokens["technician"], {})
            await c.request("POST", "/api/v1/alarms/acknowledge", tokens["technician"])
            dropped = ev.counts.get("dropped", 0)
    finally:
        await c.close()
    return {
        "estops": n,
        "event": summary_ms(e2e),
        "response": summary_ms(resp),
        "to_publish": summary_ms(server_part),
        "publish_to_client": summary_ms(delivery),
        "lost": lost,
        "reset_refusals": refusals,
        "dropped_messages": dropped,
    }


def estop_under_load(srv: Server, tokens: dict, n: int, warmup_s: float) -> tuple[dict, dict]:
    load = Load(srv.port, "/api/v1/mode", tokens["observer"], duration_s=3600.0, warmup_s=warmup_s)
    time.sleep(warmup_s + 1.0)
    try:
        est = asyncio.run(estop_phase(srv, tokens, n))
    finally:
        res = load.finish()
    lat = res.pop("latencies_s")
    res["rps"] = res["requests"] / res["window_s"]
    res["latency"] = summary_ms(lat)
    return est, res


# ------------------------------------------------------------------------------------- capture
async def _why_calibrating_ended(c: RawHTTP, token: str) -> dict:
    """The last audit entry that took the robot out of calibrating: its event and pose age."""
    _, head = await c.request("GET", "/api/v1/audit?limit=1", token)
    _, tail = await c.request("GET", f"/api/v1/audit?offset={max(head['total'] - 50, 0)}&limit=50", token)
    for e in reversed(tail["entries"]):
        if e["from"] == "calibrating" and e["to"] != "calibrating":
            return {"left_by": e["event"], "pose_age_s": e["guards"].get("pose_age_s"), "to": e["to"]}
    return {}


async def capture_phase(srv: Server, tokens: dict, n: int) -> dict:
    c = await RawHTTP(HOST, srv.port).connect()
    rows, failures = [], []
    try:
        status, sess = await c.request("POST", "/api/v1/calibrations", tokens["technician"], {})
        assert status == 201, sess
        sid = sess["id"]
        async with Events(srv.port, tokens["observer"]) as ev:
            for i in range(n):
                for _ in range(100):  # calibrating needs fresh tracking: try again for a moment
                    status, body = await c.request("GET", "/api/v1/mode", tokens["observer"])
                    if body.get("mode") == "calibrating":
                        break
                    status, body = await c.request("POST", "/api/v1/mode", tokens["surgeon"], {"target": "calibrating"})
                    if status == 200:
                        break
                    await asyncio.sleep(0.1)
                ev.drain()
                t0 = time.perf_counter()
                status, body = await c.request("POST", f"/api/v1/calibrations/{sid}/capture", tokens["technician"], {})
                t_end = time.perf_counter()
                marks: dict[str, float] = {}
                with contextlib.suppress(TimeoutError):  # the last event may come after the answer
                    while "stored" not in marks and (status == 201 or not ev.queue.empty()):
                        t, _, msg = await ev.wait_for(lambda m: m["type"] == "capture" and m.get("session") == sid, 2.0)
                        marks.setdefault(msg["state"], t)
                if status != 201:
                    failures.append(
                        {"capture": i, "status": status, "detail": str(body.get("detail"))[:200]}
                        | await _why_calibrating_ended(c, tokens["observer"])
                    )
                    continue
                row = {"total_s": t_end - t0}
                if {"moving", "measuring", "stored"} <= marks.keys():
                    row |= {
                        "planning_s": marks["moving"] - t0,
                        "motion_s": marks["measuring"] - marks["moving"],
                        "measure_store_s": marks["stored"] - marks["measuring"],
                        "answer_s": t_end - marks["stored"],
                    }
                rows.append(row)
        await c.request("POST", "/api/v1/mode", tokens["surgeon"], {"target": "standby"})
    finally:
        await c.close()

    def stats(key: str) -> dict:
        return common.summary([r[key] for r in rows if key in r], ("n", "median", "p90", "max"), unit="s")

    return {
        "captures": n,
        "stored": len(rows),
        "failures": failures,
        "parts": {k: stats(k) for k in ("total_s", "planning_s", "motion_s", "measure_store_s", "answer_s")},
    }


# ------------------------------------------------------------------------ a calibration in force
def put_calibration_in_force(srv: Server, tokens: dict) -> dict:
    """30 simulated poses (the simulator's own truth), solve, activate: the operating state, in which
    every GET /mode also predicts the platform from the joints (the consistency guard)."""
    import httpx

    from calib_core.formats import default_robot, default_robot_description
    from calib_core.simulate import SimulationConfig, simulate

    tech = {"Authorization": f"Bearer {tokens['technician']}"}
    poses = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=30)).measurements["poses"]
    with httpx.Client(base_url=f"http://{HOST}:{srv.port}", timeout=120, headers=tech) as c:
        sid = c.post("/api/v1/calibrations").json()["id"]
        for p in poses:
            c.post(f"/api/v1/calibrations/{sid}/poses", json=p).raise_for_status()
        c.post(f"/api/v1/calibrations/{sid}/solve").raise_for_status()
        r = c.post(f"/api/v1/calibrations/{sid}/activate")
        r.raise_for_status()
        return r.json()


# --------------------------------------------------------------------- our part, in the process
def component_costs(repeats: int = 2000) -> dict:
    """Median µs of the pieces of a GET /mode request in this process (no server, no load):
    the token lookup (SQLite query, and the token cache's hit), the supervisor's status with its
    guards (without and with a calibration in force), and the JSON of the answer."""
    import numpy as np

    from app.auth import TokenCache, authenticate, create_token
    from app.db import open_database
    from app.supervisor import CalibrationInForce, Supervisor, SupervisorConfig
    from calib_core.formats import default_robot
    from calib_core.simulate import SimulationConfig

    def median_us(fn: Callable[[], object]) -> float:
        """Median µs of ``repeats`` calls after one warm-up call, garbage collector paused."""
        fn()
        with common.gc_paused():
            ts = []
            for _ in range(repeats):
                t0 = time.perf_counter_ns()
                fn()
                ts.append(time.perf_counter_ns() - t0)
        return float(np.median(ts)) / 1e3

    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-service-db-") as tmp:
        db = open_database(f"sqlite:///{tmp}/x.sqlite3")
        token = create_token(db, "observer")
        cache = TokenCache(db)
        out["token: SQLite query (authenticate)"] = median_us(lambda: authenticate(db, token))
        out["token: cache hit (TokenCache.authenticate)"] = median_us(lambda: cache.authenticate(token))
        db.close()

    robot = default_robot()
    truth = SimulationConfig()
    sup = Supervisor(SupervisorConfig(tool_offset_mm=tuple(float(v) for v in robot.tool_point)), robot=robot)
    from calib_core.workspace import ViewLimits, sample_poses

    q, p = sample_poses(robot, 1, view=ViewLimits(), T_a=truth.T_a, T_b=truth.T_b, rng=np.random.default_rng(7))
    sup.observe_joints(q[0], p[0])
    sup.observe_pose(robot.forward(q[0], p[0], truth.T_a, truth.T_b), time.monotonic())
    out["supervisor status, no calibration in force"] = median_us(sup.status)
    sup.set_calibration(CalibrationInForce(truth.T_a, truth.T_b, sup.clock(), 0.05, "1"))
    out["supervisor status, calibration in force"] = median_us(sup.status)
    out["  of which the consistency guard (robot.forward)"] = median_us(sup._consistency_error)
    status = sup.status()
    out["JSON of the answer (json.dumps)"] = median_us(lambda: json.dumps(status))
    return out


# ---------------------------------------------------------------------------- py-spy (optional)
PROFILE_GROUPS = (  # (label, frames): a sample counts for the first group with one of its frames
    ("supervisor status and guards (get_mode → mode_status)", ("Runtime.mode_status",)),
    ("token lookup (require → TokenCache / SQLite)", ("TokenCache.authenticate", "authenticate")),
    ("FastAPI telemetry hooks (per request)", ("NativeTelemetry.enabled", "get_tracer_provider")),
    ("response serialisation (FastAPI, JSON)", ("serialize_response", "JSONResponse.render", "Response.render")),
    ("tick thread (supervisor at 50 Hz)", ("Runtime._tick_loop",)),
    ("viewer thread (viser scene at 10 Hz)", ("Viewer._loop",)),
    ("tracking receiver thread", ("TrackingProcess._receive",)),
    ("events to WebSocket subscribers", ("EventHub._deliver", "events")),
    ("thread-pool hops (anyio: dependency and endpoint)", ("run_sync_in_worker_thread", "WorkerThread.run")),
    ("FastAPI dependency solving (request parsing, require)", ("solve_dependencies",)),
    ("FastAPI / Starlette middleware and routing", ("FastAPI.__call__",)),
    ("HTTP protocol (uvicorn + h11)", ("H11Protocol.data_received", "RequestResponseCycle.send", "H11Protocol")),
    ("asyncio event loop (selector, scheduling)", ("BaseEventLoop._run_once",)),
)


def pyspy_profile(srv: Server, tokens: dict, pyspy: str, seconds: float, warmup_s: float) -> dict:
    """``py-spy record --gil`` of the server under the GET /mode load: where the GIL's time goes."""
    with tempfile.TemporaryDirectory(prefix="bench-service-pyspy-") as tmp:
        raw = Path(tmp) / "profile.txt"
        load = Load(srv.port, "/api/v1/mode", tokens["observer"], duration_s=3600.0, warmup_s=warmup_s)
        time.sleep(warmup_s + 1.0)
        rate = 200
        try:
            proc = subprocess.run(
                [pyspy, "record", "--pid", str(srv.proc.pid), "--duration", str(int(seconds)), "--rate", str(rate)]
                + ["--format", "raw", "--output", str(raw), "--gil", "--threads", "--nonblocking"],
                capture_output=True,
                text=True,
                timeout=seconds + 60,
            )
        finally:
            res = load.finish()
        if proc.returncode != 0 or not raw.exists():
            return {"error": (proc.stderr or proc.stdout).strip()[-300:]}
        groups: dict[str, int] = {label: 0 for label, _ in PROFILE_GROUPS}
        groups["other"] = 0
        others: dict[str, int] = {}
        threads: dict[str, int] = {}
        total = 0
        for line in raw.read_text().splitlines():
            stack, _, n = line.rpartition(" ")
            if not n.isdigit():
                continue
            count, frames = int(n), stack.split(";")
            total += count
            thread = frames[0].split(":", 1)[-1].strip().strip('"') if ":" in frames[0] else frames[0]
            threads[thread] = threads.get(thread, 0) + count
            names = {f.split(" (")[0] for f in frames[1:]}
            for label, keys in PROFILE_GROUPS:
                if any(k in names for k in keys):
                    groups[label] += count
                    break
            else:
                groups["other"] += count
                tail = " ← ".join(f.split(" (")[0] for f in reversed(frames[-3:]))
                others[tail] = others.get(tail, 0) + count
    requests = res["requests"] / res["window_s"] * seconds  # the load's rate over the profiled seconds
    gil_s = total / rate
    version = subprocess.run([pyspy, "--version"], capture_output=True, text=True).stdout.strip()
    return {
        "py_spy": version,
        "seconds": seconds,
        "rate_hz": rate,
        "samples": total,
        "gil_share": gil_s / seconds,
        "rps": res["requests"] / res["window_s"],
        "groups": {
            k: {"share": v / max(total, 1), "us_per_request": v / rate / requests * 1e6} for k, v in groups.items()
        },
        "threads": {k: v / max(total, 1) for k, v in sorted(threads.items(), key=lambda kv: -kv[1])},
        "other_top": {k: v / max(total, 1) for k, v in sorted(others.items(), key=lambda kv: -kv[1])[:8]},
    }


# ----------------------------------------------------------------------------------- environment
def machine_info(extra_path: str | None = None) -> dict:
    """The common record, the web stack's versions (as the server finds them), the load at the start."""
    versions = {}
    for pkg in ("fastapi", "starlette", "uvicorn", "h11", "httptools", "uvloop", "sqlalchemy", "httpx", "websockets"):
        found = list(metadata.distributions(name=pkg, path=[extra_path, *sys.path] if extra_path else sys.path))
        versions[pkg] = found[0].version if found else None
    return common.machine_info(packages=versions, loadavg_at_start=[round(x, 2) for x in os.getloadavg()])


# ------------------------------------------------------------------------------------- markdown
def f0(x) -> str:
    return "–" if x is None else f"{x:,.0f}"


def f1(x) -> str:
    return "–" if x is None else f"{x:,.1f}"


def f2(x) -> str:
    return "–" if x is None else f"{x:,.2f}"


THROUGHPUT_ROWS = (
    ("health", "GET /health (no auth, no supervisor)", "none"),
    ("mode", "GET /mode", "none"),
    ("health_cal", "GET /health (no auth, no supervisor)", "in force"),
    ("mode_cal", "GET /mode", "in force"),
)


def render_markdown(res: dict) -> str:
    m, src, cfg = res["machine"], res["source"], res["config"]
    pk = m["packages"]
    thr, est, cap, gen = res["throughput"], res["estop"], res["capture"], res["load_generator"]
    out = [
        "# Service benchmark: GET /mode throughput, e-stop → event latency, capture round trip\n",
        f"Generated by `python benchmarks/bench_service.py` on {res['generated']} in {res['elapsed_s']:.0f} s.\n",
        f"- Machine: nproc = {m['nproc']} ({m['processor']}, {m['platform']}), shared and noisy; "
        f"CPython {m['python']}; load average at the start {' / '.join(f'{x:.2f}' for x in m['loadavg_at_start'])}.",
        f"- Service: `hybridcal serve --sim` (uvicorn {pk['uvicorn']}, one worker, "
        f"{'httptools' if pk['httptools'] else 'h11 ' + str(pk['h11'])} HTTP parser, "
        f"{'uvloop' if pk['uvloop'] else 'asyncio'} event loop"
        f"{' from --server-path ' + cfg['server_path'] if cfg.get('server_path') else ''}; "
        f"FastAPI {pk['fastapi']}, Starlette {pk['starlette']}, SQLAlchemy {pk['sqlalchemy']}, SQLite in WAL) "
        "on 127.0.0.1 with a fresh data "
        "folder; the simulated robot and camera, the tracking process (30 Hz), the supervisor's ticks (50 Hz) "
        "and the 3D viewer running as in production.",
        f"- Code: commit {src['git_commit']}{' with app/ modified in the work tree' if src['app_modified'] else ''}, "
        f"sha256 of app/**/*.py {src['app_sha256']} at the start"
        + (
            " (app/ changed during the run; the server ran the start's code)"
            if src.get("app_changed_during_run")
            else ""
        )
        + ".",
        f"- Load generator: a minimal HTTP/1.1 keep-alive client on asyncio streams in its own process, "
        f"{cfg['concurrency']} connections, each sending its next request when the answer arrived (closed "
        "loop). It shares the 2 cores with the server and the tracking process; the CPU shares are in the "
        "table. Latency = request written → answer read, client side.\n",
        "## 1. Throughput at 50 concurrent clients\n",
        f"Per state of the robot, two rounds of {cfg['round_s']:.1f} s per endpoint (each after "
        f"{cfg['warmup_s']:.0f} s of warm-up), alternating /health and /mode. First with no calibration in force "
        "(the guards skip the kinematic consistency check), then with one in force (30 simulated poses solved "
        "and activated: the operating state, in which every status predicts the platform from the joints). "
        "CPU shares are of one core (100 % = one core busy), over warm-up + window; *other CPU* is the rest of the "
        "machine's busy time (other processes, e.g. another session's tests, and the load generator's start-up, "
        f"~10 %). Each round starts once the rest of the machine is quiet, and a round during which it took more "
        f"than {cfg['max_other_cpu'] * 100:.0f} % of a core is measured again (up to {cfg['retries']} times): "
        f"{len(res['discarded_rounds'])} rounds were discarded"
        + (
            " ("
            + ", ".join(
                f"{d['row']} {d['rps']:,.0f} req/s at {d['other'] * 100:.0f} %" for d in res["discarded_rounds"]
            )
            + ")"
            if res["discarded_rounds"]
            else ""
        )
        + ".\n",
    ]
    rows = []
    for key, label, cal in THROUGHPUT_ROWS:
        t = thr[key]
        lat = t["latency"]
        answers = ", ".join(f"{k}: {v}" for k, v in t["statuses"].items())
        rows.append(
            [
                label,
                cal,
                f0(t["requests"]),
                f0(t["rps"]),
                " / ".join(f0(x) for x in t["rps_rounds"]),
                f1(lat["p50_ms"]),
                f1(lat["p99_ms"]),
                f1(lat["max_ms"]),
                f"{t['server_cpu_share'] * 100:.0f} %",
                f"{t['client_cpu_share'] * 100:.0f} %",
                f"{t['tracking_cpu_share'] * 100:.0f} %",
                f"{t['other_cpu_share'] * 100:.0f} %",
                answers + (f"; errors {t['errors']}" if t["errors"] else ""),
            ]
        )
    header = ["endpoint", "calibration", "requests", "req/s", "req/s per round", "p50 (ms)", "p99 (ms)"]
    header += ["max (ms)", "server CPU", "client CPU", "tracking CPU", "other CPU", "answers"]
    out.append(common.md_table(header, rows) + "\n")
    ratios = []
    for mode_key, health_key, label in (("mode", "health", "no calibration"), ("mode_cal", "health_cal", "in force")):
        mo, he = thr[mode_key], thr[health_key]
        ratios.append(
            f"{label}: throughput {mo['rps'] / he['rps']:.2f}×, "
            f"p50 {mo['latency']['p50_ms'] / he['latency']['p50_ms']:.2f}×, "
            f"server time per request (1 / throughput) {1e6 / mo['rps']:,.0f} µs against {1e6 / he['rps']:,.0f} µs, "
            f"i.e. ~{1e6 / mo['rps'] - 1e6 / he['rps']:,.0f} µs ours"
        )
    out.append("**Ratio** /mode to /health of the same state — " + "; ".join(ratios) + ".\n")
    out.append(
        "Our part in this process, one call at a time, no load (medians of 2000 calls; under load each is slower, "
        "and the GIL is shared with the event loop and the other threads):\n"
    )
    out.append(
        common.md_table(["piece of a GET /mode", "median (µs)"], [[k, f1(v)] for k, v in res["components"].items()])
        + "\n"
    )
    prof = res.get("profile")
    if prof and "error" not in prof:
        out.append(
            f"Where the server's time goes under the GET /mode load (calibration in force): `{prof['py_spy']} record "
            f"--gil` for {prof['seconds']:.0f} s at {prof['rate_hz']} Hz ({prof['samples']:,} samples; the GIL was "
            f"held {prof['gil_share'] * 100:.0f} % of the time; {f0(prof['rps'])} req/s while sampled). "
            "A sample counts for the first group, top to bottom, with one of its frames on the stack; "
            "µs per request = the group's GIL time / the requests served meanwhile. py-spy was installed "
            "by hand from PyPI (not a project dependency; `--py-spy PATH`); its sampling costs the server "
            "some CPU.\n"
        )
        rows = [[k, f"{v['share'] * 100:.1f} %", f0(v["us_per_request"])] for k, v in prof["groups"].items()]
        out.append(common.md_table(["where (GIL held)", "share", "µs per request"], rows) + "\n")
        out.append(
            "*other*: samples whose stack py-spy could not unwind to its thread's root (nearly all framework frames: "
            "uvicorn, Starlette, anyio). "
            "Threads holding the GIL: "
            + ", ".join(f"{k} {v * 100:.0f} %" for k, v in list(prof["threads"].items())[:6])
            + ".\n"
        )
    elif prof:
        out.append(f"py-spy profile not taken: {prof['error']}\n")
    out.append(
        f"Load generator cost (on /health, {gen['window_s']:.0f} s each, same server): the raw client "
        f"{f0(gen['raw']['client_cpu_us_per_request'])} µs of client CPU per request ({f0(gen['raw']['rps'])} req/s), "
        f"`httpx.AsyncClient` (one client, 50 pooled connections) {f0(gen['httpx']['client_cpu_us_per_request'])} µs "
        f"({f0(gen['httpx']['rps'])} req/s): with httpx the client, not the server, would be the bottleneck. Faster "
        "generators (wrk, oha, h2load) are not in the venv; aiohttp or pycurl from PyPI would also do; the raw client "
        "needs nothing beyond the standard library.\n"
    )

    out.append("## 2. E-stop → mode event on the WebSocket\n")
    out.append(
        f"{cfg['estops']} e-stops per scenario (calibration in force), each after a reset (technician) and an "
        "acknowledgement; one keep-alive connection for the requests and one WebSocket (observer token) for the "
        "events. *event*: `POST /mode/estop` written → the `mode` event (`fault`) read from the WebSocket; *answer*: "
        "→ the HTTP answer (mode fault) read; *to publish*: → the event's own `time` (the server's clock when it "
        "published; same machine); *delivery*: event minus to publish (event loop, WebSocket, client). Under load: "
        "the GET /mode load of section 1 (50 connections) all along.\n"
    )
    rows = []
    for key, label in (("idle", "idle"), ("load", "under GET /mode load")):
        e = est[key]
        for part, plabel in (
            ("event", "event"),
            ("response", "answer"),
            ("to_publish", "to publish"),
            ("publish_to_client", "delivery"),
        ):
            s = e[part]
            first = label if part == "event" else ""
            rows.append([first, plabel, f0(s["n"]), f1(s["p50_ms"]), f1(s["p90_ms"]), f1(s["p99_ms"]), f1(s["max_ms"])])
    out.append(
        common.md_table(["scenario", "span", "e-stops", "p50 (ms)", "p90 (ms)", "p99 (ms)", "max (ms)"], rows) + "\n"
    )
    lo, lg, idle = est["load"], est["load_generator"], est["idle"]
    out.append(
        f"E-stops without a fault answer or event: idle {idle['lost']}, under load {lo['lost']}. The GET /mode load "
        f"meanwhile: {f0(lg['rps'])} req/s, p50 {f1(lg['latency']['p50_ms'])} ms, "
        f"p99 {f1(lg['latency']['p99_ms'])} ms. "
        f"WebSocket messages the server dropped: idle {idle['dropped_messages']}, under load {lo['dropped_messages']}. "
        f"Other processes' CPU meanwhile (of one core): idle {idle['other_cpu_share'] * 100:.0f} %, "
        f"under load {lo['other_cpu_share'] * 100:.0f} %. "
        f"Ratio under load / idle (event): p50 {lo['event']['p50_ms'] / idle['event']['p50_ms']:.1f}×, p99 "
        f"{lo['event']['p99_ms'] / idle['event']['p99_ms']:.1f}×. Under load the e-stop waits in line with the 50 "
        "GET /mode connections for the event loop (to be read, and for the event and the answer to be written) and, "
        "as a sync endpoint (at this commit), for a thread of the pool.\n"
    )

    out.append("## 3. Capture round trip on the simulator\n")
    out.append(
        f"`POST /mode {{target: calibrating}}` (surgeon), then `POST /calibrations/{{id}}/capture` × {cap['captures']} "
        "(technician, empty body: the suggested next pose) on a new session, no other load. Parts from the `capture` "
        "events as the client received them: *planning* (request → `moving`: the D-optimal next pose, reachable with "
        "the board in view), *robot motion* (`moving` → `measuring`: the simulated joints at 1.2 rad/s, 50 mm/s), "
        "*measure + store* (`measuring` → `stored`: grab a stereo pair, measure it, write the images and the pose), "
        "*answer* (`stored` → the HTTP answer; negative when the answer arrived before the event).\n"
    )
    rows = []
    for k, label in (
        ("total_s", "round trip"),
        ("planning_s", "planning"),
        ("motion_s", "robot motion"),
        ("measure_store_s", "measure + store"),
        ("answer_s", "answer"),
    ):
        s = cap["parts"][k]
        rows.append([label, f0(s["n"]), f2(s["median_s"]), f2(s["p90_s"]), f2(s["max_s"])])
    out.append(common.md_table(["part", "captures", "median (s)", "p90 (s)", "max (s)"], rows) + "\n")
    if cap["failures"]:
        out.append(
            f"Captures interrupted: {len(cap['failures'])} of {cap['captures']} — "
            + "; ".join(
                f"#{f['capture']}: {f['status']} {f['detail']}"
                + (f" (left by {f['left_by']}, pose age {f['pose_age_s'] * 1e3:.0f} ms)" if f.get("pose_age_s") else "")
                for f in cap["failures"][:5]
            )
            + ". The tracked pose is stale beyond 100 ms (`max_pose_age_s`); the tracker runs at 30 Hz.\n"
        )
    else:
        out.append(f"All {cap['stored']} captures stored.\n")
    out.append(f"Other processes' CPU meanwhile: {cap['other_cpu_share'] * 100:.0f} % of one core.\n")

    log = res["server_log"]
    out.append(
        f"Server output over the whole run: {log['tracebacks']} tracebacks, {log['error_lines']} error lines"
        + (": " + " | ".join(f"`{x[:160]}`" for x in log["first"]) if log["first"] else "")
        + ".\n"
    )
    out.append("## Targets\n")
    t = res["targets"]
    rows = [
        [
            f"GET /mode ≥ {MODE_RPS:,.0f} req/s (50 clients), no calibration in force",
            f"{f0(thr['mode']['rps'])} req/s",
            common.verdict(t["mode_rps"]),
        ],
        [
            f"GET /mode ≥ {MODE_RPS:,.0f} req/s (50 clients), calibration in force",
            f"{f0(thr['mode_cal']['rps'])} req/s",
            common.verdict(t["mode_cal_rps"]),
        ],
        [
            f"e-stop → event p99 ≤ {ESTOP_P99_MS:.0f} ms, idle",
            f"{f1(idle['event']['p99_ms'])} ms",
            common.verdict(t["estop_idle"]),
        ],
        [
            f"e-stop → event p99 ≤ {ESTOP_P99_MS:.0f} ms, under GET /mode load",
            f"{f1(lo['event']['p99_ms'])} ms",
            common.verdict(t["estop_load"]),
        ],
    ]
    out.append(common.md_table(["target", "measured", "result"], rows) + "\n")
    return "\n".join(out)


# ----------------------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0, help="measured seconds per endpoint and state")
    ap.add_argument("--warmup", type=float, default=2.0, help="warm-up seconds before each measured window")
    ap.add_argument("--estops", type=int, default=200, help="e-stops per scenario")
    ap.add_argument("--captures", type=int, default=10)
    ap.add_argument("--py-spy", dest="pyspy", default=None, help="py-spy executable: profile the server under load")
    ap.add_argument(
        "--max-other-cpu",
        type=float,
        default=0.25,
        help="a throughput round during which other processes used more of a core than this is measured again",
    )
    ap.add_argument("--retries", type=int, default=3, help="re-measurements of a round on a busy machine")
    ap.add_argument("--server-path", default=None, help="a folder put first on the server's PYTHONPATH")
    ap.add_argument("--quick", action="store_true", help="short phases (a smoke check); writes nothing by default")
    ap.add_argument("--output", type=Path, default=None, help="directory for service.md/.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.duration, args.warmup, args.estops, args.captures = 3.0, 1.0, 20, 2
    out_dir = common.results_dir(args.output, args.quick)

    t_start = time.perf_counter()
    machine = machine_info(args.server_path)
    source = common.source_info("app")  # the code the server runs (read again at the end)
    components = component_costs(300 if args.quick else 2000)
    print("in-process:", {k: round(v, 1) for k, v in components.items()}, flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-service-") as tmp:
        srv = Server(Path(tmp), args.server_path)
        try:
            srv.wait_ready()
            tokens = {r: srv.token(r) for r in ("observer", "technician", "surgeon")}
            print(f"server up on {HOST}:{srv.port}", flush=True)

            round_s = args.duration / 2
            rounds: dict[str, list[dict]] = {key: [] for key, _, _ in THROUGHPUT_ROWS}
            activation = None
            discarded: list[dict] = []
            for suffix in ("", "_cal"):
                if suffix:
                    activation = put_calibration_in_force(srv, tokens)
                    print(f"calibration in force: {activation}", flush=True)
                for _ in range(2):
                    for key, path, tok in (("health", "/api/v1/health", None), ("mode", "/api/v1/mode", "observer")):
                        for attempt in range(args.retries + 1):
                            wait_quiet(srv, args.max_other_cpu)
                            r = throughput_phase(srv, path, tokens.get(tok) if tok else None, round_s, args.warmup)
                            busy = r["other_cpu_share"] > args.max_other_cpu
                            print(
                                f"{path}{suffix}: {r['rps']:,.0f} req/s, p99 {r['latency']['p99_ms']:.1f} ms, "
                                f"other CPU {r['other_cpu_share'] * 100:.0f} %{' (discarded)' if busy else ''}",
                                flush=True,
                            )
                            if not busy or attempt == args.retries:
                                break
                            discarded.append({"row": key + suffix, "rps": r["rps"], "other": r["other_cpu_share"]})
                        rounds[key + suffix].append(r)
            throughput = {k: merge_rounds(v) for k, v in rounds.items()}

            gen_s = min(5.0, args.duration / 3)
            gen: dict = {"window_s": gen_s}
            for client in ("raw", "httpx"):
                r = throughput_phase(srv, "/api/v1/health", None, gen_s, args.warmup, client=client)
                gen[client] = {k: v for k, v in r.items() if not k.startswith("_")}
                print(f"load generator {client}: {r['client_cpu_us_per_request']:.0f} µs CPU/request", flush=True)

            profile = None
            if args.pyspy:
                profile = pyspy_profile(srv, tokens, args.pyspy, 5.0 if args.quick else 15.0, args.warmup)
                print(f"py-spy: {profile.get('error') or 'done'}", flush=True)

            wait_quiet(srv, args.max_other_cpu)
            idle, idle["other_cpu_share"] = other_cpu(srv, lambda: asyncio.run(estop_phase(srv, tokens, args.estops)))
            print(f"e-stop idle: p99 {idle['event']['p99_ms']:.1f} ms", flush=True)
            wait_quiet(srv, args.max_other_cpu)
            (loaded, load_res), share = other_cpu(srv, estop_under_load, srv, tokens, args.estops, args.warmup)
            loaded["other_cpu_share"] = share
            print(f"e-stop under load: p99 {loaded['event']['p99_ms']:.1f} ms", flush=True)
            wait_quiet(srv, args.max_other_cpu)
            capture, capture["other_cpu_share"] = other_cpu(
                srv, lambda: asyncio.run(capture_phase(srv, tokens, args.captures))
            )
            print(f"capture: median {capture['parts']['total_s']['median_s']} s", flush=True)
        finally:
            srv.stop()
        problems = srv.log_problems()

    res = {
        "generated": common.utc_stamp(),
        "elapsed_s": time.perf_counter() - t_start,
        "machine": machine,
        "source": source | {"app_changed_during_run": common.source_digest("app") != source["app_sha256"]},
        "config": {
            "concurrency": CONCURRENCY,
            "duration_s": args.duration,
            "round_s": args.duration / 2,
            "warmup_s": args.warmup,
            "estops": args.estops,
            "captures": args.captures,
            "quick": args.quick,
            "server_path": args.server_path,
            "max_other_cpu": args.max_other_cpu,
            "retries": args.retries,
        },
        "discarded_rounds": discarded,
        "components": components,
        "activation": activation,
        "throughput": throughput,
        "load_generator": gen,
        "profile": profile,
        "estop": {"idle": idle, "load": loaded, "load_generator": load_res},
        "capture": capture,
        "server_log": problems,
    }
    res["targets"] = {
        "mode_rps": throughput["mode"]["rps"] >= MODE_RPS,
        "mode_cal_rps": throughput["mode_cal"]["rps"] >= MODE_RPS,
        "estop_idle": (idle["event"]["p99_ms"] or 1e9) <= ESTOP_P99_MS and idle["lost"] == 0,
        "estop_load": (loaded["event"]["p99_ms"] or 1e9) <= ESTOP_P99_MS and loaded["lost"] == 0,
    }
    md = render_markdown(res)
    print(md)
    common.write_results(out_dir, "service", md, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
