"""``/api/v1``: the contract's endpoints (§6) and what the dashboard and hospital tools need.

Handlers are thin: they check the role, call the calibration service, the runtime or the
supervisor, and map the core's typed errors to 4xx with the core's message.
"""

from __future__ import annotations

import asyncio
import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response, WebSocket, WebSocketDisconnect
from sqlalchemy import func, select
from starlette.concurrency import run_in_threadpool

from app.auth import PERMISSIONS, Principal
from app.calibration import review
from app.camera_preview import preview_jpeg
from app.db import AuditEntry, Region
from app.runtime import error_mm_of, region_shape
from app.supervisor import Event, Mode, table_dot, table_json
from app.supervisor.audit import verify

from .schemas import (
    CaptureIn,
    ErrorOut,
    ModeIn,
    PoseIn,
    PosePatch,
    ReasonIn,
    RegionIn,
    SelectionIn,
    SessionIn,
    SolveIn,
)


def _errors(*codes: int) -> dict:
    text = {
        401: "missing or invalid bearer token",
        403: "the role may not do this",
        404: "unknown id",
        409: "refused in the current state (the reason is in detail)",
        413: "request body over the size limit",
        422: "invalid input: pydantic's reasons (a list) or the core's message (a sentence)",
    }
    return {c: {"model": ErrorOut, "description": text[c]} for c in codes}


router = APIRouter(prefix="/api/v1", responses=_errors(401, 403, 404, 409, 413, 422))
# Ids and pose indices: any integer; one no row can have is simply unknown (404). SQLite would
# fail on integers beyond 64 bits, so those are answered before the query.
MAX_ID = 2**62
Id = int


# ------------------------------------------------------------------------------ auth
def _bearer(request: Request) -> str:
    h = request.headers.get("authorization", "")
    scheme, _, token = h.partition(" ")
    return token.strip() if scheme.lower() == "bearer" else ""


async def _principal(tokens, token: str) -> Principal | None:
    """A cache hit is a dict lookup, answered on the event loop; a miss queries the database, in
    the thread pool (a query on the loop would stall every request and the event stream)."""
    if not token:
        return None
    return tokens.cached(token) or await run_in_threadpool(tokens.authenticate, token)


def require(action: str):
    """Dependency: a valid token (401 otherwise) whose role may do ``action`` (403 otherwise)."""

    async def dep(request: Request) -> Principal:  # async: no thread-pool hop (a cache hit is a dict lookup)
        principal = await _principal(request.app.state.tokens, _bearer(request))
        if principal is None:
            raise HTTPException(401, "missing or invalid bearer token", headers={"WWW-Authenticate": "Bearer"})
        if not principal.may(action):
            allowed = ", ".join(sorted(PERMISSIONS[action]))
            raise HTTPException(403, f"role '{principal.role}' may not {action.replace('_', ' ')} (needs {allowed})")
        return principal

    return dep


Reader = Annotated[Principal, Depends(require("read"))]
Technician = Annotated[Principal, Depends(require("calibrate"))]


def _rt(request: Request):
    return request.app.state.runtime


def _cal(request: Request):
    return request.app.state.calibrations


def _outcome(out, request: Request) -> dict:
    if not out.accepted:
        raise HTTPException(409, out.reason)
    return _rt(request).mode_status() | {"reason": out.reason}


# ----------------------------------------------------------------------------- health
@router.get("/health")
async def health() -> dict:
    return {"status": "ok"}


@router.get("/roles")
def roles(_: Reader) -> dict:
    """Which role may do what (``read`` covers every GET)."""
    return {action: sorted(r) for action, r in PERMISSIONS.items()}


@router.get("/me")
def me(p: Reader) -> dict:
    return {"role": p.role, "label": p.label, "may": sorted(a for a in PERMISSIONS if p.may(a))}


