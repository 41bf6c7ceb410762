"""The real ``hybridcal serve --sim`` as a subprocess on loopback, for the process-level tests
(and the service benchmark).

Every server is started in its own session (process group), so the tracking worker and the
multiprocessing resource tracker it spawns can be found (and ended) by the group's id. Ports are
picked by binding port 0 on 127.0.0.1.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

_SCRIPT = Path(sys.executable).with_name("hybridcal")
HYBRIDCAL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "app.cli"]
# No PYTHONWARNINGS (nor -W): with a warnings option CPython imports ``warnings`` while it
# initialises, and a SIGINT that lands there is printed ("'import warnings' failed") and dropped:
# the server then runs on as if never signalled (a CI run under load hit that window once).
ENV = {
    **{k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"},
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
}
HOST = "127.0.0.1"
START_TIMEOUT_S = 90.0  # imports, migrations, the tracking worker's first frame: ~5 s idle


def free_port() -> int:
    """A port that was free a moment ago (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def run_cli(args: list[str], *, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([*HYBRIDCAL, *args], env=ENV, capture_output=True, text=True, timeout=timeout, check=False)


def create_token(data_dir: Path, role: str, database_url: str | None = None) -> str:
    """``hybridcal token create --role ROLE --data-dir D [--database-url URL]``: the token it prints
    on stdout."""
    db = ["--database-url", database_url] if database_url else []
    proc = run_cli(["token", "create", "--role", role, "--label", f"{role}-test", "--data-dir", str(data_dir), *db])
    assert proc.returncode == 0, proc.stderr
    token = proc.stdout.strip()
    assert token and "\n" not in token, proc.stdout
    return token


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


class Server:
    """One ``hybridcal serve --sim`` process (and its children, in their own process group)."""

    def __init__(
        self,
        data_dir: Path,
        *,
        port: int | None = None,
        viewer_port: int | None = None,
        log: Path,
        env: dict[str, str] | None = None,
        database_url: str | None = None,
        devices: list[str] | None = None,
    ):
        """``env``: variables added to the server's environment (e.g. ``HYBRIDCAL_CLOCK=stepped``);
        ``database_url``: ``--database-url`` (e.g. PostgreSQL), else the data folder's SQLite file;
        ``devices``: real devices' flags instead of ``--sim`` (``--robot-serial PORT ...``)."""
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.env = {**ENV, **(env or {})}
        self.port = port if port is not None else free_port()
        self.viewer_port = viewer_port if viewer_port is not None else free_port()
        self.log_path = log
        self.devices = devices
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    def start(self) -> Server:
        args = ["serve", *(["--sim"] if self.devices is None else self.devices)]
        args += ["--port", str(self.port), "--viewer-port", str(self.viewer_port)]
        args += ["--data-dir", str(self.data_dir)]
        if self.database_url:
            args += ["--database-url", self.database_url]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [*HYBRIDCAL, *args], env=self.env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )
        return self

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> Server:
        """Until GET /api/v1/health answers; raises (with the server's output) if it exits first."""
        deadline = time.monotonic() + timeout
        with httpx.Client(timeout=2.0) as c:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the server exited with {self.proc.returncode}:\n{self.log_text()}")
                try:
                    if c.get(f"{self.url}/api/v1/health").status_code == 200:
                        return self
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
        raise RuntimeError(f"the server did not answer /health within {timeout:.0f} s:\n{self.log_text()}")

    def wait_exit(self, timeout: float) -> int | None:
        """The exit code, or None if it is still running after ``timeout``."""
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None

    def sigkill(self) -> None:
        """The crash: SIGKILL to the server process only (its children are left to notice)."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def group_alive(self) -> bool:
        """Whether any process of the server's group (tracking worker, resource tracker) is left."""
        if self.proc is None:
            return False
        try:
            os.killpg(self.proc.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # pragma: no cover - a reused id of someone else's group
            return False
        return True

    def wait_group_gone(self, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.group_alive():
                return True
            time.sleep(0.1)
        return not self.group_alive()

    def kill_group(self) -> None:
        """The finalizer: SIGKILL to the server's own process group (by its id), then reap."""
        if self.proc is None:
            return
        if self.proc.poll() is None or self.group_alive():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)
        with contextlib.suppress(Exception):
            self._log.close()


def wait_until(predicate, timeout: float, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return bool(predicate())


ROOT = Path(__file__).resolve().parents[3]


def start_acl_simulator(link: Path, timeout: float = 30.0) -> subprocess.Popen:
    """The ACL simulator as a process of its own (``python -m app.devices.acl_sim``), answering on
    a pty that ``link`` points to once this returns (a restarted one: a new pty behind the same
    path)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.devices.acl_sim", "--link", str(link)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
        env={**ENV, "PYTHONPATH": str(ROOT)},
    )
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/"), path
    assert wait_until(lambda: os.path.realpath(link) == path, timeout)
    return proc


def audit_entries(client: httpx.Client, headers: dict) -> tuple[list[dict], dict]:
    """Every stored audit entry (paging through GET /audit) and the verification of the chain."""
    entries: list[dict] = []
    while True:
        r = client.get("/api/v1/audit", params={"offset": len(entries), "limit": 1000}, headers=headers)
        r.raise_for_status()
        body = r.json()
        entries += body["entries"]
        if len(entries) >= body["total"] or not body["entries"]:
            return entries, body["verification"]
