"""SIGTERM and SIGINT, to the server's process or to its whole process group (what systemd and
container runtimes send), at every moment from spawn to shutdown (docs/service.md, "Stopping").

Each test starts a real ``hybridcal serve --sim`` in its own session, waits for a moment of its
life (a marker, never a fixed delay: the machine may be loaded), sends the signal and checks the
promise: the process ends within 5 s, nothing of its group is left (tracking worker, resource
tracker, no zombie), no traceback and no leaked-semaphore warning in its output, nothing it had
in ``/dev/shm`` left behind, and the database consistent (``PRAGMA integrity_check``, the audit
chain verified as the next start verifies it; two tests restart on the data folder and read the
verification from ``GET /api/v1/audit``).

Not every (signal × target × moment) is run: each moment gets the group SIGTERM (the case that
hung) and at least one other; the cheap early moments and the moment the hang was measured at
(right after the first 200 on /health) get all four.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import sqlite3
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from app.supervisor.audit import verify
from calib_core.formats import default_robot, default_robot_description
from calib_core.simulate import SimulationConfig, simulate

from .process_support import ENV, HOST, HYBRIDCAL, START_TIMEOUT_S, Server, audit_entries, auth, wait_until

LIMIT_S = 5.0  # the product's promise, from the signal to the last process of the group gone
MARKER_TIMEOUT_S = START_TIMEOUT_S
SIGNALS = {"SIGTERM": signal.SIGTERM, "SIGINT": signal.SIGINT}
ALL = tuple((s, t) for s in SIGNALS for t in ("group", "pid"))


def cases(*pairs: tuple[str, str]):
    """Parametrize ``sig``, ``target`` over (signal name, "group" | "pid") pairs."""
    return pytest.mark.parametrize(("sig", "target"), [pytest.param(s, t, id=f"{s}-{t}") for s, t in pairs])


GRACE_EXCEEDED = "timeout graceful shutdown exceeded"  # uvicorn had to cancel a task


class SignalServer(Server):
    """A ``Server`` started with ``--create-tokens`` (one process: no ``token create`` runs)."""

    def start(self) -> SignalServer:
        args = ["serve", "--sim", "--create-tokens", "--port", str(self.port), "--viewer-port", str(self.viewer_port)]
        args += ["--data-dir", str(self.data_dir)]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [*HYBRIDCAL, *args], env=ENV, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )
        return self

    def token(self, role: str) -> str:
        """The token ``--create-tokens`` printed for ``role`` (waits for the line)."""
        pattern = re.compile(rf"^\s*{role}\s+token: (\S+)$", re.M)
        assert wait_until(lambda: pattern.search(self.log_text()), MARKER_TIMEOUT_S), self.log_text()
        return pattern.search(self.log_text()).group(1)

    @property
    def db_path(self) -> Path:
        return self.data_dir / "hybridcal.sqlite3"


@pytest.fixture
def start(tmp_path):
    """Start servers for one test; every one is killed (its whole group) at the end, pass or fail."""
    started: list[SignalServer] = []

    def _start(data_dir: Path | None = None) -> SignalServer:
        srv = SignalServer(data_dir or tmp_path / "data", log=tmp_path / f"server-{len(started)}.log")
        started.append(srv)
        return srv.start()

    yield _start
    for srv in started:
        srv.kill_group()


# ------------------------------------------------------------------------------------ the process
def _children(pid: int) -> list[int]:
    """Direct children of ``pid`` (from /proc: the tracking worker, the resource tracker)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _mapped(pid: int) -> list[str]:
    try:
        return [line.split(None, 5)[5].strip() for line in open(f"/proc/{pid}/maps") if len(line.split(None, 5)) == 6]
    except OSError:
        return []


def _worker_pid(srv: Server) -> int | None:
    return next((p for p in _children(srv.proc.pid) if "spawn_main" in _cmdline(p)), None)


def _shm_files(srv: Server) -> set[str]:
    """Files in /dev/shm that the server or its children map, still linked (``(deleted)`` ones
    vanish with the process): a named semaphore would be one."""
    pids = [srv.proc.pid, *_children(srv.proc.pid)]
    return {m for p in pids for m in _mapped(p) if m.startswith("/dev/shm/") and not m.endswith("(deleted)")}