# ------------------------------------------------------------------------------ robot
@router.get("/robot")
def robot(request: Request, _: Reader) -> dict:
    rt = _rt(request)
    q, p = rt.hardware.robot.joints()
    cal = rt.calibration
    return {
        "robot_id": rt.robot_id,
        "description": rt.robot_description,
        "simulated": rt.hardware.simulated,
        "q_serial": q.tolist(),
        "q_parallel": p.tolist(),
        "moving": rt.hardware.robot.moving,
        "calibration_in_force": None
        if cal is None
        else {
            "result_id": int(cal.id) if cal.id.isdigit() else cal.id,
            "T_a": cal.T_a.tolist(),
            "T_b": cal.T_b.tolist(),
            "error_mm": cal.error_mm,
        },
    }


@router.get("/tracking")
async def tracking(request: Request, _: Reader) -> dict:
    """The camera tracking's health: rate, latency, gaps, invalid frames, the last failure."""
    return _rt(request).tracking_status()


@router.get("/tool")
async def tool(request: Request, _: Reader) -> dict:
    return _rt(request).tool_status()


# ------------------------------------------------------------------------------- mode
@router.get("/mode")
async def get_mode(request: Request, _: Reader) -> dict:
    return _rt(request).mode_status()


@router.post("/mode")
def post_mode(body: ModeIn, request: Request, p: Annotated[Principal, Depends(require("mode"))]) -> dict:
    return _outcome(_rt(request).supervisor.request(body.target, actor=p.actor, reason=body.reason), request)


@router.post("/mode/estop")
async def estop(
    request: Request, p: Annotated[Principal, Depends(require("estop"))], body: ReasonIn | None = None
) -> dict:
    """Always accepted, from any authenticated role: latches ``fault``.

    Runs on the event loop itself (no thread-pool hop): the supervisor's e-stop is a table lookup
    and one audit commit (a few ms of fsync), worth blocking the loop for."""
    out = _rt(request).supervisor.estop(actor=p.actor, reason=body.reason if body else "")
    return _rt(request).mode_status() | {"reason": out.reason}


@router.post("/mode/takeover")
async def takeover(
    request: Request, p: Annotated[Principal, Depends(require("takeover"))], body: ReasonIn | None = None
):
    rt = _rt(request)
    rt.hardware.handles.engaged = True
    rt.supervisor.observe_handles(True)
    return _outcome(rt.supervisor.takeover(actor=p.actor, reason=body.reason if body else ""), request)


@router.post("/mode/release")
def release(request: Request, p: Annotated[Principal, Depends(require("takeover"))]) -> dict:
    """The surgeon lets go of the handles: ``tele_surgical`` holds in ``standby``."""
    rt = _rt(request)
    rt.hardware.handles.engaged = False
    rt.supervisor.observe_handles(False)
    out = rt.supervisor.handle(Event.HANDLES_RELEASED, actor=p.actor)
    return rt.mode_status() | {"reason": out.reason}


@router.post("/mode/reset")
def reset(request: Request, p: Annotated[Principal, Depends(require("reset"))], body: ReasonIn | None = None):
    return _outcome(_rt(request).supervisor.reset(actor=p.actor, reason=body.reason if body else ""), request)


@router.post("/alarms/acknowledge")
def acknowledge(request: Request, p: Annotated[Principal, Depends(require("acknowledge"))]) -> dict:
    out = _rt(request).supervisor.acknowledge_alarms(actor=p.actor)
    return _rt(request).mode_status() | {"reason": out.reason}


@router.get("/mode/graph")
def mode_graph(_: Reader) -> dict:
    return {"table": table_json(), "dot": table_dot()}


