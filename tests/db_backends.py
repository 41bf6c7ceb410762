"""The database backends the persistence tests run on: SQLite (a file in a temporary folder) and
PostgreSQL (a fresh database on the server named by ``HYBRIDCAL_TEST_POSTGRES_URL``).

``.ci/postgres run CMD`` (CI's ``.ci/run``, ``make test-postgres``) starts a throw-away cluster and
sets ``HYBRIDCAL_TEST_POSTGRES_URL`` (an SQLAlchemy URL of a superuser's connection, e.g.
``postgresql+psycopg://postgres@/postgres?host=/tmp/hybridcal-pg.x``). Without it the PostgreSQL
cases skip with the reason; with ``HYBRIDCAL_REQUIRE_POSTGRES=1`` (CI) they fail instead.

Each PostgreSQL database gets a unique name (the xdist worker's id and a random suffix: two
workers never share one) and is dropped afterwards (``WITH (FORCE)``: a killed service's
connections do not keep it).
"""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

BACKENDS = ("sqlite", "postgresql")
URL_ENV = "HYBRIDCAL_TEST_POSTGRES_URL"
REQUIRE_ENV = "HYBRIDCAL_REQUIRE_POSTGRES"


def postgres_admin_url() -> str | None:
    return os.environ.get(URL_ENV, "").strip() or None


def postgres_required() -> bool:
    """Whether a missing PostgreSQL fails the PostgreSQL cases instead of skipping them (CI)."""
    return os.environ.get(REQUIRE_ENV, "").strip().lower() in ("1", "true", "yes", "on")


def _unavailable(reason: str):
    if postgres_required():
        pytest.fail(f"{REQUIRE_ENV} is set, but the PostgreSQL tests cannot run: {reason}", pytrace=False)
    pytest.skip(f"PostgreSQL tests skipped: {reason} (run them with `make test-postgres`)")


def _admin_engine():
    url = postgres_admin_url()
    if url is None:
        _unavailable(f"{URL_ENV} is not set")
    try:
        import psycopg  # noqa: F401  (the driver of postgresql+psycopg URLs)
        from sqlalchemy import create_engine
    except ImportError as exc:
        _unavailable(f"{exc} (pip install -e '.[dev]')")
    engine = create_engine(url, isolation_level="AUTOCOMMIT", pool_size=1)
    try:
        with engine.connect() as conn:
            conn.exec_driver_sql("SELECT 1")
    except Exception as exc:  # the server is down or the URL is wrong: say which
        engine.dispose()
        _unavailable(f"cannot connect to {URL_ENV}: {str(exc).splitlines()[0]}")
    return engine


@contextmanager
def postgres_database(tag: str = "db") -> Iterator[str]:
    """A new, empty PostgreSQL database (URL), dropped at the end."""
    from sqlalchemy.engine import make_url

    admin = _admin_engine()
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    name = re.sub(r"[^a-z0-9_]", "_", f"hc_{worker}_{tag}_{uuid.uuid4().hex[:8]}".lower())[:63]
    try:
        with admin.connect() as conn:
            conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
        try:
            yield make_url(postgres_admin_url()).set(database=name).render_as_string(hide_password=False)
        finally:
            with admin.connect() as conn:
                conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    finally:
        admin.dispose()


@contextmanager
def database(backend: str, tmp_dir: Path, tag: str = "db") -> Iterator[str]:
    """A new, empty database of ``backend`` ("sqlite": a file in ``tmp_dir``), as a URL."""
    if backend == "sqlite":
        yield f"sqlite:///{Path(tmp_dir).resolve() / f'{tag}.sqlite3'}"
    elif backend == "postgresql":
        with postgres_database(tag) as url:
            yield url
    else:  # pragma: no cover - a typo in a test
        raise ValueError(f"unknown backend {backend!r}")


@contextmanager
def migrated_database(backend: str, tmp_dir: Path, tag: str = "db") -> Iterator[str]:
    """:func:`database`, migrated to the newest revision as the service does on start."""
    from app.db import open_database

    with database(backend, tmp_dir, tag) as url:
        open_database(url).close()
        yield url
