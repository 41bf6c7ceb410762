"""Calibration sessions: their poses and results, stored; the best estimate of ``T_a``, ``T_b``.

Everything numeric is the core's (:mod:`calib_core`): a session's poses become the contract's
measurement file and go through the same validation and :func:`calib_core.identification.calibrate`
as ``hybridcal calibrate``, so REST and CLI cannot disagree. Answers are JSON-ready dicts (mm,
rad, ISO times) in the shapes of :mod:`app.api.schemas`.
"""

from __future__ import annotations

import hashlib
import json
import threading
import uuid
from collections.abc import Callable
from datetime import datetime
from typing import NamedTuple

import numpy as np
from sqlalchemy import case, func, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session
from sqlalchemy.orm.attributes import flag_modified

from app.db import Database, InForce, PoseRow, ResultRow, SessionRow
from app.db.models import MAX_ID, storable_text, utcnow
from app.errors import Busy, Conflict, NotFound
from calib_core import se3
from calib_core.errors import HybridCalError, InputError
from calib_core.formats import as_transform, measurements_to_json, parse_measurements, parse_pose, parse_robot
from calib_core.identification import calibrate
from calib_core.robot import HybridRobot
from calib_core.simulate import SimulationConfig

POSE_FIELDS = (
    "q_serial",
    "q_parallel",
    "T_base_flange",
    "points_camera",
    "points_covariance",
    "T_camera_platform",
    "ordered",
    "images",
    "ids",  # contract §7: the pattern point of each row of points_camera (a partly seen ChArUco board)
    "half_turn_ambiguous",
)
# What a pose listing without ``full`` carries: where the robot was (joints or flange pose), ``ordered``, ``images``.
LIST_FIELDS = ("q_serial", "q_parallel", "T_base_flange", "ordered", "images")
QUICK_ESTIMATE_POSES = 6  # from this many poses on, a quick solve beats the nominal values


def pose_json(row: PoseRow, *, full: bool = True) -> dict:
    out = {"index": row.index, "excluded": row.excluded, "source": row.source, "created_at": row.created_at.isoformat()}
    for k in POSE_FIELDS:
        v = getattr(row, k)
        if v is not None and (full or k in LIST_FIELDS):
            out[k] = v
    return out


def session_json(s: SessionRow, pose_count: int, excluded: int) -> dict:
    return {
        "id": s.id,
        "robot_id": s.robot_id,
        "created_at": s.created_at.isoformat(),
        "created_by": s.created_by,
        "pose_count": pose_count,
        "excluded_count": excluded,
        "robot": s.robot,
        "nominal": s.nominal,
    }


class Estimate(NamedTuple):
    """``T_a``, ``T_b`` for planning and inspection, where they come from, and the result (id,
    result file) when they are a result's."""

    T_a: np.ndarray
    T_b: np.ndarray
    source: str
    result: tuple[int, dict] | None = None