# ------------------------------------------------------------------------------ audit
@router.get("/audit")
def audit(
    request: Request,
    _: Reader,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict:
    """Stored entries (oldest first) and the verification of the whole stored chain."""
    rt = _rt(request)
    with request.app.state.db.session() as s:
        rows = s.scalars(select(AuditEntry.entry).where(AuditEntry.robot_id == rt.robot_id).order_by(AuditEntry.seq))
        stored = list(rows)
    v = verify(stored)
    return {
        "total": len(stored),
        "entries": stored[offset : offset + limit],
        "verification": {"ok": v.ok, "entries": v.entries, "first_bad": v.first_bad, "reason": v.reason},
    }


# ---------------------------------------------------------------------- calibrations
@router.post("/calibrations", status_code=201)
def create_session(request: Request, p: Technician, body: SessionIn | None = None) -> dict:
    body = body or SessionIn()
    return _cal(request).create(p.actor, body.robot, body.nominal.model_dump() if body.nominal else None)


@router.get("/calibrations")
def list_sessions(request: Request, _: Reader) -> list[dict]:
    return _cal(request).list()


@router.get("/calibrations/{sid}")
def get_session(sid: str, request: Request, _: Reader) -> dict:
    return _cal(request).get(sid)


@router.delete("/calibrations/{sid}", status_code=204)
def delete_session(sid: str, request: Request, _: Technician) -> Response:
    _cal(request).delete(sid)
    return Response(status_code=204)


@router.post("/calibrations/{sid}/poses", status_code=201)
def add_pose(sid: str, body: PoseIn, request: Request, _: Technician) -> dict:
    pose = body.model_dump(exclude_none=True)
    out = _cal(request).add_pose(sid, pose)
    request.app.state.hub.publish("pose", session=sid, index=out["index"], source="api")
    return out


@router.get("/calibrations/{sid}/poses")
def list_poses(sid: str, request: Request, _: Reader, full: bool = True) -> list[dict]:
    return _cal(request).poses(sid, full=full)


@router.get("/calibrations/{sid}/poses/{index}")
def get_pose(sid: str, index: Id, request: Request, _: Reader) -> dict:
    return _cal(request).get_pose(sid, index)


@router.patch("/calibrations/{sid}/poses/{index}")
def patch_pose(sid: str, index: Id, body: PosePatch, request: Request, _: Technician) -> dict:
    return _cal(request).set_excluded(sid, index, body.excluded)


@router.delete("/calibrations/{sid}/poses/{index}", status_code=204)
def delete_pose(sid: str, index: Id, request: Request, _: Technician) -> Response:
    _cal(request).delete_pose(sid, index)
    return Response(status_code=204)


@router.get("/calibrations/{sid}/measurements")
def export_measurements(sid: str, request: Request, _: Reader) -> dict:
    """The session as the contract's measurement file (§2), excluded poses left out."""
    return _cal(request).measurement_file(sid)[0]


@router.get("/calibrations/{sid}/observability")
def observability(sid: str, request: Request, _: Reader) -> dict:
    return _cal(request).observability(sid)


@router.get("/calibrations/{sid}/next-pose")
def next_pose(sid: str, request: Request, _: Reader) -> dict:
    """The pose a capture would move to now (D-optimal, reachable with the board in view)."""
    rt = _rt(request)
    return _cal(request).next_pose(sid, rt.hardware.robot.joints(), rt.tracked_pose())


@router.post("/calibrations/{sid}/solve")
async def solve(sid: str, request: Request, p: Technician, body: SolveIn | None = None) -> dict:
    body = body or SolveIn()
    hub = request.app.state.hub
    hub.publish("solve", session=sid, state="started", method=body.method)

    def progress(step: dict) -> None:  # from the solver's thread, as each LM step is taken
        hub.publish("solve", session=sid, state="iteration", **step)

    try:
        result = await run_in_threadpool(_cal(request).solve, sid, p.actor, body.method, body.robust, progress)
    except Exception as exc:
        hub.publish("solve", session=sid, state="failed", reason=str(exc))
        raise
    hub.publish("solve", session=sid, state="finished", result_id=result["result_id"], iterations=result["iterations"])
    return result


@router.get("/calibrations/{sid}/result")
def get_result(sid: str, request: Request, _: Reader) -> dict:
    return _cal(request).latest_result(sid)[1]


@router.post("/calibrations/{sid}/activate")
def activate(sid: str, request: Request, p: Technician) -> dict:
    """Make the session's latest result the calibration in force (refused if it fails the thresholds)."""
    rt, cal = _rt(request), _cal(request)
    result_id, result = cal.latest_result(sid)
    failed = [c for c in review(result, request.app.state.settings.calibration_max_error_mm) if not c["passed"]]
    refusals = [c["refusal"] for c in failed if c["blocking"]]
    if refusals:
        raise HTTPException(409, refusals[0])
    err = error_mm_of(result)
    activated_at = cal.record_activation(result_id, p.actor)
    out = rt.activate(result, activated_at=activated_at, result_id=result_id, actor=p.actor)
    return {"result_id": result_id, "activated_at": activated_at.isoformat(), "error_mm": err, "reason": out.reason}


@router.get("/calibrations/{sid}/review")
def review_result(sid: str, request: Request, _: Reader) -> dict:
    """The latest result's checks before activation: blocking ones (``activate`` refuses a result
    that fails them) and advice."""
    cal = _cal(request)
    result_id, result = cal.latest_result(sid)
    checks = review(result, request.app.state.settings.calibration_max_error_mm)
    return {
        "result_id": result_id,
        "checks": checks,
        "passed": all(c["passed"] for c in checks if c["blocking"]),
        "nominal_xi": cal.nominal_twists(sid),  # the seed's Table 1 shows the nominal beside the identified
    }


@router.get("/calibrations/{sid}/inspection")
def inspection(sid: str, request: Request, _: Reader) -> dict:
    """Registration inspection: per-pose corner residuals at the best estimate (the latest result,
    else a quick solve, else the nominal), their statistics, and the predicted error at the tool
    tip at the robot's current joints (from the latest result's covariance)."""
    return _cal(request).inspection(sid, _rt(request).hardware.robot.joints())


@router.get("/calibrations/{sid}/poses/{index}/corners")
def pose_corners(sid: str, index: Id, request: Request, _: Reader) -> dict:
    return _cal(request).pose_corners(sid, index)


CAPTURE_TIMEOUT_S = 30.0


@router.post("/calibrations/{sid}/capture", status_code=201)
async def capture(sid: str, request: Request, p: Technician, body: CaptureIn | None = None) -> dict:
    """Move to the next suggested (or the given) pose, grab a stereo pair, measure it, store it.

    Only in ``calibrating`` mode (the robot moves on its own); one capture at a time."""
    rt, cal, hub = _rt(request), _cal(request), request.app.state.hub
    if rt.supervisor.mode is not Mode.CALIBRATING:
        raise HTTPException(
            409, f"capture moves the robot: request 'calibrating' first (mode is {rt.supervisor.mode.value})"
        )
    lock: asyncio.Lock = request.app.state.capture_lock
    if lock.locked():
        raise HTTPException(409, "a capture is already in progress")
    entered = rt.supervisor.since  # any transition during the capture interrupts it, even one back

    def interrupted() -> bool:
        return rt.supervisor.mode is not Mode.CALIBRATING or rt.supervisor.since != entered

    async with lock:
        cal.get(sid)  # 404 before moving
        if body is not None and (body.q_serial is None) != (body.q_parallel is None):
            raise HTTPException(422, "give both q_serial and q_parallel, or neither (the suggested pose)")
        if body is not None and body.q_serial is not None:
            q, qp = np.asarray(body.q_serial), np.asarray(body.q_parallel)
        else:
            nxt = await run_in_threadpool(cal.next_pose, sid, rt.hardware.robot.joints(), rt.tracked_pose())
            q, qp = np.asarray(nxt["q_serial"]), np.asarray(nxt["q_parallel"])
        # Planning took a while: the supervisor may have held the robot meanwhile. Never command a
        # motion outside calibrating, and stop one the mode changed under (the transition's own
        # stop may have come before this command); nor after a hold the technician has resumed
        # and resumed: the capture was asked for before that hold, so it does not go on after it.
        if interrupted():
            raise HTTPException(409, f"capture interrupted: the mode changed (now {rt.supervisor.mode.value})")
        rt.hardware.robot.command(q, qp)
        hub.publish("capture", session=sid, state="moving", q_serial=q.tolist(), q_parallel=qp.tolist())
        t0 = time.monotonic()
        while rt.hardware.robot.moving:
            if interrupted():
                rt.hardware.robot.stop()
                raise HTTPException(409, f"capture interrupted: the mode changed (now {rt.supervisor.mode.value})")
            if time.monotonic() - t0 > CAPTURE_TIMEOUT_S:
                rt.hardware.robot.stop()
                raise HTTPException(409, "the robot did not reach the pose in time")
            await asyncio.sleep(0.02)
        hub.publish("capture", session=sid, state="measuring")
        frame = await run_in_threadpool(rt.hardware.camera.grab)
        if frame is None:
            raise HTTPException(409, "the camera delivers no frames")
        jq, jp = rt.hardware.robot.joints()
        out = await run_in_threadpool(cal.measure_frame, sid, frame, rt.stereo, jq, jp)
        hub.publish("capture", session=sid, state="stored", index=out["index"])
        hub.publish("pose", session=sid, index=out["index"], source="capture")
        return out


# ----------------------------------------------------------------------------- camera
@router.get(
    "/camera/preview",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "left | right, detected corners drawn"}},
)
async def camera_preview(request: Request, _: Reader, width: Annotated[int, Query(ge=120, le=1280)] = 480) -> Response:
    """Both camera images side by side (each ``width`` px wide) with the detected chessboard drawn:
    the technician's check that the camera sees the board. ``X-Board-Left`` / ``X-Board-Right``
    carry each image's detection status (``ok``, ``not_found``, ...) and reason."""
    rt = _rt(request)
    frame = await run_in_threadpool(rt.hardware.camera.grab)
    if frame is None:
        raise HTTPException(409, "the camera delivers no frames")
    jpeg, status = await run_in_threadpool(preview_jpeg, frame, rt.robot, width)
    headers = {f"X-Board-{side.title()}": f"{st}; {why}".strip("; ") for side, (st, why) in status.items()}
    return Response(jpeg, media_type="image/jpeg", headers=headers | {"Cache-Control": "no-store"})


