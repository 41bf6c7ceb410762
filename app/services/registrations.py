"""Registrations of the patient's anatomy (contract §9): fitted by the core, stored, decided on.

Everything numeric is :func:`calib_core.anatomy.register`'s, so REST and ``hybridcal register``
cannot disagree; every refusal is the core's :class:`~calib_core.errors.InputError` (one line,
422) and nothing is stored on a refusal. Around the core's result (``Registration.to_json()``)
the answer adds what the dashboard and the 3D scene need: the fiducials left out of the fit
(``excluded``) with their residual under the fit, touch-verification check points (not in the
fit) with their error ``|T·model − measured|``, the surface points' distances from the bone, and
the inputs as given (so a registration can be audited or fitted again).

States: ``proposed`` (new) → ``accepted`` (in force: it places the model-frame regions; the one
before becomes ``superseded``) and ``rejected`` (from any state but rejected; rejecting the one
in force withdraws it). Each is stored first (it survives a restart) and then put in the
supervisor, whose audit chain records ``registration_accepted`` / ``registration_withdrawn``
with the actor. Answers are JSON-ready dicts (mm, ISO times) in the shapes of :mod:`app.api.schemas`.
"""

from __future__ import annotations

import hashlib
import json
import threading
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import defer

from app.db import Database, RegistrationRow
from app.db.models import MAX_ID, utcnow
from app.errors import Conflict, NotFound
from app.events import EventHub
from app.supervisor import RegistrationInForce, Supervisor
from calib_core.anatomy import SurfaceIndex, mesh_from_arrays, register
from calib_core.anatomy.guards import check_pairs, check_points
from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.register import check_covariances
from calib_core.errors import InputError

from .bone_models import BoneModelService

STATES = ("proposed", "accepted", "superseded", "rejected")
RESTORED = "system (restored on start)"


def summary_json(r: RegistrationRow) -> dict:
    return {
        "id": r.id,
        "state": r.state,
        "created_at": r.created_at.isoformat(),
        "operator": r.operator,
        "method": r.method,
        "fre_mm": r.fre_mm,
        "n_fiducials": r.n_fiducials,
        "check_rms_mm": r.check_rms_mm,
        "model_id": r.model_id,
    }


def registration_json(r: RegistrationRow) -> dict:
    """The stored answer with the row's current state and decision."""
    return {
        **r.answer,
        "state": r.state,
        "decided_at": None if r.decided_at is None else r.decided_at.isoformat(),
        "decided_by": r.decided_by,
    }


