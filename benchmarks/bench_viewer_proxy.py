"""Benchmark of the ``/viewer/`` proxy (app/viewer/proxy.py) against viser's own loopback server:
the page, the WebSocket's first scene message, the steady scene stream, and the client → server
filter's cost per message (ratios proxied / direct, in the same run).

One real ``hybridcal serve --sim`` process (tests/e2e/process/process_support.py: its own process
group, loopback ports); tokens by ``hybridcal token create`` (an observer views, a surgeon moves the
robot). Direct and proxied repetitions alternate (which goes first alternates too), so that both
see the same machine; each figure is a median and a p90 over ``--reps`` repetitions:

1. the page: ``GET /`` from viser vs ``GET /viewer/`` with ``Authorization: Bearer``, and the
   dashboard's way, a ticket (``POST /api/v1/tickets``, not timed: the dashboard fetches it before
   it sets the iframe's URL) exchanged on ``GET /viewer/?ticket=`` (303 + cookie) and the page
   loaded with the cookie (timed from the first request to the page's last byte). One keep-alive
   httpx client each (as a browser keeps its connection), gzip accepted (as a browser); the body
   read to its end.
2. the WebSocket: connect (``websockets``, viser's subprotocol ``viser-v<version>``) → the first
   message viser sends (the scene's start), direct vs ``ws://…/viewer`` with the cookie; a fresh
   connection each time, closed after, 0.1 s between connections (not timed) for the close to
   reach viser.
3. the steady stream: one direct and one proxied client connected at once, the robot moving
   (``POST /mode/takeover`` → tele_surgical, a surgeon's teleoperation messages at 30 Hz), for
   ``--seconds``: viser's windows (and the scene messages in them) and bytes per second each, and
   each window's age on arrival (arrival minus the ``timestampSec`` viser writes into it: both are
   ``time.perf_counter()``, CLOCK_MONOTONIC, one clock for every process of the machine).
4. the filter: ``proxy.refusal(principal, data)`` (msgspec decode of the ``type`` + the role table)
   on the messages a client sends most (its camera, a panel change, a gizmo drag) and a refused
   one, timed over 10 000 calls a repetition with ``time.perf_counter_ns``, garbage collector off.

    python benchmarks/bench_viewer_proxy.py [--quick] [--reps N] [--seconds S] [--output DIR]

The full run writes ``benchmarks/results/viewer_proxy.md`` and ``viewer_proxy.json``; ``--quick``
(5 repetitions, 2 s) writes nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))

#: The targets (issue 13): proxied ≤ factor × direct + slack; the filter under a budget.
PAGE_TARGET = (2.0, 20.0)  # × direct, + ms
FIRST_MESSAGE_TARGET = (2.0, 10.0)  # × direct, + ms
FILTER_TARGET_US = 10.0
FILTER_CALLS = 10_000  # per repetition


def _stats(values_s: list[float]) -> dict:
    return common.summary(values_s, ("n", "p50", "p90", "max"), scale=1e3)


def _meets(proxied: dict, direct: dict, target: tuple[float, float], stat: str = "p50_ms") -> bool:
    """Whether ``proxied[stat] <= factor × direct[stat] + slack`` (ms)."""
    factor, slack = target
    return proxied[stat] <= factor * direct[stat] + slack


# ------------------------------------------------------------------------------------ 1. the page
def page_times(server, token: str, reps: int) -> dict:
    """Wall time (s) of one page load each way, ``reps`` each, alternating."""
    import httpx

    from app.tickets import ViewerSessions

    limits = dict(timeout=30.0, trust_env=False)
    direct = httpx.Client(base_url=f"http://127.0.0.1:{server.viewer_port}", **limits)
    bearer = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, **limits)
    cookie = httpx.Client(base_url=server.url, **limits)  # follows the 303 itself, keeps the cookie
    api = httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {token}"}, **limits)
    sizes: dict[str, int] = {}

    def get_direct() -> None:
        r = direct.get("/")
        assert r.status_code == 200, r.status_code
        sizes["direct"] = len(r.content)

    def get_bearer() -> None:
        r = bearer.get("/viewer/")
        assert r.status_code == 200, r.status_code
        sizes["bearer"] = len(r.content)

    def get_with_ticket(ticket: str) -> None:
        r = cookie.get(f"/viewer/?ticket={ticket}", follow_redirects=False)
        assert r.status_code == 303, (r.status_code, r.text)
        r = cookie.get("/viewer/" + r.headers["location"].removeprefix("./"))
        assert r.status_code == 200, r.status_code
        sizes["ticket"] = len(r.content)

    def ticket() -> str:
        r = api.post("/api/v1/tickets", json={"purpose": "viewer"})
        assert r.status_code == 201, r.text
        return r.json()["ticket"]

    for _ in range(3):  # warm-up: connections, the proxy's first httpx client, caches
        get_direct(), get_bearer(), get_with_ticket(ticket())
    out: dict[str, list[float]] = {"direct": [], "bearer": [], "ticket": []}
    for i in range(reps):
        t = ticket()
        runs = [("direct", get_direct), ("bearer", get_bearer), ("ticket", lambda t=t: get_with_ticket(t))]
        for name, fn in runs if i % 2 == 0 else runs[::-1]:
            out[name].append(common.timed(fn)[0])
    session = cookie.cookies.get(ViewerSessions.COOKIE)
    for c in (direct, bearer, cookie, api):
        c.close()
    return {"times_s": out, "body_bytes": sizes, "cookie": session}


# ------------------------------------------------------------------------------ 2. first message
def first_message_times(server, cookie: str, reps: int) -> dict:
    """Connect → first message (s), direct vs through ``/viewer`` with the cookie, alternating."""
    import viser
    from websockets.sync.client import connect

    from app.tickets import ViewerSessions

    sub = [f"viser-v{viser.__version__}"]
    sizes: dict[str, int] = {}

    def once(name: str) -> float:
        if name == "direct":
            url, headers = f"ws://127.0.0.1:{server.viewer_port}/", None
        else:
            url, headers = f"ws://127.0.0.1:{server.port}/viewer", {"Cookie": f"{ViewerSessions.COOKIE}={cookie}"}
        t0 = time.perf_counter()
        ws = connect(url, subprotocols=sub, additional_headers=headers, max_size=None, compression=None)
        first = ws.recv()
        dt = time.perf_counter() - t0
        sizes[name] = len(first)
        assert ws.subprotocol == sub[0], ws.subprotocol
        ws.close()
        # viser's page sends a camera first, the benchmark nothing: the next connection waits a
        # moment for this one's end to reach viser (through the proxy: two closes).
        time.sleep(0.1)
        return dt

    for name in ("direct", "proxied") * 2:  # warm-up
        once(name)
    out: dict[str, list[float]] = {"direct": [], "proxied": []}
    for i in range(reps):
        order = ("direct", "proxied") if i % 2 == 0 else ("proxied", "direct")
        for name in order:
            with common.gc_paused():
                out[name].append(once(name))
    return {"times_s": out, "first_message_bytes": sizes}


# --------------------------------------------------------------------------------- 3. the stream
class Recorder:
    """A WebSocket client of the scene recording (arrival time, bytes) of each message."""

    def __init__(self, url: str, headers: dict | None):
        import viser
        from websockets.sync.client import connect

        self.ws = connect(
            url,
            subprotocols=[f"viser-v{viser.__version__}"],
            additional_headers=headers,
            max_size=None,
            compression=None,
        )
        self.received: list[tuple[float, bytes]] = []
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while True:
                data = self.ws.recv()
                t = time.perf_counter()
                self.received.append((t, data if isinstance(data, bytes) else data.encode()))
        except Exception:  # closed
            return

    def between(self, t0: float, t1: float) -> list[tuple[float, bytes]]:
        return [m for m in list(self.received) if t0 <= m[0] < t1]

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=5)


def calibrate(server, technician: str, n_poses: int = 30) -> dict:
    """A calibration in force (teleoperation holds without one): simulated poses of the simulator's
    own robot posted, solved and activated, as tests/e2e/process/test_process_crash.py does."""
    import httpx

    from calib_core.formats import default_robot, default_robot_description
    from calib_core.simulate import SimulationConfig, simulate

    poses = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=n_poses))
    h = {"Authorization": f"Bearer {technician}"}
    with httpx.Client(base_url=server.url, timeout=120.0, trust_env=False, headers=h) as c:
        r = c.post("/api/v1/calibrations")
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        for p in poses.measurements["poses"]:
            r = c.post(f"/api/v1/calibrations/{sid}/poses", json=p)
            assert r.status_code == 201, r.text
        r = c.post(f"/api/v1/calibrations/{sid}/solve")
        assert r.status_code == 200, r.text
        r = c.post(f"/api/v1/calibrations/{sid}/activate")
        assert r.status_code == 200, r.text
    return {"session": sid, "poses": n_poses}


def stream(server, observer_cookie: str, surgeon: str, seconds: float) -> dict:
    """Both clients connected at once while a surgeon teleoperates the simulated robot."""
    import httpx

    from app.tickets import ViewerSessions

    h = {"Authorization": f"Bearer {surgeon}"}
    out: dict = {}
    with httpx.Client(base_url=server.url, timeout=30.0, trust_env=False) as c:
        deadline = time.monotonic() + 30
        while True:  # the handles take the robot (tracking may be stale for a moment after start)
            r = c.post("/api/v1/mode/takeover", json={"reason": "viewer proxy benchmark"}, headers=h)
            if r.status_code == 200 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        out["mode"] = c.get("/api/v1/mode", headers=h).json().get("mode")
        if r.status_code != 200:
            out["mode_refused"] = r.text
        direct = Recorder(f"ws://127.0.0.1:{server.viewer_port}/", None)
        proxied = Recorder(
            f"ws://127.0.0.1:{server.port}/viewer", {"Cookie": f"{ViewerSessions.COOKIE}={observer_cookie}"}
        )
        stop = threading.Event()
        sent = [0]

        def hand() -> None:  # a hand moving on a circle, deadman held: 3 mm per message at 30 Hz (× 0.2)
            seq = 0
            with httpx.Client(base_url=server.url, timeout=10.0, trust_env=False, headers=h) as hc:
                while not stop.wait(1 / 30):
                    a = seq * 2 * np.pi / 60
                    body = {"seq": seq, "delta_mm": [3 * float(np.cos(a)), 3 * float(np.sin(a)), 0.0], "deadman": True}
                    if hc.post("/api/v1/teleop", json=body).status_code == 200:
                        sent[0] += 1
                    seq += 1

        driver = threading.Thread(target=hand, daemon=True)
        if out["mode"] == "tele_surgical":
            driver.start()
        time.sleep(2.0)  # the initial scene to both, the motion under way
        t0 = time.perf_counter()
        time.sleep(seconds)
        t1 = time.perf_counter()
        stop.set()
        if driver.is_alive():
            driver.join()
        out["teleop"] = c.get("/api/v1/teleop", headers=h).json()
        time.sleep(0.5)  # the window's last messages through the relay
        d = direct.between(t0, t1)
        p_in = proxied.between(t0, t1)
        direct.close()
        proxied.close()
        c.post("/api/v1/mode/release", headers=h)
    lat = {"direct": [_age(t, raw) for t, raw in d], "proxied": [_age(t, raw) for t, raw in p_in]}
    window = t1 - t0
    out |= {
        "seconds": window,
        "teleop_messages_sent": sent[0],
        **{
            name: {
                "messages_per_s": len(ms) / window,
                "bytes_per_s": sum(len(raw) for _, raw in ms) / window,
                "scene_messages_per_s": sum(_count(raw) for _, raw in ms) / window,
                "latency_ms": common.summary(lat[name], ("n", "p50", "p90", "p99", "max"), scale=1e3),
            }
            for name, ms in (("direct", d), ("proxied", p_in))
        },
    }
    return out


def _inner(raw: bytes) -> dict:
    """A viser message's decoded map (viser 1.1 ``_infra.py``: 8 bytes of the msgpack's size, 8 of
    its compressed size, the zstd-compressed msgpack, then binary buffers)."""
    import msgspec
    import zstandard

    size, compressed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + compressed], max_output_size=size)
    return msgspec.msgpack.decode(inner)


def _age(arrival: float, raw: bytes) -> float:
    """Arrival minus viser's ``timestampSec`` (its ``time.perf_counter()`` as it serialised the
    window: CLOCK_MONOTONIC on Linux, one clock for every process of the machine), s."""
    return arrival - float(_inner(raw)["timestampSec"])


def _count(raw: bytes) -> int:
    """Scene messages in one of viser's windows."""
    return len(_inner(raw)["messages"])


