"""The engine and its migrations.

SQLite (the default) runs in WAL mode with ``synchronous=FULL``: a commit is on disk when it
returns, so a pose acknowledged with 201 survives a killed process or a power cut. The schema is
brought to the newest Alembic revision on every start (a new file is created from scratch).
"""

from __future__ import annotations

import fcntl
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from calib_core.errors import InputError

MIGRATIONS = Path(__file__).resolve().parent.parent / "migrations"
# The key of the PostgreSQL advisory lock that serialises migrations (any constant: "hybr").
MIGRATION_LOCK_KEY = 0x68796272


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=FULL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=5000")
    cur.close()


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


class Database:
    """An engine, a session factory, and ``session()`` as a transaction scope."""

    def __init__(self, url: str):
        self.url = url
        kwargs: dict = {}
        if url.startswith("sqlite"):
            kwargs["connect_args"] = {"check_same_thread": False, "timeout": 5}
        else:
            # A server's connections can be closed under the pool (the server restarted or failed
            # over, an idle connection dropped): each is checked when taken, so the next write (an
            # e-stop's audit entry) gets a live one instead of failing.
            kwargs["pool_pre_ping"] = True
        self.engine: Engine = create_engine(url, **kwargs)
        if url.startswith("sqlite"):
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._factory = sessionmaker(self.engine, expire_on_commit=False)

    def migrate(self) -> None:
        """Upgrade the schema to the newest revision (creates the tables on a new database)."""
        with self.engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                # Two processes migrating a new database at once both saw no tables and both created
                # them: the second failed on the first's (concurrent DDL is not serialised). The
                # lock is the transaction's: the next one migrates after this one committed, from
                # the revision it left.
                conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({MIGRATION_LOCK_KEY})")
            cfg = alembic_config(self.url)
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, "head")

    @contextmanager
    def session(self):
        """A transaction: committed on success (durable on return), rolled back on error."""
        s: Session = self._factory()
        try:
            yield s
            s.commit()
        except BaseException:
            s.rollback()
            raise
        finally:
            s.close()

    def close(self) -> None:
        self.engine.dispose()


class DatabaseUnavailable(InputError):
    """The database cannot be opened: a malformed URL, a driver not installed, a server that does
    not answer or refuses the login, a schema that cannot be migrated. The CLI says it in one line."""


def open_database(url: str) -> Database:
    """Open ``url`` (creating the SQLite file's folder), migrate it, and return it.

    Two processes opening a new SQLite file at once (``hybridcal token create`` ×4) would both
    create the tables; an exclusive lock on a file beside the database serialises the migration
    (on PostgreSQL an advisory lock does: :meth:`Database.migrate`)."""
    try:
        db = Database(url)
        if url.startswith("sqlite:///"):
            path = Path(url.removeprefix("sqlite:///"))
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path.with_name(path.name + ".migrate.lock"), "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                db.migrate()
        else:
            db.migrate()
    except (ArgumentError, ImportError, DBAPIError) as exc:
        raise DatabaseUnavailable(f"cannot open the database {_shown(url)}: {_first_line(exc)}") from None
    return db


def _shown(url: str) -> str:
    """``url`` without its password (error messages end up in logs)."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "(not a database URL)"


def _first_line(exc: BaseException) -> str:
    orig = getattr(exc, "orig", None) or exc  # the driver's own message, without SQLAlchemy's SQL dump
    lines = str(orig).strip().splitlines()
    return lines[0] if lines else type(orig).__name__