def audit_summary(answer: dict) -> str:
    """What the audit chain records of a registration put in force: FRE, FLE, the predicted TRE
    per target, the check points' RMS, and the SHA-256 of the stored answer (canonical JSON), so
    that the numbers in the database can be checked against the chain later."""
    digest = hashlib.sha256(json.dumps(answer, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    tre = ", ".join(f"{name} {mm:.3f}" for name, mm in answer.get("predicted_tre_mm", {}).items())
    check = answer.get("check_rms_mm")
    parts = [f"FRE {answer['fre_mm']:.3f} mm", f"FLE {answer['fle_mm']:.3f} mm"]
    if tre:
        parts.append(f"predicted TRE {tre} mm")
    if check is not None:
        parts.append(f"check points RMS {check:.3f} mm")
    return "; ".join(parts) + f"; sha256 {digest}"


def in_force_of(row: RegistrationRow) -> RegistrationInForce:
    """What the supervisor holds of a registration put in force (on accept and on restart alike)."""
    return RegistrationInForce(np.asarray(row.answer["T_camera_model"], float), str(row.id), audit_summary(row.answer))


def _check_points(cp: dict, T: np.ndarray) -> tuple[list[dict], float]:
    """Touch-verification points (model K×3, measured K×3 camera, ``names``): per point the error
    ``|T·model − measured|`` (mm) and the predicted and measured camera points; and their RMS."""
    M = check_points(cp.get("model"), "check points (model)", minimum=1)
    Y = check_points(cp.get("measured"), "check points (measured)", minimum=1)
    if len(M) != len(Y):
        raise InputError(
            f"{len(M)} check points (model) but {len(Y)} (measured): they pair by index, give the same number"
        )
    names = cp.get("names")
    if names is not None and len(names) != len(M):
        raise InputError(f"{len(names)} check point names for {len(M)} check points")
    names = list(names) if names is not None else [f"check_{k + 1}" for k in range(len(M))]
    P = transform_points(T, M)
    err = np.linalg.norm(P - Y, axis=1)
    points = [
        {"name": n, "error_mm": float(e), "measured_camera": y.tolist(), "predicted_camera": p.tolist()}
        for n, e, y, p in zip(names, err, Y, P, strict=True)
    ]
    return points, float(np.sqrt(np.mean(err**2)))


def _excluded(excluded: list[int] | None, n: int) -> list[int]:
    out = sorted(set(excluded or []))
    if len(out) != len(excluded or []):
        raise InputError("excluded: a fiducial index is listed twice")
    bad = [i for i in out if not 0 <= i < n]
    if bad:
        raise InputError(f"excluded: fiducial index {bad[0]} does not exist (0..{n - 1})")
    return out


class RegistrationService:
    """The registrations of one robot's patient, in the database and (the accepted one) in force."""

    def __init__(
        self,
        db: Database,
        *,
        robot_id: str,
        models: BoneModelService,
        supervisor: Supervisor,
        hub: EventHub | None = None,
    ):
        self.db, self.robot_id, self.models, self.supervisor, self.hub = db, robot_id, models, supervisor, hub
        self._decide = threading.Lock()  # accept / reject: the stored state and the supervisor's agree

    def _publish(self, change: str, rid: int, state: str) -> None:
        if self.hub is not None:
            self.hub.publish("registration", change=change, id=rid, state=state)

    # ------------------------------------------------------------------------------ create
    def fit(self, inputs: dict[str, Any]) -> tuple[dict, np.ndarray | None]:
        """The registration of ``inputs`` (the ``POST /registrations`` body as a dict), not stored:
        the answer without id and state, and the inline mesh's arrays if one was given. Raises
        :class:`InputError` (the core's guards, and the inputs' own), :class:`NotFound` (model id)."""
        X, Y = check_pairs(inputs.get("model_fiducials"), inputs.get("measured_fiducials"))
        n = len(X)
        excluded = _excluded(inputs.get("excluded"), n)
        left_out = set(excluded)
        kept = [i for i in range(n) if i not in left_out]
        names = inputs.get("fiducial_names")
        if names is not None:
            if len(names) != n:
                raise InputError(f"{len(names)} fiducial names for {n} fiducials")
            if len(set(names)) != n:
                raise InputError("fiducial names must be distinct")
        C = inputs.get("measured_covariances")
        if C is not None:
            C = check_covariances(C, n, "measured_covariances")[kept]
        common = inputs.get("common_error")
        if common is not None:
            R = np.asarray(common.get("rotations"), dtype=float)
            if R.shape != (n, 3, 3):
                raise InputError(f"common_error: expected {n} rotations (one per fiducial), got shape {R.shape}")
            common = (R[kept], common.get("covariance_mm2"))
        model_id, mesh_in = inputs.get("model_id"), inputs.get("mesh")
        if model_id is not None and mesh_in is not None:
            raise InputError("give the bone model as model_id or as an inline mesh, not both")
        S = inputs.get("surface_points")
        index = None
        inline = None
        if model_id is not None:
            index = self.models.surface_index(model_id) if S is not None else None
            if index is None:
                self.models.get(model_id)  # exists (NotFound otherwise)
        elif mesh_in is not None:
            mesh = mesh_from_arrays(mesh_in.get("vertices"), mesh_in.get("faces"))
            inline = (np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64))
            index = SurfaceIndex(mesh) if S is not None else None
        reg = register(
            X[kept],
            Y[kept],
            covariances=C,
            fle_mm=inputs.get("fle_mm"),
            targets=inputs.get("targets"),
            mesh=index,
            surface_points=S,
            names=None if names is None else [names[i] for i in kept],
            common_error=common,
        )
        T = reg.T_camera_model
        out = reg.to_json()
        out["excluded"] = excluded
        out["fitted_indices"] = kept  # residuals_mm (and fiducial_names) follow these indices
        out["excluded_residuals_mm"] = {
            str(i): float(np.linalg.norm(transform_points(T, X[i : i + 1])[0] - Y[i])) for i in excluded
        }
        checks, check_rms = ([], None)
        if inputs.get("check_points") is not None:
            checks, check_rms = _check_points(inputs["check_points"], T)
        out["check_points"], out["check_rms_mm"] = checks, check_rms
        out["fiducials"] = {"model": X.tolist(), "measured": Y.tolist(), "names": names}
        if reg.surface is not None:
            out["surface_points"] = np.asarray(S, float).tolist()
            out["surface_distances_mm"] = reg.surface.distances.tolist()
        return out, inline

    def create(self, inputs: dict[str, Any], actor: str) -> dict:
        """Fit and store a registration (``proposed``); an inline mesh is stored as a bone model
        (its id is the registration's ``model_id``). Nothing is stored on a refusal."""
        out, inline = self.fit(inputs)
        stored_inputs = {k: v for k, v in inputs.items() if v is not None and k != "mesh"}
        with self.db.session() as s:
            model_id = inputs.get("model_id")
            if inline is not None:
                model_id = self.models.store("inline mesh", *inline, actor=actor, session=s)["id"]
                stored_inputs["model_id"] = model_id
            row = RegistrationRow(
                robot_id=self.robot_id,
                operator=actor,
                state="proposed",
                model_id=model_id,
                method=out["method"],
                n_fiducials=len(out["fiducials"]["model"]),
                fre_mm=out["fre_mm"],
                fle_mm=out["fle_mm"],
                check_rms_mm=out["check_rms_mm"],
                answer={},
            )
            s.add(row)
            s.flush()  # the id
            row.answer = {
                **out,
                "id": row.id,
                "created_at": row.created_at.isoformat(),
                "operator": actor,
                "model_id": model_id,
                "inputs": stored_inputs,
            }
            answer = registration_json(row)
        self._publish("created", answer["id"], "proposed")
        return answer

    # ------------------------------------------------------------------------------- reads
    def _row(self, s, rid: int) -> RegistrationRow:
        row = s.get(RegistrationRow, rid) if 0 <= rid < MAX_ID else None
        if row is None or row.robot_id != self.robot_id:
            raise NotFound(f"no registration {rid}")
        return row

    def get(self, rid: int) -> dict:
        """The full stored answer of registration ``rid`` with its state (:class:`NotFound`)."""
        with self.db.session() as s:
            return registration_json(self._row(s, rid))

    def list(self) -> list[dict]:
        with self.db.session() as s:
            rows = s.scalars(
                select(RegistrationRow)
                .options(defer(RegistrationRow.answer))  # the summary columns only: no points, no inputs
                .where(RegistrationRow.robot_id == self.robot_id)
                .order_by(RegistrationRow.id)
            ).all()
            return [summary_json(r) for r in rows]

    def _accepted(self, s) -> RegistrationRow | None:
        return s.scalar(
            select(RegistrationRow).where(
                RegistrationRow.robot_id == self.robot_id, RegistrationRow.state == "accepted"
            )
        )

    def in_force(self) -> dict | None:
        """The accepted registration (the one in force), or None."""
        with self.db.session() as s:
            row = self._accepted(s)
            return None if row is None else registration_json(row)

    def require_in_force(self) -> dict:
        """``GET /registration``: the one in force, else :class:`NotFound`."""
        out = self.in_force()
        if out is None:
            raise NotFound("no registration is in force")
        return out

    # ----------------------------------------------------------------------------- decisions
    def accept(self, rid: int, actor: str) -> dict:
        """Put registration ``rid`` in force (stored, then in the supervisor: audited as
        ``registration_accepted``); the previous one becomes ``superseded``. Accepting the one in
        force again changes nothing. :class:`Conflict` if it is rejected or superseded."""
        with self._decide:
            with self.db.session() as s:
                row = self._row(s, rid)
                if row.state == "accepted":
                    return registration_json(row)
                if row.state in ("rejected", "superseded"):
                    raise Conflict(f"registration {rid} is {row.state}: it cannot be put in force; register again")
                previous = self._accepted(s)
                now = utcnow()
                if previous is not None:
                    previous.state = "superseded"
                row.state, row.decided_at, row.decided_by = "accepted", now, actor
                in_force = in_force_of(row)
                answer = registration_json(row)
            self.supervisor.set_registration(in_force, actor=actor)
        self._publish("accepted", rid, "accepted")
        return answer

    def reject(self, rid: int, actor: str) -> dict:
        """Reject registration ``rid``; if it is in force it is withdrawn (audited as
        ``registration_withdrawn``: ``active`` is left). :class:`Conflict` if already rejected."""
        with self._decide:
            with self.db.session() as s:
                row = self._row(s, rid)
                if row.state == "rejected":
                    raise Conflict(f"registration {rid} is already rejected")
                was_in_force = row.state == "accepted"
                row.state, row.decided_at, row.decided_by = "rejected", utcnow(), actor
                answer = registration_json(row)
            if was_in_force:
                self.supervisor.set_registration(None, actor=actor)
        self._publish("rejected", rid, "rejected")
        return answer

    def restore(self) -> None:
        """On start: put the stored accepted registration in force again (audited, by the system)."""
        with self.db.session() as s:
            row = self._accepted(s)
            if row is None:
                return
            in_force = in_force_of(row)
        self.supervisor.set_registration(in_force, actor=RESTORED)
