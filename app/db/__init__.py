"""Persistence: SQLAlchemy 2 models, the engine (SQLite with WAL and synchronous=FULL, or any URL
such as PostgreSQL) and Alembic migrations."""

from .engine import Database, DatabaseUnavailable, RobotInUse, open_database
from .models import (
    ApiToken,
    AuditEntry,
    Base,
    BoneModelRow,
    InForce,
    PoseRow,
    RegionRow,
    RegistrationRow,
    ResultRow,
    SessionRow,
)

__all__ = [
    "ApiToken",
    "AuditEntry",
    "Base",
    "BoneModelRow",
    "Database",
    "DatabaseUnavailable",
    "InForce",
    "PoseRow",
    "RegionRow",
    "RegistrationRow",
    "ResultRow",
    "RobotInUse",
    "SessionRow",
    "open_database",
]