# ----------------------------------------------------------------------------- viewer
@router.get("/viewer")
def viewer_info(request: Request, _: Reader) -> dict:
    """Where the 3D scene is served (``port`` None: the service runs without a viewer)."""
    v = request.app.state.viewer
    return {"port": None if v is None else v.port, "selection": None if v is None else v.selection}


@router.put("/viewer/selection")
def select_in_viewer(body: SelectionIn, request: Request, _: Annotated[Principal, Depends(require("view"))]) -> dict:
    """Show a pose's measured and predicted corners and the residuals between them in the 3D scene."""
    v = request.app.state.viewer
    if v is None:
        raise HTTPException(409, "the 3D viewer is not running (the service was started with --viewer-port 0)")
    c = _cal(request).pose_corners(body.session, body.index)
    label = f"pose {body.index} ({c['source']})"
    v.select_pose(label, np.asarray(c["measured_mm"]), np.asarray(c["predicted_mm"]))
    return {"selection": label, "rms_mm": c["rms_mm"], "max_mm": c["max_mm"]}


@router.delete("/viewer/selection", status_code=204)
def clear_viewer_selection(request: Request, _: Annotated[Principal, Depends(require("view"))]) -> Response:
    v = request.app.state.viewer
    if v is not None:
        v.clear_selection()
    return Response(status_code=204)