def _importing_the_service(srv: Server) -> bool:
    """``serve`` is importing the web service: pydantic's compiled core is mapped (the core's
    commands and their parser, which load numpy, scipy and OpenCV, never import it)."""
    return any("site-packages/pydantic_core/" in m for m in _mapped(srv.proc.pid))


def _wait_for(what: str, predicate, srv: Server, timeout: float = MARKER_TIMEOUT_S) -> None:
    assert wait_until(lambda: predicate() or srv.proc.poll() is not None, timeout, 0.01), f"no {what}"
    assert srv.proc.poll() is None, f"the server exited before {what}:\n{srv.log_text()}"


# ---------------------------------------------------------------------------------- the promise
@dataclass
class Stopped:
    rc: int
    seconds: float
    log: str
    notes: dict = field(default_factory=dict)


def _send(srv: Server, sig: str, target: str) -> float:
    t0 = time.monotonic()
    if target == "group":
        os.killpg(srv.proc.pid, SIGNALS[sig])
    else:
        os.kill(srv.proc.pid, SIGNALS[sig])
    return t0


def _interrupted_while_python_starts(sig: str, rc: int | None, log: str) -> bool:
    """A SIGINT that lands while CPython itself initialises (its standard streams or ``site``,
    before any of our code): CPython's own "Fatal Python error" with a KeyboardInterrupt, exit 1.
    The process stopped as asked; nothing of ours ran, so there is nothing of ours to judge."""
    return (
        sig == "SIGINT"
        and rc == 1
        and re.search(r"Fatal Python error: init_(sys_streams|import_site)", log) is not None
        and log.rstrip().endswith("KeyboardInterrupt")
    )


def _check_stopped(srv: Server, sig: str, target: str, t0: float, *, shm: set[str] = frozenset()) -> Stopped:
    """Everything the promise says, from the signal sent at ``t0``."""
    rc = srv.wait_exit(max(t0 + LIMIT_S - time.monotonic(), 0.0))
    took = time.monotonic() - t0
    log = srv.log_text()
    assert rc is not None, f"still running {LIMIT_S} s after {sig} to the {target}:\n{log[-3000:]}"
    # The resource tracker leaves right after the server (its pipe's EOF): a moment's grace for it.
    gone = srv.wait_group_gone(max(t0 + LIMIT_S - time.monotonic(), 0.3))
    assert gone, f"processes of the group left after {sig} to the {target}: {_group(srv)}"
    number = SIGNALS[sig].value
    if _interrupted_while_python_starts(sig, rc, log):
        assert "app/" not in log and "calib_core/" not in log, log[-3000:]  # before any of our code
        return Stopped(rc, took, log)
    assert rc in (0, -number, 128 + number), f"exit code {rc} after {sig}:\n{log[-3000:]}"
    assert "leaked semaphore" not in log and "resource_tracker" not in log, log[-3000:]
    assert "Fatal Python error" not in log, log[-3000:]
    assert not {f for f in shm if os.path.exists(f)}, f"left in /dev/shm: {shm}"
    print(f"{sig} to the {target}: exit {rc} after {took:.2f} s")  # shown with -s / -rP
    return Stopped(rc, took, log)


