"""Persistence: the migrated schema is the models' schema, SQLite is durable, tokens are hashed.

The tests taking ``db_url`` (one migrated database per module and backend: tests/conftest.py) or
``backend`` run on SQLite and on PostgreSQL (tests/db_backends.py)."""

from __future__ import annotations

import sqlite3

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from sqlalchemy import inspect, select

from app.auth import authenticate, create_token, token_hash
from app.db import ApiToken, Base, open_database
from tests.db_backends import database


def test_the_migrations_create_exactly_the_models_schema(db_url):
    db = open_database(db_url)
    with db.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == [], diff
    names = set(inspect(db.engine).get_table_names())
    assert set(Base.metadata.tables) <= names and "alembic_version" in names


def test_migrating_twice_changes_nothing_and_keeps_the_data(db_url):
    db = open_database(db_url)
    token = create_token(db, "surgeon", "dr. a")
    db.close()
    db = open_database(db_url)  # a restart migrates again
    p = authenticate(db, token)
    assert p is not None and p.role == "surgeon" and p.label == "dr. a"


def test_sqlite_runs_in_wal_mode_with_full_sync_and_foreign_keys(tmp_path):
    db = open_database(f"sqlite:///{tmp_path / 'c.sqlite3'}")
    with db.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_tokens_are_stored_only_as_their_hash(tmp_path):
    path = tmp_path / "d.sqlite3"
    db = open_database(f"sqlite:///{path}")
    token = create_token(db, "admin")
    with db.session() as s:
        rows = s.scalars(select(ApiToken)).all()
        assert [r.token_hash for r in rows] == [token_hash(token)]
    db.close()
    raw = b"".join(p.read_bytes() for p in tmp_path.iterdir() if p.name.startswith("d.sqlite3"))
    assert token.encode() not in raw
    con = sqlite3.connect(path)
    assert con.execute("select count(*) from api_tokens where token_hash = ?", (token_hash(token),)).fetchone() == (1,)


def _revoke(db, token: str) -> None:
    with db.session() as s:
        s.scalars(select(ApiToken).where(ApiToken.token_hash == token_hash(token))).one().revoked = True


def test_a_wrong_revoked_or_oversized_token_is_not_authenticated(db_url):
    db = open_database(db_url)
    token = create_token(db, "observer")
    assert authenticate(db, token).role == "observer"
    assert authenticate(db, token + "x") is None
    assert authenticate(db, "") is None
    assert authenticate(db, "a" * 10_000) is None
    _revoke(db, token)
    assert authenticate(db, token) is None


def test_the_token_cache_answers_from_memory_and_forgets_a_revoked_token_after_its_ttl(db_url):
    from app.auth import TokenCache

    db = open_database(db_url)
    token = create_token(db, "technician")
    now = [100.0]  # the cache's clock, stepped by the test (a busy machine cannot age it early)
    cache = TokenCache(db, ttl_s=0.2, clock=lambda: now[0])
    assert cache.authenticate(token).role == "technician"
    _revoke(db, token)
    now[0] += 0.19
    assert cache.authenticate(token) is not None  # still cached: revocation takes up to ttl_s
    now[0] += 0.02
    assert cache.authenticate(token) is None
    assert cache.authenticate("hc_" + "x" * 40) is None and len(cache._hits) == 0  # misses are not cached


def test_four_processes_opening_a_new_database_at_once_all_succeed(backend, tmp_path):
    """``hybridcal token create`` for four roles at once on a new data folder (or a new server
    database): one migrates, the others wait for it (without the lock two of them created the
    same tables)."""
    import subprocess
    import sys

    # Each imports, says so, and opens the database only when all four are told to: they collide
    # on every run, whatever the machine's load did to their imports.
    code = (
        "import sys; from app.db import open_database; print('ready', flush=True); sys.stdin.readline(); "
        "open_database(sys.argv[1])"
    )
    # PostgreSQL: one round (the four collide in it); SQLite: three, as before.
    for i in range(3 if backend == "sqlite" else 1):
        with database(backend, tmp_path, f"g{i}") as url:
            args = [sys.executable, "-c", code, url]
            procs = [
                subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
                for _ in range(4)
            ]
            assert [p.stdout.readline() for p in procs] == [b"ready\n"] * 4
            for p in procs:
                p.stdin.write(b"go\n")
                p.stdin.flush()
            errors = [p.communicate(timeout=60)[1].decode() for p in procs]
            assert all(p.returncode == 0 for p in procs), errors


def test_a_token_label_is_refused_where_its_actor_would_not_fit_the_stored_columns(db_url):
    """Who acted (``role:label``) is stored in 64-character columns, which PostgreSQL holds to their
    length: a longer label made every write of its token a 500 there. The longest label allowed
    fits beside the longest role; one more character (or a NUL) is refused with the reason."""
    from app.auth import MAX_LABEL, ROLES, Principal
    from app.db import SessionRow
    from calib_core.errors import InputError

    db = open_database(db_url)
    role = max(ROLES, key=len)
    for label in ("x" * (MAX_LABEL + 1), "a\x00b"):
        with pytest.raises(InputError, match="label"):
            create_token(db, role, label)
    token = create_token(db, role, "y" * MAX_LABEL)
    actor = authenticate(db, token).actor
    assert actor == Principal(0, role, "y" * MAX_LABEL).actor and len(actor) == 64
    with db.session() as s:
        s.add(SessionRow(id="label-test", robot_id="or-1", created_by=actor, robot={}))
    with db.session() as s:
        assert s.get(SessionRow, "label-test").created_by == actor


