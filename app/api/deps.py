"""The routers' dependencies: who is asking (a bearer token whose role may do the action) and the
services they call, as ``Annotated`` aliases (the FastAPI full-stack template's ``deps.py``)."""

from __future__ import annotations

import threading
from typing import Annotated

from fastapi import Depends, Request
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection

from app.auth import PERMISSIONS, Principal, TokenCache
from app.errors import Forbidden, Unauthorized
from app.events import EventHub
from app.runtime import Runtime
from app.services.audit import AuditStore
from app.services.bone_models import BoneModelService
from app.services.capture import CaptureService
from app.services.pointer import PointerService
from app.services.regions import RegionService
from app.services.registrations import RegistrationService
from app.services.sessions import SessionService
from app.settings import Settings
from app.tickets import TicketStore
from app.viewer import Viewer


def bearer_token(conn: HTTPConnection) -> str:
    """The bearer token of a request (``Authorization: Bearer``), or of a WebSocket, which may also
    carry it as ``?token=`` (browsers cannot set headers on a WebSocket); "" if none."""
    scheme, _, token = conn.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return token.strip()
    return conn.query_params.get("token", "") if conn.scope["type"] == "websocket" else ""


async def principal_of(tokens: TokenCache, token: str) -> Principal | None:
    """A cache hit is a dict lookup, answered on the event loop; a miss queries the database, in
    the thread pool (a query on the loop would stall every request and the event stream)."""
    if not token:
        return None
    return tokens.cached(token) or await run_in_threadpool(tokens.authenticate, token)


async def connection_principal(conn: HTTPConnection, purpose: str) -> Principal | None:
    """Who opens a WebSocket (``/events``): the bearer token (header, or ``?token=`` on a WebSocket),
    else a single-use ``?ticket=`` for ``purpose`` (consumed here); None if neither is valid. A
    ticket's redemption checks its token in the database (in the thread pool)."""
    token = bearer_token(conn)
    if token:
        return await principal_of(conn.app.state.tokens, token)
    ticket = conn.query_params.get("ticket", "")
    if not ticket:
        return None
    return await run_in_threadpool(conn.app.state.tickets.redeem, ticket, purpose)


def require(action: str):
    """Dependency: a valid token (:class:`Unauthorized` otherwise) whose role may do ``action``
    (:class:`Forbidden` otherwise)."""

    async def dep(request: Request) -> Principal:  # async: no thread-pool hop (a cache hit is a dict lookup)
        principal = await principal_of(request.app.state.tokens, bearer_token(request))
        if principal is None:
            raise Unauthorized("missing or invalid bearer token")
        if not principal.may(action):
            allowed = ", ".join(sorted(PERMISSIONS[action]))
            raise Forbidden(f"role '{principal.role}' may not {action.replace('_', ' ')} (needs {allowed})")
        return principal

    return dep


# The services below are attribute lookups: ``async`` so that FastAPI calls them on the event loop
# (it runs a plain ``def`` dependency in its thread pool: a hop per request, ~0.5 ms under load).
CanRead = Annotated[Principal, Depends(require("read"))]
CanEstop = Annotated[Principal, Depends(require("estop"))]
CanCalibrate = Annotated[Principal, Depends(require("calibrate"))]
CanRequestMode = Annotated[Principal, Depends(require("mode"))]
CanTakeOver = Annotated[Principal, Depends(require("takeover"))]
CanReset = Annotated[Principal, Depends(require("reset"))]
CanAcknowledge = Annotated[Principal, Depends(require("acknowledge"))]
CanEditRegions = Annotated[Principal, Depends(require("regions"))]
CanView = Annotated[Principal, Depends(require("view"))]
CanRegister = Annotated[Principal, Depends(require("register"))]
CanSeeSimTruth = Annotated[Principal, Depends(require("sim_truth"))]
CanRunTasks = Annotated[Principal, Depends(require("tasks"))]


def _app_state(name: str):
    """A dependency giving ``request.app.state.<name>`` (a service the lifespan built). Async: an
    attribute lookup, which FastAPI would otherwise run in its thread pool (a hop per request)."""

    async def dependency(request: Request):
        return getattr(request.app.state, name)

    dependency.__name__ = f"app_state_{name}"
    return dependency


RuntimeDep = Annotated[Runtime, Depends(_app_state("runtime"))]
SessionsDep = Annotated[SessionService, Depends(_app_state("sessions"))]
CaptureDep = Annotated[CaptureService, Depends(_app_state("capture"))]
RegionsDep = Annotated[RegionService, Depends(_app_state("regions"))]
ModelsDep = Annotated[BoneModelService, Depends(_app_state("models"))]
RegistrationsDep = Annotated[RegistrationService, Depends(_app_state("registrations"))]
AuditDep = Annotated[AuditStore, Depends(_app_state("audit"))]
HubDep = Annotated[EventHub, Depends(_app_state("hub"))]
SettingsDep = Annotated[Settings, Depends(_app_state("settings"))]
ViewerDep = Annotated[Viewer | None, Depends(_app_state("viewer"))]
TicketsDep = Annotated[TicketStore, Depends(_app_state("tickets"))]


CanPoint = Annotated[Principal, Depends(require("pointer"))]
_POINTER_LOCK = threading.Lock()


def pointer_service(request: Request) -> PointerService:
    """The runtime's pointer service, built on first use (plain ``def``: in the thread pool, as its
    simulated pointer's renderer takes a moment to build; once per app, under a lock)."""
    state = request.app.state
    with _POINTER_LOCK:
        svc = getattr(state, "pointer", None)
        if svc is None:
            svc = state.pointer = PointerService(state.runtime)
    return svc


PointerDep = Annotated[PointerService, Depends(pointer_service)]
