"""The engine and its migrations.

SQLite (the default) runs in WAL mode with ``synchronous=FULL``: a commit is on disk when it
returns, so a pose acknowledged with 201 survives a killed process or a power cut. The schema is
brought to the newest Alembic revision on every start (a new file is created from scratch).
"""

from __future__ import annotations

import fcntl
import hashlib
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
# The first key of the per-robot advisory locks of the serving processes (Database.claim): "serv".
SERVE_LOCK_KEY = 0x73657276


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
        self._claim = None  # what holds claim()'s lock: an open file (SQLite) or a connection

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

    def claim(self, robot_id: str) -> None:
        """Claim ``robot_id`` for this process (``hybridcal serve``) until it ends or :meth:`close`.

        One service per robot and database: a second one for the same robot would chain the
        same audit log from its own memory, and every write of one of them (an e-stop's audit
        entry) would collide with the other's (a 500; on the hospital's shared PostgreSQL, two
        operating rooms configured with the same robot id). PostgreSQL: a session advisory lock
        on a connection of its own; SQLite: an exclusive ``flock`` on a file beside the database.
        Either is released by the system when the process dies, however (SIGKILL included).
        :class:`RobotInUse` when another live process holds the claim."""
        if self.url.startswith("sqlite:///"):
            path = Path(self.url.removeprefix("sqlite:///"))
            digest = hashlib.sha256(robot_id.encode()).hexdigest()[:16]
            f = open(path.with_name(f"{path.name}.serve-{digest}.lock"), "w")  # held open: the claim
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.close()
                raise RobotInUse(robot_id, self.url) from None
            self._claim = f
        elif self.engine.dialect.name == "postgresql":
            conn = self.engine.connect()
            got = conn.exec_driver_sql(
                "SELECT pg_try_advisory_lock(%(key)s, hashtext(%(robot)s))", {"key": SERVE_LOCK_KEY, "robot": robot_id}
            ).scalar()
            conn.commit()  # a session lock: it outlives the transaction
            if not got:
                conn.close()
                raise RobotInUse(robot_id, self.url)
            self._claim = conn

    def close(self) -> None:
        if self._claim is not None:
            self._claim.close()
            self._claim = None
        self.engine.dispose()


class DatabaseUnavailable(InputError):
    """The database cannot be opened: a malformed URL, a driver not installed, a server that does
    not answer or refuses the login, a schema that cannot be migrated. The CLI says it in one line."""


class RobotInUse(DatabaseUnavailable):
    """Another live process serves this robot on this database (:meth:`Database.claim`)."""

    def __init__(self, robot_id: str, url: str):
        super().__init__(
            f"robot {robot_id!r} is already served by another process on the database {_shown(url)}: "
            "one service per robot (stop it, or give this one its own HYBRIDCAL_ROBOT_ID)"
        )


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