# ---------------------------------------------------------------------------- regions
def _region_json(r: Region) -> dict:
    return {"id": r.id, "name": r.name, "kind": r.kind, "params": r.params, "created_at": r.created_at.isoformat()}


@router.get("/regions")
def list_regions(request: Request, _: Reader) -> list[dict]:
    rt = _rt(request)
    with request.app.state.db.session() as s:
        return [
            _region_json(r) for r in s.scalars(select(Region).where(Region.robot_id == rt.robot_id).order_by(Region.id))
        ]


@router.post("/regions", status_code=201)
def create_region(body: RegionIn, request: Request, p: Annotated[Principal, Depends(require("regions"))]) -> dict:
    rt = _rt(request)
    params = body.params.model_dump(exclude_none=True)
    region_shape(body.kind, body.name, params)  # constructible
    with request.app.state.db.session() as s:
        n = s.scalar(select(func.count()).where(Region.robot_id == rt.robot_id)) or 0
        if n >= 1000:
            raise HTTPException(409, "at most 1000 regions per robot")
        row = Region(robot_id=rt.robot_id, name=body.name, kind=body.kind, params=params, created_by=p.actor)
        s.add(row)
        s.flush()
        out = _region_json(row)
    rt.reload_regions()
    request.app.state.hub.publish("regions", change="created", id=out["id"])
    return out