# --------------------------------------------------------------------------------- 4. the filter
def filter_cost(reps: int) -> dict:
    """µs per ``refusal`` call on realistic client messages, median and p90 over ``reps``."""
    import msgspec

    from app.auth import Principal
    from app.viewer import proxy

    camera = {
        "type": "ViewerCameraMessage",
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [0.0, 0.0, -1.0],
        "fov": 1.0,
        "near": 0.01,
        "far": 100.0,
        "image_height": 600,
        "image_width": 800,
        "look_at": [0.0, 0.0, 0.0],
        "up_direction": [0.0, -1.0, 0.0],
    }
    gui = {"type": "GuiUpdateMessage", "uuid": "0" * 32, "updates": {"value": 2.5}}
    drag = {"type": "TransformControlsUpdateMessage", "name": "/camera/teleop_gizmo"}
    drag |= {"wxyz": [1.0, 0.0, 0.0, 0.0], "position": [0.1, 0.2, 0.3]}
    cases = {
        "camera (observer)": ("observer", camera),
        "panel change (observer)": ("observer", gui),
        "gizmo drag (surgeon)": ("surgeon", drag),
        "gizmo drag (observer, refused)": ("observer", drag),
    }
    out = {}
    for name, (role, message) in cases.items():
        principal = Principal(token_id=1, role=role, label="bench")
        data = msgspec.msgpack.encode(message)
        expect_refused = "refused" in name
        assert (proxy.refusal(principal, data) is not None) == expect_refused, name
        per_call = []
        for _ in range(reps):
            with common.gc_paused():
                t0 = time.perf_counter_ns()
                for _ in range(FILTER_CALLS):
                    proxy.refusal(principal, data)
                per_call.append((time.perf_counter_ns() - t0) / FILTER_CALLS)
        out[name] = {"bytes": len(data), **common.summary(per_call, ("n", "p50", "p90", "max"), unit="us", scale=1e-3)}
    return out


