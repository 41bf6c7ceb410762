"""Forbidden regions as stored: created and deleted by the surgical plan, loaded into the supervisor.

The geometry is :mod:`app.supervisor.regions`' (``region_from_params``); this module keeps the
rows and hands the supervisor the whole list again after every change.
"""

from __future__ import annotations

from sqlalchemy import func, select

from app.db import Database, RegionRow
from app.errors import Conflict, NotFound
from app.events import EventHub
from app.supervisor import Supervisor
from app.supervisor.regions import region_from_params

MAX_REGIONS = 1000  # per robot: the supervisor checks every one each tick
MAX_ID = 2**62  # SQLite integers are 64-bit: an id beyond cannot be stored, so it is simply unknown


def region_json(r: RegionRow) -> dict:
    return {"id": r.id, "name": r.name, "kind": r.kind, "params": r.params, "created_at": r.created_at.isoformat()}


class RegionService:
    """The forbidden regions of one robot (camera frame, mm), in the database and in force."""

    def __init__(self, db: Database, *, robot_id: str, supervisor: Supervisor, hub: EventHub):
        self.db, self.robot_id, self.supervisor, self.hub = db, robot_id, supervisor, hub

    def load(self) -> None:
        """Put the stored regions in force in the supervisor (on start and after every change)."""
        with self.db.session() as s:
            rows = s.scalars(select(RegionRow).where(RegionRow.robot_id == self.robot_id).order_by(RegionRow.id)).all()
            shapes = [region_from_params(r.kind, r.params, name=r.name) for r in rows]
        self.supervisor.set_regions(shapes)

    def list(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.scalars(select(RegionRow).where(RegionRow.robot_id == self.robot_id).order_by(RegionRow.id))
            return [region_json(r) for r in rows]

    def _row(self, s, region_id: int) -> RegionRow:
        row = s.get(RegionRow, region_id) if 0 <= region_id < MAX_ID else None
        if row is None or row.robot_id != self.robot_id:
            raise NotFound(f"no region {region_id}")
        return row

    def get(self, region_id: int) -> dict:
        with self.db.session() as s:
            return region_json(self._row(s, region_id))

    def create(self, *, name: str, kind: str, params: dict, actor: str) -> dict:
        """Store a region (its shape checked constructible first) and put it in force."""
        region_from_params(kind, params, name=name)
        with self.db.session() as s:
            n = s.scalar(select(func.count()).where(RegionRow.robot_id == self.robot_id)) or 0
            if n >= MAX_REGIONS:
                raise Conflict(f"at most {MAX_REGIONS} regions per robot")
            row = RegionRow(robot_id=self.robot_id, name=name, kind=kind, params=params, created_by=actor)
            s.add(row)
            s.flush()
            out = region_json(row)
        self.load()
        self.hub.publish("regions", change="created", id=out["id"])
        return out

    def delete(self, region_id: int) -> None:
        with self.db.session() as s:
            s.delete(self._row(s, region_id))
        self.load()
        self.hub.publish("regions", change="deleted", id=region_id)
