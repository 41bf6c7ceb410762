"""Tables. Arrays are stored as JSON (lists of numbers, mm and rad as in the contract's files);
times are timezone-aware UTC. The initial Alembic revision creates exactly these tables (a test
compares the two)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import ClassVar

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    String,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

#: Ids and pose indices are INTEGER columns: 32-bit on PostgreSQL (64-bit on SQLite). An id from
#: 2**31 on cannot exist, and asking PostgreSQL for one is an error ("integer out of range"), not
#: a miss: the services answer it as unknown without asking.
MAX_ID = 2**31


def storable_text(value: str) -> bool:
    """Whether ``value`` fits a text column: PostgreSQL's text holds no NUL character (SQLite's does)."""
    return "\x00" not in value


def utcnow() -> datetime:
    return datetime.now(UTC)


NullableJSON = JSON(none_as_null=True)  # Python None is SQL NULL, not the JSON text 'null'


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC in and out. SQLite keeps no zone and hands back naive times; PostgreSQL
    keeps it; either way the application only ever sees aware UTC datetimes."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value, dialect):
        if value is not None and value.tzinfo is None:
            raise ValueError("naive datetime: give a timezone-aware (UTC) time")
        return None if value is None else value.astimezone(UTC)

    def process_result_value(self, value, dialect):
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    type_annotation_map: ClassVar = {dict: JSON, list: JSON}


class SessionRow(Base):
    """One calibration procedure: the robot description and nominal values it started from."""

    __tablename__ = "calibration_sessions"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    robot_id: Mapped[str] = mapped_column(String(64), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))
    robot: Mapped[dict] = mapped_column(JSON)
    nominal: Mapped[dict | None] = mapped_column(NullableJSON, nullable=True)
    poses: Mapped[list[PoseRow]] = relationship(
        back_populates="session", order_by="PoseRow.index", cascade="all, delete-orphan"
    )


class PoseRow(Base):
    """One pose of a session (contract §2 item) and where it came from."""

    __tablename__ = "poses"
    __table_args__ = (UniqueConstraint("session_id", "index"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("calibration_sessions.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)  # 0, 1, … in capture order; never reused in a session
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    q_serial: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)  # None for a flange pose
    q_parallel: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)
    T_base_flange: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)  # contract §8
    points_camera: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)
    points_covariance: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)
    T_camera_platform: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)
    ordered: Mapped[bool] = mapped_column(Boolean, default=True)
    images: Mapped[dict | None] = mapped_column(NullableJSON, nullable=True)  # {"left": path, "right": path}
    ids: Mapped[list | None] = mapped_column(NullableJSON, nullable=True)  # pattern point of each point (§7)
    half_turn_ambiguous: Mapped[bool | None] = mapped_column(Boolean, nullable=True)  # contract §7; None = false
    source: Mapped[str] = mapped_column(String(32), default="api")  # "api" or "capture"
    excluded: Mapped[bool] = mapped_column(Boolean, default=False)
    session: Mapped[SessionRow] = relationship(back_populates="poses")


class ResultRow(Base):
    """A solve of a session: the result file (contract §3) as returned."""

    __tablename__ = "results"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("calibration_sessions.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))
    method: Mapped[str] = mapped_column(String(32))
    pose_indices: Mapped[list] = mapped_column(JSON)  # the poses it used
    result: Mapped[dict] = mapped_column(JSON)


class InForce(Base):
    """The calibration in force per robot (one row per robot, replaced on activation)."""

    __tablename__ = "calibration_in_force"
    robot_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    result_id: Mapped[int] = mapped_column(ForeignKey("results.id"))
    activated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    activated_by: Mapped[str] = mapped_column(String(64))


class RegionRow(Base):
    """A forbidden region as stored: its kind and params (mm, in its ``frame``: "camera", or
    "model" for a region of the bone model's (CT) frame, placed by the registration in force),
    from which :func:`app.supervisor.regions.region_from_params` makes the shape the supervisor checks."""

    __tablename__ = "regions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(64), index=True)
    name: Mapped[str] = mapped_column(String(128))
    kind: Mapped[str] = mapped_column(String(16))
    params: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    created_by: Mapped[str] = mapped_column(String(64))
    frame: Mapped[str] = mapped_column(String(16), default="camera", server_default="camera")


class BoneModelRow(Base):
    """A bone model (the CT's segmented surface, model frame, mm), stored losslessly: ``mesh`` is
    an ``.npz`` of float64 ``vertices`` (V, 3) and int64 ``faces`` (F, 3)."""

    __tablename__ = "bone_models"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(64), index=True)
    name: Mapped[str] = mapped_column(String(255))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    operator: Mapped[str] = mapped_column(String(64))
    n_vertices: Mapped[int] = mapped_column(Integer)
    n_faces: Mapped[int] = mapped_column(Integer)
    bounds: Mapped[list] = mapped_column(JSON)  # [[x, y, z] min, [x, y, z] max], mm
    mesh: Mapped[bytes] = mapped_column(LargeBinary)


class RegistrationRow(Base):
    """A registration of the patient's anatomy (contract §9): its inputs and the answer as given,
    and its state: ``proposed`` → ``accepted`` (in force; at most one per robot) → ``superseded``
    by the next accepted one, or ``rejected``."""

    __tablename__ = "registrations"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    robot_id: Mapped[str] = mapped_column(String(64), index=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    operator: Mapped[str] = mapped_column(String(64))
    state: Mapped[str] = mapped_column(String(16), default="proposed")
    decided_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    decided_by: Mapped[str | None] = mapped_column(String(64), nullable=True)
    model_id: Mapped[int | None] = mapped_column(ForeignKey("bone_models.id"), nullable=True)
    method: Mapped[str] = mapped_column(String(32))
    n_fiducials: Mapped[int] = mapped_column(Integer)  # all given, the excluded ones included
    fre_mm: Mapped[float] = mapped_column(Float)
    fle_mm: Mapped[float] = mapped_column(Float)
    check_rms_mm: Mapped[float | None] = mapped_column(Float, nullable=True)
    answer: Mapped[dict] = mapped_column(JSON)  # the 201 body, its "inputs" included (re-fit, audit)


class AuditEntry(Base):
    """One entry of the supervisor's hash-chained log, exactly as it was chained."""

    __tablename__ = "audit_log"
    robot_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    hash: Mapped[str] = mapped_column(String(64))
    entry: Mapped[dict] = mapped_column(JSON)


class ApiToken(Base):
    """An API token, stored as its SHA-256 only (the token itself is shown once)."""

    __tablename__ = "api_tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    label: Mapped[str] = mapped_column(String(128), default="")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