# ------------------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 repetitions, 2 s stream; writes nothing without --output")
    ap.add_argument("--reps", type=int, default=None, help="repetitions of each measurement (default 30; quick 5)")
    ap.add_argument("--seconds", type=float, default=None, help="the stream's window (default 5; quick 2)")
    ap.add_argument("--output", type=Path, default=None)
    args = ap.parse_args(argv)
    reps = args.reps or (5 if args.quick else 30)
    seconds = args.seconds or (2.0 if args.quick else 5.0)

    import viser

    # The server and the CLI run this checkout's code (the venv's ``hybridcal`` may be installed
    # from another one): process_support copies the environment when it is imported.
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(common.ROOT), os.environ.get("PYTHONPATH")) if p)
    from tests.e2e.process.process_support import Server, create_token

    load_before = os.getloadavg()
    data = Path(tempfile.mkdtemp(prefix="bench-viewer-proxy-"))
    observer, surgeon = create_token(data, "observer"), create_token(data, "surgeon")
    technician = create_token(data, "technician")
    server = Server(data, log=data / "server.log").start()
    try:
        server.wait_ready()
        print(f"serve --sim on :{server.port}, viser on :{server.viewer_port}; {reps} repetitions", flush=True)
        page = page_times(server, observer, reps)
        print("page done", flush=True)
        first = first_message_times(server, page["cookie"], reps)
        print("first message done", flush=True)
        calibration = calibrate(server, technician)
        steady = stream(server, page["cookie"], surgeon, seconds) | {"calibration": calibration}
        print("stream done", flush=True)
    finally:
        server.kill_group()
    filt = filter_cost(max(reps, 20))
    load_after = os.getloadavg()

    pages = {k: _stats(v) for k, v in page["times_s"].items()}
    firsts = {k: _stats(v) for k, v in first["times_s"].items()}
    res = {
        "machine": common.machine_info(viser=viser.__version__, cpu=common.cpu_model()),
        "source": common.source_info("app"),
        "when": common.utc_stamp(),
        "load_average_1_5_15": {"before": load_before, "after": load_after},
        "repetitions": reps,
        "page": {
            **pages,
            "body_bytes": page["body_bytes"],
            "bearer_over_direct": pages["bearer"]["p50_ms"] / pages["direct"]["p50_ms"],
            "ticket_over_direct": pages["ticket"]["p50_ms"] / pages["direct"]["p50_ms"],
            "target_p50_and_p90": f"proxied <= {PAGE_TARGET[0]:g} x direct + {PAGE_TARGET[1]:g} ms",
            "bearer_meets_target": all(
                _meets(pages["bearer"], pages["direct"], PAGE_TARGET, k) for k in ("p50_ms", "p90_ms")
            ),
            "ticket_meets_target": all(
                _meets(pages["ticket"], pages["direct"], PAGE_TARGET, k) for k in ("p50_ms", "p90_ms")
            ),
        },
        "first_message": {
            **firsts,
            "first_message_bytes": first["first_message_bytes"],
            "proxied_over_direct": firsts["proxied"]["p50_ms"] / firsts["direct"]["p50_ms"],
            "target_p50_and_p90": f"proxied <= {FIRST_MESSAGE_TARGET[0]:g} x direct + {FIRST_MESSAGE_TARGET[1]:g} ms",
            "meets_target": all(
                _meets(firsts["proxied"], firsts["direct"], FIRST_MESSAGE_TARGET, k) for k in ("p50_ms", "p90_ms")
            ),
        },
        "stream": {
            **steady,
            "proxied_over_direct_windows": steady["proxied"]["messages_per_s"] / steady["direct"]["messages_per_s"],
            "added_age_p50_ms": steady["proxied"]["latency_ms"]["p50_ms"] - steady["direct"]["latency_ms"]["p50_ms"],
        },
        "filter": {
            "cases": filt,
            "target": f"p90 <= {FILTER_TARGET_US:g} us per message",
            "meets_target": all(c["p90_us"] <= FILTER_TARGET_US for c in filt.values()),
        },
    }
    md = render(res)
    print(md)
    common.write_results(common.results_dir(args.output, args.quick), "viewer_proxy", md, common.to_jsonable(res))
    return 0