@router.get("/regions/{rid}")
def get_region(rid: Id, request: Request, _: Reader) -> dict:
    with request.app.state.db.session() as s:
        r = s.get(Region, rid) if 0 <= rid < MAX_ID else None
        if r is None or r.robot_id != _rt(request).robot_id:
            raise HTTPException(404, f"no region {rid}")
        return _region_json(r)


@router.delete("/regions/{rid}", status_code=204)
def delete_region(rid: Id, request: Request, _: Annotated[Principal, Depends(require("regions"))]) -> Response:
    rt = _rt(request)
    with request.app.state.db.session() as s:
        r = s.get(Region, rid) if 0 <= rid < MAX_ID else None
        if r is None or r.robot_id != rt.robot_id:
            raise HTTPException(404, f"no region {rid}")
        s.delete(r)
    rt.reload_regions()
    request.app.state.hub.publish("regions", change="deleted", id=rid)
    return Response(status_code=204)


# ----------------------------------------------------------------------------- events
@router.websocket("/events")
async def events(ws: WebSocket):
    """Live events. Authenticate with ``Authorization: Bearer`` or ``?token=`` (browsers cannot set
    headers on a WebSocket). The first message is the current mode.

    Waits on the next event and on the client at once: the handler ends as soon as the client goes
    away or the server shuts down (uvicorn then delivers a disconnect), even when no event comes;
    otherwise an idle stream would hold the server's shutdown until its graceful timeout."""
    token = ws.query_params.get("token") or ""
    h = ws.headers.get("authorization", "")
    if h.lower().startswith("bearer "):
        token = h[7:].strip()
    principal = await _principal(ws.app.state.tokens, token)
    if principal is None:
        await ws.close(code=4401, reason="missing or invalid token")
        return
    await ws.accept()
    hub = ws.app.state.hub
    sid, queue = hub.subscribe()
    gone = asyncio.ensure_future(_until_disconnect(ws))
    nxt: asyncio.Future | None = None
    try:
        await ws.send_json({"type": "hello", "role": principal.role, "mode": ws.app.state.runtime.mode_status()})
        while True:
            nxt = asyncio.ensure_future(queue.get())
            await asyncio.wait((nxt, gone), return_when=asyncio.FIRST_COMPLETED)
            if gone.done():
                return
            msg = nxt.result()
            dropped = hub.take_dropped(sid)
            if dropped:
                await ws.send_json({"type": "dropped", "count": dropped})
            await ws.send_json(msg)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(sid)
        for task in (nxt, gone):
            if task is not None:
                task.cancel()


async def _until_disconnect(ws: WebSocket) -> None:
    """Read (and ignore) what the client sends, until the connection closes."""
    try:
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass
    except (WebSocketDisconnect, RuntimeError):  # already closed
        pass
