"""Forbidden regions as stored: created and deleted by the surgical plan, loaded into the supervisor.

The geometry is :mod:`app.supervisor.regions`' (``region_from_params``); this module keeps the
rows and hands the supervisor the whole list again after every change. A region's ``frame`` is
``"camera"`` (params in the camera frame) or ``"model"`` (the bone model's CT frame): the
supervisor places a model-frame region with the registration in force, and without one the
region cannot be placed and the clearance is unknown (``placed: false`` here).
"""

from __future__ import annotations

import threading

from sqlalchemy import func, select

from app.db import Database, RegionRow
from app.db.models import MAX_ID
from app.errors import Conflict, NotFound
from app.events import EventHub
from app.supervisor import Supervisor
from app.supervisor.regions import region_from_params

MAX_REGIONS = 1000  # per robot: the supervisor checks every one each tick


FRAMES = ("camera", "model")


def region_json(r: RegionRow, *, placed: bool = False) -> dict:
    """A region as answered; ``placed`` (model-frame regions only): whether a registration places it."""
    out = {
        "id": r.id,
        "name": r.name,
        "kind": r.kind,
        "frame": r.frame,
        "params": r.params,
        "created_at": r.created_at.isoformat(),
    }
    if r.frame == "model":
        out["placed"] = placed
    return out


class RegionService:
    """The forbidden regions of one robot (camera frame, mm), in the database and in force."""

    def __init__(self, db: Database, *, robot_id: str, supervisor: Supervisor, hub: EventHub):
        self.db, self.robot_id, self.supervisor, self.hub = db, robot_id, supervisor, hub
        # One change at a time, from its write to the regions put in force: two creates at once
        # could otherwise both pass the count, or put their snapshots in force in the wrong order
        # (the older one last: a stored region not enforced). One service per robot (its claim on
        # the robot id), so a lock in the process is enough.
        self._changing = threading.Lock()

    def load(self) -> None:
        """Put the stored regions in force in the supervisor (on start and after every change)."""
        with self.db.session() as s:
            rows = s.scalars(select(RegionRow).where(RegionRow.robot_id == self.robot_id).order_by(RegionRow.id)).all()
            camera = [region_from_params(r.kind, r.params, name=r.name) for r in rows if r.frame != "model"]
            model = [region_from_params(r.kind, r.params, name=r.name) for r in rows if r.frame == "model"]
        self.supervisor.set_regions(camera, model)

    @property
    def _placed(self) -> bool:
        return self.supervisor.registration is not None

    def list(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.scalars(select(RegionRow).where(RegionRow.robot_id == self.robot_id).order_by(RegionRow.id))
            return [region_json(r, placed=self._placed) for r in rows]

    def _row(self, s, region_id: int) -> RegionRow:
        row = s.get(RegionRow, region_id) if 0 <= region_id < MAX_ID else None
        if row is None or row.robot_id != self.robot_id:
            raise NotFound(f"no region {region_id}")
        return row

    def get(self, region_id: int) -> dict:
        with self.db.session() as s:
            return region_json(self._row(s, region_id), placed=self._placed)

    def create(self, *, name: str, kind: str, params: dict, actor: str, frame: str = "camera") -> dict:
        """Store a region (its shape checked constructible first) and put it in force; ``frame``
        "model": placed by the registration in force (without one, the clearance is unknown)."""
        if frame not in FRAMES:
            raise ValueError(f"unknown region frame {frame!r}: one of {', '.join(FRAMES)}")
        region_from_params(kind, params, name=name)
        with self._changing:
            with self.db.session() as s:
                n = s.scalar(select(func.count()).where(RegionRow.robot_id == self.robot_id)) or 0
                if n >= MAX_REGIONS:
                    raise Conflict(f"at most {MAX_REGIONS} regions per robot")
                row = RegionRow(
                    robot_id=self.robot_id, name=name, kind=kind, params=params, created_by=actor, frame=frame
                )
                s.add(row)
                s.flush()
                out = region_json(row, placed=self._placed)
            self.load()
        self.hub.publish("regions", change="created", id=out["id"])
        return out

    def delete(self, region_id: int) -> None:
        with self._changing:
            with self.db.session() as s:
                s.delete(self._row(s, region_id))
            self.load()
        self.hub.publish("regions", change="deleted", id=region_id)
