"""Persistence: SQLAlchemy 2 models, the engine (SQLite with WAL and synchronous=FULL, or any URL
such as PostgreSQL) and Alembic migrations."""

from .engine import Database, open_database
from .models import ApiToken, AuditEntry, Base, InForce, PoseRow, RegionRow, ResultRow, SessionRow

__all__ = [
    "ApiToken",
    "AuditEntry",
    "Base",
    "Database",
    "InForce",
    "PoseRow",
    "RegionRow",
    "ResultRow",
    "SessionRow",
    "open_database",
]
