"""Helpers of the in-process API tests: a running service on the simulator, a token per role.

A service is ``create_app(Settings(data_dir=tmp, sim=True, viewer_port=0, clock="stepped"))`` run
by a ``TestClient`` context (the lifespan: database, runtime, the stepping thread). On stepped time
the simulator's robot, camera, tracking and supervisor advance together in fixed ticks, so a
busy machine slows the simulation down instead of making the tracked pose stale: these tests
check logic, never real-time margins (the benchmarks do), and :func:`wait_for` counts the
service's own seconds. Every HTTP response is checked for 5xx by :class:`NoServerErrorClient`:
the service must answer bad input with a 4xx, never an internal error.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.auth import ROLES, create_token
from app.db import open_database
from app.main import create_app
from app.settings import Settings
from calib_core.formats import default_robot, default_robot_description
from calib_core.simulate import SimulationConfig, simulate

API = "/api/v1"


class NoServerErrorClient(TestClient):
    """A TestClient whose every response must be below 500 (exceptions come back as 500s)."""

    def request(self, method, url, *args, **kwargs):
        response = super().request(method, url, *args, **kwargs)
        assert response.status_code < 500, f"{method} {url} answered {response.status_code}: {response.text[:2000]}"
        return response


@dataclass
class Service:
    app: object
    client: NoServerErrorClient
    settings: Settings
    tokens: dict[str, str]  # role -> bearer token
    state: dict = field(default_factory=dict)  # what a test module keeps about its service (ids)

    def auth(self, role: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[role]}"}

    def actor(self, role: str) -> str:
        """How the audit log names this role's token (``Principal.actor``: role:label)."""
        return f"{role}:{label_of(role)}"

    # Thin helpers: path relative to /api/v1, the role's token.
    def get(self, path: str, role: str = "observer", **kw):
        return self.client.get(API + path, headers=self.auth(role), **kw)

    def post(self, path: str, role: str = "admin", **kw):
        return self.client.post(API + path, headers=self.auth(role), **kw)

    def put(self, path: str, role: str = "admin", **kw):
        return self.client.put(API + path, headers=self.auth(role), **kw)

    def patch(self, path: str, role: str = "admin", **kw):
        return self.client.patch(API + path, headers=self.auth(role), **kw)

    def delete(self, path: str, role: str = "admin", **kw):
        return self.client.delete(API + path, headers=self.auth(role), **kw)

    def mode(self) -> str:
        return self.get("/mode").json()["mode"]

    def wait_for(self, predicate: Callable[[], object], *, timeout_s: float = 5.0, what: str = "condition"):
        """:func:`wait_for` on the service's own clock."""
        return wait_for(predicate, timeout_s=timeout_s, what=what, clock=self.app.state.runtime.clock)

    def to_standby(self) -> None:
        """Bring the robot back to a clean ``standby`` (no fault, handles released, alarms acknowledged)."""
        m = self.mode()
        if m == "fault":
            assert self.post("/mode/reset").status_code == 200
        elif m == "tele_surgical":
            assert self.post("/mode/release").status_code == 200
        elif m != "standby":
            assert self.post("/mode", json={"target": "standby"}).status_code == 200
        assert self.post("/alarms/acknowledge").status_code == 200
        assert self.mode() == "standby"

    def restore(self) -> None:
        """Best effort after a test (even a failed one): standby, alarms acknowledged, no regions."""
        for _ in range(3):
            m = self.mode()
            if m == "standby":
                break
            path = {"fault": "/mode/reset", "tele_surgical": "/mode/release"}.get(m, "/mode")
            self.post(path, json={"target": "standby"} if path == "/mode" else None)
        self.post("/alarms/acknowledge")
        for reg in self.get("/regions").json():
            self.delete(f"/regions/{reg['id']}")

    def new_session(self, poses: list[dict] = ()) -> str:
        r = self.post("/calibrations", role="technician")
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        for p in poses:
            r = self.post(f"/calibrations/{sid}/poses", role="technician", json=p)
            assert r.status_code == 201, r.text
        return sid

    def calibrate(self) -> Service:
        """A calibration in force, solved from the simulator's poses (``active`` and tasks need one)."""
        sid = self.new_session(simulated_poses(12))
        assert self.post(f"/calibrations/{sid}/solve", role="technician").status_code == 200
        assert self.post(f"/calibrations/{sid}/activate", role="technician").status_code == 200
        return self

    def operations(self) -> list[tuple[str, str]]:
        """Every (METHOD, path template) of the API, from the app's own OpenAPI document."""
        paths = self.app.openapi()["paths"]
        return sorted((m.upper(), path) for path, ops in paths.items() if path.startswith(API) for m in ops)


def label_of(role: str) -> str:
    return f"test-{role}"


STEPPED_SPEEDUP = 4.0  # the robot's motion up to 4x real time, when the machine can


@contextmanager
def running_service(data_dir: Path, **settings) -> Iterator[Service]:
    settings = {"clock": "stepped", "stepped_speedup": STEPPED_SPEEDUP, "viewer_port": 0} | settings
    s = Settings(data_dir=data_dir, sim=True, **settings)
    app = create_app(s)
    db = open_database(s.url)
    tokens = {role: create_token(db, role, label_of(role)) for role in ROLES}
    db.close()
    with NoServerErrorClient(app, raise_server_exceptions=False) as client:
        svc = Service(app, client, s, tokens)
        svc.wait_for(lambda: svc.get("/tool").json()["tracking_fresh"], what="fresh tracking after start")
        yield svc


def free_port() -> int:
    """A free TCP port on loopback now (for a viewer or a bridge the service should start on)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


BACKSTOP_S = 120.0  # real seconds: a stepped clock that stops advancing must not hang the suite


def wait_for(
    predicate: Callable[[], object],
    *,
    timeout_s: float = 5.0,
    what: str = "condition",
    clock: Callable[[], float] = time.monotonic,
):
    """Poll ``predicate`` (every 20 ms) until it is truthy; fail after ``timeout_s`` of ``clock``
    (a service's stepped clock: its own seconds) or :data:`BACKSTOP_S` real seconds."""
    deadline, backstop = clock() + timeout_s, time.monotonic() + BACKSTOP_S
    while True:
        value = predicate()
        if value:
            return value
        if clock() > deadline or time.monotonic() > backstop:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


@cache
def simulated(n_poses: int = 12, seed: int = 1, lateral_mm: float = 0.1, depth_mm: float = 0.3):
    """Simulated poses of the shipped robot at the simulator's truth (calib_core.simulate)."""
    cfg = SimulationConfig(n_poses=n_poses, seed=seed, lateral_mm=lateral_mm, depth_mm=depth_mm)
    return simulate(default_robot(), default_robot_description(), cfg)


def simulated_poses(n_poses: int = 12, **kw) -> list[dict]:
    return [dict(p) for p in simulated(n_poses, **kw).measurements["poses"]]