def render(res: dict) -> str:
    m, pg, fm, st, fl = res["machine"], res["page"], res["first_message"], res["stream"], res["filter"]
    la = res["load_average_1_5_15"]

    def row(label, s, base, target=None):
        ratio = s["p50_ms"] / base["p50_ms"]
        ok = (
            ""
            if target is None
            else " / ".join(common.verdict(_meets(s, base, target, k)) for k in ("p50_ms", "p90_ms"))
        )
        return (label, s["n"], f"{s['p50_ms']:.2f}", f"{s['p90_ms']:.2f}", f"{ratio:.2f}", ok)

    header = ("", "n", "p50 ms", "p90 ms", "p50 / direct", "target (p50 / p90)")
    page_rows = [
        row("direct (viser's port)", pg["direct"], pg["direct"]),
        row("`/viewer/`, bearer header", pg["bearer"], pg["direct"], PAGE_TARGET),
        row("`/viewer/?ticket=` → 303 + cookie → page", pg["ticket"], pg["direct"], PAGE_TARGET),
    ]
    first_rows = [
        row("direct (viser's port)", fm["direct"], fm["direct"]),
        row("`/viewer`, the cookie", fm["proxied"], fm["direct"], FIRST_MESSAGE_TARGET),
    ]
    stream_rows = [
        (
            name,
            f"{st[name]['messages_per_s']:.1f}",
            f"{st[name]['scene_messages_per_s']:.1f}",
            f"{st[name]['bytes_per_s']:,.0f}",
            f"{st[name]['latency_ms']['p50_ms']:.2f}",
            f"{st[name]['latency_ms']['p90_ms']:.2f}",
            f"{st[name]['latency_ms']['p99_ms']:.2f}",
        )
        for name in ("direct", "proxied")
    ]
    filter_rows = [
        (name, c["bytes"], c["n"], f"{c['p50_us']:.2f}", f"{c['p90_us']:.2f}", common.verdict(c["p90_us"] <= 10))
        for name, c in fl["cases"].items()
    ]
    ratio_msgs = st["proxied"]["messages_per_s"] / st["direct"]["messages_per_s"]
    added = st["proxied"]["latency_ms"]["p50_ms"] - st["direct"]["latency_ms"]["p50_ms"]
    lines = [
        "# The `/viewer/` proxy against viser's own server",
        "",
        f"{res['when']}, {m['processor']} ({m['nproc']} cores), viser {m['viser']};"
        " `python benchmarks/bench_viewer_proxy.py` (one `hybridcal serve --sim` process, loopback;"
        f" {res['repetitions']} repetitions each, direct and proxied alternating). Load average (1/5/15 min)"
        f" {la['before'][0]:.2f}/{la['before'][1]:.2f}/{la['before'][2]:.2f} before,"
        f" {la['after'][0]:.2f}/{la['after'][1]:.2f}/{la['after'][2]:.2f} after.",
        "",
        "Targets: proxied page ≤ 2 × direct + 20 ms; first scene message ≤ 2 × direct + 10 ms (each checked"
        " on the p50s and on the p90s); the filter ≤ 10 µs per message (p90).",
        "",
        f"## The page (GET, {pg['body_bytes'].get('direct', 0):,} bytes decoded; keep-alive client, gzip)",
        "",
        common.md_table(header, page_rows),
        "",
        "The ticket row is the dashboard's iframe load: the ticket exchanged (303, the cookie set) and the"
        " page fetched with the cookie, two requests; the ticket itself (`POST /api/v1/tickets`) is fetched"
        " before and not timed.",
        "",
        "## WebSocket connect → first scene message",
        "",
        common.md_table(header, first_rows),
        "",
        f"First message: {fm['first_message_bytes'].get('direct', 0):,} bytes. A new connection each time"
        " (viser's subprotocol); through the proxy that is the service's handshake, the cookie's session"
        " checked (the database: the token not revoked), the proxy's own connection to viser, then the relay.",
        "",
        f"## The steady stream ({st['seconds']:.1f} s, mode `{st.get('mode')}`,"
        f" {st['teleop_messages_sent']} teleoperation messages)",
        "",
        f"The robot moves: a surgeon's hand (`POST /api/v1/teleop`, 30 Hz, deadman held) after a calibration of"
        f" {st['calibration']['poses']} simulated poses was put in force; at the end teleoperation engaged"
        f" {st['teleop'].get('engaged')}, hold {st['teleop'].get('hold_reason')!r}.",
        "",
        common.md_table(
            ("client", "windows / s", "scene messages / s", "bytes / s", "age p50 ms", "age p90 ms", "age p99 ms"),
            stream_rows,
        ),
        "",
        f"Windows proxied / direct: {ratio_msgs:.3f}; the relay adds {added:.2f} ms to a window's age (p50)."
        " Both clients connected at once to the same scene while the robot moves. viser sends each client"
        " windows of scene messages (zstd-compressed msgpack); a window's age is its arrival minus the"
        " `timestampSec` viser wrote into it (`time.perf_counter()`, CLOCK_MONOTONIC: one clock for the"
        " server's process and this one), so it is viser's send → the client's receipt, the proxy's hop"
        " included for the proxied client.",
        "",
        "## The filter (client → server, per message)",
        "",
        common.md_table(("message", "bytes", "n", "p50 µs", "p90 µs", "target"), filter_rows),
        "",
        f"`app.viewer.proxy.refusal`: the msgpack map's `type` decoded (msgspec), the role table; {FILTER_CALLS:,}"
        " calls a repetition. Only what a browser sends is filtered (its camera as it moves, the panel, the"
        " gizmo); the scene (server → client) is relayed without decoding.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