def _group(srv: Server) -> list[str]:
    """What is left of the server's group (for the failure message)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if os.getpgid(int(entry)) == srv.proc.pid:
                    out.append(f"{entry}: {_cmdline(int(entry))[:120]}")
            except OSError:
                pass
    return out


def _no_traceback(log: str) -> None:
    assert "Traceback" not in log, log[-3000:]


def _worker_ignored(sig: str, target: str, log: str) -> None:
    """A SIGINT to the group reached the worker too: it must have gone on until the server
    stopped it (the server logs a worker that ends on its own)."""
    if (sig, target) == ("SIGINT", "group"):
        assert "the tracking process ended" not in log, log[-3000:]


def _db_consistent(db: Path) -> int:
    """``PRAGMA integrity_check`` and the audit chain as the next start verifies it; the number of entries."""
    con = sqlite3.connect(db)  # the server is gone: nothing else has it open
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "audit_log" not in tables:  # stopped before the migration (it is one transaction)
            return 0
        rows = con.execute("SELECT entry FROM audit_log WHERE robot_id = 'or-1' ORDER BY seq").fetchall()
    finally:
        con.close()
    v = verify(json.loads(r[0]) for r in rows)
    assert v.ok, v
    return v.entries


def _restart_verifies(start, srv: Server, entries: int, sig: str, target: str) -> None:
    """The next start on the same data folder verifies the chain (GET /audit); then it is stopped
    too, right after that answer, by ``sig`` to ``target``."""
    again = start(srv.data_dir).wait_ready()
    with httpx.Client(base_url=again.url, timeout=30.0) as c:
        stored, verification = audit_entries(c, auth(again.token("observer")))
    assert verification["ok"], verification
    assert len(stored) >= entries
    _no_traceback(_check_stopped(again, sig, target, _send(again, sig, target)).log)
    _db_consistent(again.db_path)


# ------------------------------------------------------------------------------------ the moments
@cases(*ALL)
def test_right_after_spawn(start, sig, target):
    """Before Python has started, or while it loads ``app.cli``: the default actions. (A SIGINT
    while ``import app.cli`` runs, before ``serve`` is reached, is Python's KeyboardInterrupt
    with its traceback: allowed here, and only that one.)"""
    srv = start()
    stopped = _check_stopped(srv, sig, target, _send(srv, sig, target))
    if "Traceback" in stopped.log:
        assert sig == "SIGINT" and stopped.log.rstrip().endswith("KeyboardInterrupt"), stopped.log
        assert "_cmd_serve" not in stopped.log, stopped.log


@cases(*ALL)
def test_while_serve_imports_the_service(start, sig, target):
    srv = start()
    _wait_for("import of the service", lambda: _importing_the_service(srv), srv)
    _no_traceback(_check_stopped(srv, sig, target, _send(srv, sig, target)).log)


@cases(("SIGINT", "pid"))
def test_while_the_database_is_opened_and_migrated(start, sig, target):
    srv = start()
    _wait_for("database file", srv.db_path.exists, srv)
    _no_traceback(_check_stopped(srv, sig, target, _send(srv, sig, target)).log)
    _db_consistent(srv.db_path)


@cases(("SIGTERM", "group"), ("SIGINT", "group"), ("SIGTERM", "pid"))
def test_while_waiting_for_the_first_tracked_frame(start, sig, target):
    """The worker is spawned and importing; the lifespan waits for its first frame (uvicorn acts on
    a signal only once the start-up is over: the wait must end early). The group's SIGTERM ends
    the worker first, its SIGINT must not reach it, and to the pid alone the worker, deaf while
    it imports, is killed."""
    srv = start()
    _wait_for("tracking worker", lambda: _worker_pid(srv) is not None, srv)
    stopped = _check_stopped(srv, sig, target, _send(srv, sig, target))
    _no_traceback(stopped.log)
    _worker_ignored(sig, target, stopped.log)
    _db_consistent(srv.db_path)


@cases(("SIGTERM", "group"), ("SIGINT", "group"))
def test_right_after_the_first_health(start, sig, target):
    """The measured hang: the group's SIGTERM killed the worker while it waited on a shared
    Event, and the server's Event.set then waited for it forever. (The pid alone: the restarts below.)"""
    srv = start().wait_ready()
    shm = _shm_files(srv)
    assert not shm, f"the service maps named shared memory (a semaphore?): {shm}"
    stopped = _check_stopped(srv, sig, target, _send(srv, sig, target), shm=shm)
    _no_traceback(stopped.log)
    _worker_ignored(sig, target, stopped.log)
    _db_consistent(srv.db_path)


def test_with_an_event_stream_open(start):
    """SIGTERM to the group with a client on /api/v1/events: the server closes the stream at once
    (no graceful timeout) and the client sees it; the e-stop before it is in the audit chain the
    next start verifies (that one gets SIGTERM to its pid)."""
    srv = start().wait_ready()
    observer = srv.token("observer")
    with connect(f"{srv.ws_url}/api/v1/events?token={observer}", open_timeout=30) as ws:
        assert json.loads(ws.recv(timeout=30))["type"] == "hello"
        r = httpx.post(f"{srv.url}/api/v1/mode/estop", json={"reason": "signal test"}, headers=auth(observer))
        assert r.status_code == 200, r.text
        deadline = time.monotonic() + 30
        while json.loads(ws.recv(timeout=30)).get("type") != "mode":
            assert time.monotonic() < deadline
        t0 = _send(srv, "SIGTERM", "group")
        with pytest.raises(ConnectionClosed):
            while time.monotonic() < t0 + LIMIT_S:
                ws.recv(timeout=LIMIT_S)
        closed_after = time.monotonic() - t0
    stopped = _check_stopped(srv, "SIGTERM", "group", t0)
    _no_traceback(stopped.log)
    assert GRACE_EXCEEDED not in stopped.log, "the open stream held the shutdown until uvicorn cancelled it"
    assert closed_after < LIMIT_S
    n = _db_consistent(srv.db_path)
    assert n >= 1  # the e-stop
    _restart_verifies(start, srv, n, "SIGTERM", "pid")