def test_activations_at_once_all_succeed_and_one_is_in_force(db_url):
    """Eight activations at once, on a robot with none in force yet, then on one with: each one
    stores (a read-then-insert let two first ones both insert; the loser was a 500)."""
    import threading

    from app.db import ResultRow, SessionRow
    from app.services.sessions import SessionService

    db = open_database(db_url)
    with db.session() as s:
        s.add(SessionRow(id="activations", robot_id="or-9", created_by="t", robot={}))
        s.flush()
        result = {"session_id": "activations", "created_by": "t", "method": "m", "pose_indices": [], "result": {}}
        rows = [ResultRow(**result) for _ in range(8)]
        s.add_all(rows)
        s.flush()
        result_ids = [r.id for r in rows]
    errors: list[str] = []
    for robot in ("or-9", "or-9", "or-10"):
        service = SessionService(db, robot_id=robot, default_robot={})
        barrier = threading.Barrier(len(result_ids))

        def activate(rid: int, service=service, barrier=barrier) -> None:
            barrier.wait()
            try:
                service.record_activation(rid, f"technician:{rid}")
            except Exception as exc:  # the test's finding: which one, and why
                errors.append(f"{type(exc).__name__}: {str(exc).splitlines()[0]}")

        threads = [threading.Thread(target=activate, args=(rid,)) for rid in result_ids]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert not errors, errors
        result_id, _, _ = service.in_force()
        assert result_id in result_ids


def test_connections_closed_by_the_server_are_replaced_before_the_next_write():
    """A PostgreSQL restart (or a failover, or a dropped idle connection) closes the pool's
    connections under it: the next audit entry, the next token check still succeed. (PostgreSQL
    only: no server closes SQLite's.)"""
    from sqlalchemy import create_engine, text

    from app.services.audit import AuditStore
    from tests.db_backends import postgres_admin_url, postgres_database

    with postgres_database("pre_ping") as url:
        db = open_database(url)
        token = create_token(db, "surgeon", "restart")
        store = AuditStore(db, robot_id="or-pre-ping")
        store.append({"seq": 0, "hash": "0" * 64, "event": "before"})
        admin = create_engine(postgres_admin_url(), isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            killed = conn.execute(
                text("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE datname = :d"),
                {"d": db.engine.url.database},
            ).scalar()
        admin.dispose()
        assert killed >= 1  # the pool's connection was one of them
        store.append({"seq": 1, "hash": "1" * 64, "event": "after"})
        assert [e["event"] for e in store.entries()] == ["before", "after"]
        assert authenticate(db, token).label == "restart"
        db.close()


def test_token_create_stores_the_token_and_keeps_the_urls_password_out_of_its_output(backend, db_url, tmp_path, capsys):
    """``hybridcal token create --database-url URL``: the token on stdout works; stderr names the
    database without the URL's password (it lands in terminal scrollback and CI logs); a label
    too long to store is one line and exit 2."""
    from sqlalchemy.engine import make_url

    from app.cli import main

    url = db_url
    if backend == "postgresql":  # the test cluster trusts its socket: any password is accepted
        url = make_url(db_url).set(password="s3cret-pw").render_as_string(hide_password=False)
    args = ["token", "create", "--role", "observer", "--label", "ci", "--data-dir", str(tmp_path)]
    assert main([*args, "--database-url", url]) == 0
    out, err = capsys.readouterr()
    assert authenticate(open_database(db_url), out.strip()).label == "ci"
    assert "s3cret-pw" not in err and "stored hashed in" in err, err
    assert main([*args[:-4], "--label", "x" * 60, "--data-dir", str(tmp_path), "--database-url", url]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and "label" in err, err


def test_a_database_that_cannot_be_opened_is_one_line_from_token_create_and_serve(backend, db_url, tmp_path, capsys):
    """A malformed URL, a driver that is not installed, a server database that does not exist:
    one line naming the database (without its password) and exit 2, before anything starts; it
    was a traceback (and from serve, one of the service's startup)."""
    from sqlalchemy.engine import make_url

    from app.cli import main

    if backend == "sqlite":
        urls = ["not a url", "mysql://who:s3cret-pw@db/x"]  # MySQLdb is not installed
    else:
        urls = [make_url(db_url).set(database="hc_no_such_db", password="s3cret-pw").render_as_string(False)]
    ports = ["--port", "0", "--viewer-port", "0", "--data-dir", str(tmp_path)]
    for url in urls:
        for args in (["token", "create", "--role", "observer"], ["serve", "--sim", *ports]):
            assert main([*args, "--database-url", url]) == 2, (args, url)
            out, err = capsys.readouterr()
            lines = err.strip().splitlines()
            assert len(lines) == 1 and lines[0].startswith("hybridcal: error: cannot open the database"), err
            assert "s3cret-pw" not in err and out == "", err
