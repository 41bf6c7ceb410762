"""Fixtures of the process-level service tests: real ``hybridcal serve --sim`` processes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.db_backends import postgres_database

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


@pytest.fixture(scope="module")
def database_url(backend) -> Iterator[str | None]:
    """The ``--database-url`` of a module's servers on ``backend``: None for SQLite (the data
    folder's file, as an operator runs it), else a fresh, empty PostgreSQL database (the first
    server migrates it)."""
    if backend == "sqlite":
        yield None
    else:
        with postgres_database("process") as url:
            yield url
