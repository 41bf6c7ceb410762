"""Fixtures of the process-level service tests: real ``hybridcal serve --sim`` processes."""

from __future__ import annotations

from pathlib import Path

import pytest

from .process_support import Server


@pytest.fixture(scope="module")
def servers(request, tmp_path_factory):
    """A factory of servers; every one it started is killed (its whole process group) at the end."""
    started: list[Server] = []
    logs = tmp_path_factory.mktemp("server-logs")

    def start(data_dir: Path, **kwargs) -> Server:
        s = Server(data_dir, log=logs / f"server-{len(started)}.log", **kwargs)
        started.append(s)
        return s.start()

    def finalize():
        for s in started:
            s.kill_group()

    request.addfinalizer(finalize)
    return start