class SessionService:
    """The calibration sessions of one robot, in the database; images under ``data_dir``."""

    def __init__(self, db: Database, *, robot_id: str, default_robot: dict):
        self.db, self.robot_id, self.default_robot = db, robot_id, default_robot
        self._quick: dict[str, tuple[str, Estimate]] = {}  # session -> (hash of its used poses, estimate)
        self._quick_lock = threading.Lock()
        # Held from storing an activation to its supervisor's taking it (review.activate_latest):
        # two at once are then in force in the order they are stored.
        self.activation_lock = threading.Lock()

    # --------------------------------------------------------------------------- sessions
    def create(self, actor: str, *, robot: dict | None, nominal: dict | None) -> dict:
        """A new session for ``robot`` (default: the shipped one, with the seed's nominal values)."""
        raw = robot if robot is not None else self.default_robot
        parse_robot(raw)
        if nominal is not None:
            as_transform(nominal.get("T_a"), "nominal.T_a")
            as_transform(nominal.get("T_b"), "nominal.T_b")
        elif robot is None:  # the shipped robot: the seed's nominal values (Table 1)
            cfg = SimulationConfig()
            nominal = {"T_a": cfg.nominal[0].tolist(), "T_b": cfg.nominal[1].tolist()}
        session_id = str(uuid.uuid4())
        with self.db.session() as s:
            s.add(SessionRow(id=session_id, robot_id=self.robot_id, created_by=actor, robot=raw, nominal=nominal))
        return self.get(session_id)

    @staticmethod
    def _session(s: Session, session_id: str) -> SessionRow:
        # An id PostgreSQL cannot even compare (a NUL in it) is no session's: unknown, not an error.
        row = s.get(SessionRow, session_id) if storable_text(session_id) else None
        if row is None:
            raise NotFound(f"no calibration session {session_id!r}")
        return row

    def get(self, session_id: str) -> dict:
        with self.db.session() as s:
            row = self._session(s, session_id)
            latest = s.scalar(select(func.max(ResultRow.id)).where(ResultRow.session_id == session_id))
            counts = self._counts(s, [session_id]).get(session_id, (0, 0))
            return session_json(row, *counts) | {"latest_result_id": latest}

    @staticmethod
    def _counts(s: Session, session_ids: list[str]) -> dict[str, tuple[int, int]]:
        """``{session id: (poses, excluded poses)}`` in one query."""
        rows = s.execute(
            select(PoseRow.session_id, func.count(), func.sum(case((PoseRow.excluded, 1), else_=0)))
            .where(PoseRow.session_id.in_(session_ids))
            .group_by(PoseRow.session_id)
        )
        return {sid: (int(n), int(ex or 0)) for sid, n, ex in rows}

    def list(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.scalars(
                select(SessionRow).where(SessionRow.robot_id == self.robot_id).order_by(SessionRow.created_at)
            ).all()
            counts = self._counts(s, [r.id for r in rows])
            return [session_json(r, *counts.get(r.id, (0, 0))) for r in rows]

    def delete(self, session_id: str) -> None:
        with self.db.session() as s:
            row = self._session(s, session_id)
            in_force = s.scalar(
                select(InForce)
                .join(ResultRow, InForce.result_id == ResultRow.id)
                .where(ResultRow.session_id == session_id)
            )
            if in_force is not None:
                raise Conflict("this session's result is the calibration in force: activate another one first")
            s.delete(row)
        with self._quick_lock:
            self._quick.pop(session_id, None)

    def robot(self, session_id: str) -> HybridRobot:
        with self.db.session() as s:
            return parse_robot(self._session(s, session_id).robot)

    def has_flange_poses(self, session_id: str) -> bool:
        """Whether the session's poses are flange poses (contract §8; its first pose decides)."""
        with self.db.session() as s:
            self._session(s, session_id)
            first = s.scalar(select(PoseRow).where(PoseRow.session_id == session_id).order_by(PoseRow.index).limit(1))
            return first is not None and first.T_base_flange is not None

    def require_kinematics(self, session_id: str, what: str) -> HybridRobot:
        """The session's robot, if ``what`` (planning, a capture) can use its kinematics; else
        :class:`Conflict`: a robot known only by the flange poses it reports cannot be moved to a pose."""
        robot = self.robot(session_id)
        if robot.serial is None or robot.parallel is None or self.has_flange_poses(session_id):
            raise Conflict(
                f"{what} needs the robot's joint kinematics, and this session's robot is known only by the "
                "flange poses it reports (contract §8): add its poses with T_base_flange instead"
            )
        return robot

    # ------------------------------------------------------------------------------ poses
    def add_pose(self, session_id: str, pose: dict, *, source: str = "api") -> dict:
        """Validate one pose against the session's robot (shapes, limits, stroke) and store it.

        Returns after the commit: a 201 for it means the pose is on disk."""
        with self.db.session() as s:
            raw_robot = self._session(s, session_id).robot
        flange = parse_pose(
            {k: v for k, v in pose.items() if v is not None}, parse_robot(raw_robot), "pose"
        ).is_flange_pose
        for _ in range(20):  # two writers may pick the same next index: the loser retries
            try:
                with self.db.session() as s:
                    self._session(s, session_id)  # still there
                    self._check_same_kind(s, session_id, flange=flange)
                    last = s.scalar(select(func.max(PoseRow.index)).where(PoseRow.session_id == session_id))
                    row = PoseRow(
                        session_id=session_id,
                        index=0 if last is None else last + 1,
                        source=source,
                        ordered=bool(pose.get("ordered", True)),
                        **{k: pose.get(k) for k in POSE_FIELDS if k not in ("ordered", "half_turn_ambiguous")},
                        half_turn_ambiguous=True if pose.get("half_turn_ambiguous") else None,
                    )
                    s.add(row)
                    s.flush()
                    out = pose_json(row)
                return out  # committed: durable
            except IntegrityError:
                continue
        raise Busy("too many concurrent writes to this session; try again")

    @staticmethod
    def _check_same_kind(s: Session, session_id: str, *, flange: bool) -> None:
        """Refuse a joint pose in a session of flange poses and vice versa (contract §8: the two
        models differ, so one solve cannot take both)."""
        first = s.scalar(select(PoseRow).where(PoseRow.session_id == session_id).order_by(PoseRow.index).limit(1))
        if first is not None and (first.T_base_flange is not None) != flange:
            have, given = ("flange poses", "joint values") if not flange else ("joint poses", "a flange pose")
            raise Conflict(
                f"this session holds {have}; a pose with {given} cannot join them (one solve cannot mix "
                "joint and flange poses): start another session for it"
            )

    def poses(self, session_id: str, *, full: bool = True) -> list[dict]:
        with self.db.session() as s:
            self._session(s, session_id)
            rows = s.scalars(select(PoseRow).where(PoseRow.session_id == session_id).order_by(PoseRow.index)).all()
            return [pose_json(r, full=full) for r in rows]

    def _pose(self, s: Session, session_id: str, index: int) -> PoseRow:
        self._session(s, session_id)
        row = None
        if 0 <= index < MAX_ID:
            row = s.scalar(select(PoseRow).where(PoseRow.session_id == session_id, PoseRow.index == index))
        if row is None:
            raise NotFound(f"session {session_id} has no pose {index}")
        return row

    def get_pose(self, session_id: str, index: int) -> dict:
        with self.db.session() as s:
            return pose_json(self._pose(s, session_id, index))

    def set_excluded(self, session_id: str, index: int, *, excluded: bool) -> dict:
        with self.db.session() as s:
            row = self._pose(s, session_id, index)
            row.excluded = excluded
            return pose_json(row)

    def delete_pose(self, session_id: str, index: int) -> None:
        with self.db.session() as s:
            s.delete(self._pose(s, session_id, index))

    # ------------------------------------------------------------------------ measurement
    def measurement_file(self, session_id: str, *, include_excluded: bool = False) -> tuple[dict, list[int]]:
        """The contract's measurement file (§2) of the session, and the pose indices in it."""
        with self.db.session() as s:
            sess = self._session(s, session_id)
            rows = s.scalars(select(PoseRow).where(PoseRow.session_id == session_id).order_by(PoseRow.index)).all()
            used = [r for r in rows if include_excluded or not r.excluded]
            poses = [
                {k: getattr(r, k) for k in POSE_FIELDS if getattr(r, k) is not None and k != "images"} for r in used
            ]
            nominal, raw = sess.nominal, sess.robot
        meas = measurements_to_json(raw, poses)
        if nominal is not None:
            meas["nominal"] = nominal
        return meas, [r.index for r in used]

    def nominal_twists(self, session_id: str) -> dict | None:
        """The session's nominal ``T_a``, ``T_b`` as twists ``(v, w)`` (mm, rad), or None."""
        with self.db.session() as s:
            nominal = self._session(s, session_id).nominal
        if nominal is None:
            return None
        return {k: se3.log_se3(np.asarray(nominal[T], float)).tolist() for k, T in (("xi_a", "T_a"), ("xi_b", "T_b"))}

    # ---------------------------------------------------------------------------- results
    def solve(
        self,
        session_id: str,
        actor: str,
        *,
        method: str = "points-ml",
        robust: str | None = None,
        robot_noise: str = "auto",
        on_iteration: Callable[[dict], None] | None = None,
    ) -> dict:
        """Identify ``T_a``, ``T_b`` from the session's used poses; store and return the result
        file (§3) with ``pose_indices`` (the session's poses it used) and ``result_id``."""
        meas, indices = self.measurement_file(session_id)
        if len(indices) < 3:
            raise InputError(f"the session has {len(indices)} usable poses; at least 3 are needed")
        ms = parse_measurements(meas)
        result = calibrate(
            ms, method=method, robust=robust, robot_noise=robot_noise, on_iteration=on_iteration
        ).to_json()
        result["pose_indices"] = indices
        with self.db.session() as s:
            row = ResultRow(session_id=session_id, created_by=actor, method=method, pose_indices=indices, result=result)
            s.add(row)
            s.flush()  # assigns the id
            result = {**result, "result_id": row.id}
            row.result = result
            flag_modified(row, "result")  # the JSON column does not track changes inside the dict
        return result

    def latest_result(self, session_id: str) -> tuple[int, dict]:
        with self.db.session() as s:
            self._session(s, session_id)
            row = s.scalar(select(ResultRow).where(ResultRow.session_id == session_id).order_by(ResultRow.id.desc()))
            if row is None:
                raise NotFound(f"session {session_id} has not been solved yet")
            return row.id, row.result

    def record_activation(self, result_id: int, actor: str) -> datetime:
        """Make ``result_id`` the robot's calibration in force (on disk); returns when.

        One statement, an upsert: a read, then an insert or an update, let two first activations
        at once both insert, and the second was a 500 (a unique violation on PostgreSQL, on SQLite
        too, or a stale snapshot there)."""
        now = utcnow()
        upsert = {"postgresql": postgresql.insert, "sqlite": sqlite.insert}.get(self.db.engine.dialect.name)
        with self.db.session() as s:
            if upsert is None:  # another server's dialect: read, then write
                row = s.get(InForce, self.robot_id)
                if row is None:
                    s.add(InForce(robot_id=self.robot_id, result_id=result_id, activated_by=actor, activated_at=now))
                else:
                    row.result_id, row.activated_by, row.activated_at = result_id, actor, now
                return now
            values = {"result_id": result_id, "activated_by": actor, "activated_at": now}
            stmt = upsert(InForce).values(robot_id=self.robot_id, **values)
            s.execute(stmt.on_conflict_do_update(index_elements=[InForce.robot_id], set_=values))
        return now

    def in_force(self) -> tuple[int, dict, datetime] | None:
        """The robot's calibration in force as stored: ``(result id, result file, activated at)``."""
        with self.db.session() as s:
            row = s.get(InForce, self.robot_id)
            if row is None:
                return None
            res = s.get(ResultRow, row.result_id)
            return res.id, res.result, row.activated_at

    # --------------------------------------------------------------------------- estimates
    def estimate(self, session_id: str, meas: dict | None = None) -> Estimate:
        """The best ``T_a``, ``T_b`` known (and where they come from): the latest result, else a
        quick solve of the poses so far (from 6 on: the nominal values can be ~100 mm off), else
        the nominal. A quick solve is kept per session for the same poses: the dashboard's
        refreshes, a selection in the 3D scene and the next capture's planning ask for it again.
        ``meas``: the session's measurement file, if the caller has it already."""
        try:
            rid, res = self.latest_result(session_id)
            return Estimate(np.asarray(res["T_a"]), np.asarray(res["T_b"]), f"result {rid}", (rid, res))
        except NotFound:
            pass
        if meas is None:
            meas = self.measurement_file(session_id)[0]
        if len(meas["poses"]) >= QUICK_ESTIMATE_POSES:
            key = hashlib.sha1(json.dumps(meas["poses"]).encode()).hexdigest()
            with self._quick_lock:
                cached = self._quick.get(session_id)
            if cached is not None and cached[0] == key:
                return cached[1]
            try:
                cal = calibrate(parse_measurements(meas))
            except HybridCalError:
                pass  # not determined yet: plan from the nominal values
            else:
                est = Estimate(cal.T_a, cal.T_b, f"quick estimate from {len(meas['poses'])} poses")
                with self._quick_lock:
                    self._quick[session_id] = (key, est)
                return est
        if meas.get("nominal") is not None:
            return Estimate(np.asarray(meas["nominal"]["T_a"]), np.asarray(meas["nominal"]["T_b"]), "nominal")
        raise Conflict("the session has neither nominal values nor a result to plan poses from")