N_POSES = 30


def _upload_in_flight(srv: Server, path: str, headers: dict) -> socket.socket:
    """A POST whose body never comes: the app is waiting for it once uvicorn answers
    ``100 Continue`` (sent on the app's first read of the body). The caller closes the socket."""
    sock = socket.create_connection((HOST, srv.port), timeout=30)
    head = [f"POST {path} HTTP/1.1", f"Host: {HOST}:{srv.port}", "Content-Type: application/json"]
    head += [f"{k}: {v}" for k, v in headers.items()] + ["Content-Length: 1000", "Expect: 100-continue"]
    sock.sendall(("\r\n".join(head) + "\r\n\r\n").encode())
    seen = b""
    while b"100 Continue" not in seen:
        chunk = sock.recv(1024)
        assert chunk, f"the server closed the upload: {seen!r}"
        seen += chunk
    sock.sendall(b'{"q_serial": [')  # a first part
    return sock


def test_during_requests_in_flight(start):
    """SIGINT to the group (Ctrl-C in a terminal) with two requests in flight: a solve in a
    handler's thread, which cannot finish (its result's commit waits for the database, which
    this test holds locked), and an upload whose body never comes. uvicorn gives them its
    graceful timeout, then cancels; the thread is not waited for (asyncio's teardown would);
    what is stored stays consistent and the next start verifies it (SIGINT to its pid)."""
    poses = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=N_POSES))
    srv = start().wait_ready()
    tech, observer = auth(srv.token("technician")), srv.token("observer")
    with httpx.Client(base_url=srv.url, timeout=60.0) as c:
        sid = c.post("/api/v1/calibrations", headers=tech).json()["id"]
        for p in poses.measurements["poses"]:
            assert c.post(f"/api/v1/calibrations/{sid}/poses", json=p, headers=tech).status_code == 201
    answer: dict = {}

    def solve() -> None:
        try:
            with httpx.Client(base_url=srv.url, timeout=60.0) as c:
                answer["status"] = c.post(f"/api/v1/calibrations/{sid}/solve", headers=tech).status_code
        except httpx.TransportError as exc:
            answer["error"] = type(exc).__name__

    lock = sqlite3.connect(srv.db_path, timeout=30, isolation_level=None)
    try:
        lock.execute("BEGIN IMMEDIATE")  # the write lock (WAL: readers go on)
        with connect(f"{srv.ws_url}/api/v1/events?token={observer}", open_timeout=30) as ws:
            thread = threading.Thread(target=solve, daemon=True)
            thread.start()
            deadline = time.monotonic() + 60
            while True:  # the solver's first Levenberg–Marquardt step: the request is in its thread
                msg = json.loads(ws.recv(timeout=60))
                if msg.get("type") == "solve" and msg.get("state") == "iteration":
                    break
                assert time.monotonic() < deadline
            upload = _upload_in_flight(srv, f"/api/v1/calibrations/{sid}/poses", tech)
            assert not answer, answer
            t0 = _send(srv, "SIGINT", "group")
        stopped = _check_stopped(srv, "SIGINT", "group", t0)
        upload.close()
    finally:
        lock.rollback()
        lock.close()
    _no_traceback(stopped.log)
    _worker_ignored("SIGINT", "group", stopped.log)
    thread.join(10)
    # Its result could not be committed: cancelled at the graceful timeout (uvicorn answers 500)
    # or cut off with the connection.
    assert answer.get("status") in (None, 500), answer
    assert GRACE_EXCEEDED in stopped.log and "was cancelled" in stopped.log, stopped.log  # one line each
    _restart_verifies(start, srv, _db_consistent(srv.db_path), "SIGINT", "pid")
