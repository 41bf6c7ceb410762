"""The FastAPI application factory and its lifespan.

``create_app(settings)`` builds everything a running service needs; the lifespan opens the
database (migrating it), builds the runtime (hardware, the supervisor with its audit log resumed)
and the services over it, restores the forbidden regions, the registration of the anatomy and
the calibration in force, starts
the runtime (tracking, the supervisor's ticks) and the viser viewer, and stops them in reverse
order. The robot always starts in ``standby``. Errors become HTTP answers here, once, from
:data:`app.errors.ERROR_TABLE`.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import sys
from collections.abc import Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from app.api import api_router
from app.api.routes import models as models_routes
from app.auth import TokenCache, authenticate_id
from app.db import open_database
from app.errors import ERROR_TABLE, STATUS_CODES, Unauthorized, http_error
from app.events import EventHub
from app.runtime import Runtime
from app.services.audit import AuditStore
from app.services.bone_models import BoneModelService
from app.services.capture import CaptureService
from app.services.regions import RegionService
from app.services.registrations import RegistrationService
from app.services.sessions import SessionService
from app.settings import Settings
from app.tickets import TicketStore, ViewerSessions
from app.viewer import UPSTREAM_HOST
from app.viewer.proxy import router as viewer_proxy

log = logging.getLogger("hybridcal")

FRONTEND = Path(__file__).resolve().parent.parent / "frontend"


class BodyLimit:
    """ASGI middleware: refuse request bodies over ``limit`` bytes with 413, streamed or not.

    The body is read here first (at most ``limit`` bytes are ever held) and replayed to the app:
    raising from inside the app's ``receive`` would reach FastAPI's body parser, which answers 400.
    """

    def __init__(self, app, limit: int, paths: dict[str, int] | None = None):
        self.app, self.default, self.paths = app, limit, dict(paths or {})  # paths: exact path -> its limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.paths.get(scope.get("path", ""), self.default)
        length = dict(scope.get("headers") or {}).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            return await self._too_large(send, limit)
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            size += len(message.get("body", b""))
            if size > limit:
                return await self._too_large(send, limit)
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        body, replayed = b"".join(chunks), False

        async def replay():
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()  # after the body: wait for the disconnect, as Starlette expects

        await self.app(scope, replay, send)

    async def _too_large(self, send, limit: int):
        detail = f"request body over the limit of {limit} bytes"
        body = json.dumps({"detail": detail, "code": STATUS_CODES[413]}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": body})


HTTP_METHODS = ("GET", "POST", "PUT", "PATCH", "DELETE")


def _routed(request: Request, method: str) -> bool:
    """Whether some route of the app takes ``method`` on the request's path."""
    scope = {**request.scope, "method": method}
    return any(route.matches(scope)[0] is Match.FULL for route in request.app.router.routes)


def create_app(settings: Settings | None = None, *, stop_requested: Callable[[], bool] | None = None) -> FastAPI:
    """The service. ``stop_requested`` (the server's "a signal came": ``hybridcal serve`` passes
    uvicorn's ``should_exit``) lets the start-up end early: uvicorn waits for the lifespan's
    start-up to finish before it acts on a signal."""
    settings = settings or Settings()
    should_stop = stop_requested or (lambda: False)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        hub: EventHub = app.state.hub
        hub.bind(asyncio.get_running_loop())
        db = open_database(settings.url)
        audit = AuditStore(db, robot_id=settings.robot_id)
        runtime = Runtime(settings, hub=hub, audit_store=audit)
        regions = RegionService(db, robot_id=settings.robot_id, supervisor=runtime.supervisor, hub=hub)
        regions.load()
        models = BoneModelService(db, robot_id=settings.robot_id)
        registrations = RegistrationService(
            db, robot_id=settings.robot_id, models=models, supervisor=runtime.supervisor, hub=hub
        )
        registrations.restore()  # the registration in force places the model-frame regions again
        app.state.models, app.state.registrations = models, registrations
        sessions = SessionService(db, robot_id=settings.robot_id, default_robot=runtime.robot_description)
        in_force = sessions.in_force()
        if in_force is not None:
            result_id, result, activated_at = in_force
            runtime.activate(result, activated_at=activated_at, result_id=result_id, actor="system (restored on start)")
        app.state.db, app.state.runtime, app.state.audit = db, runtime, audit
        app.state.regions, app.state.sessions = regions, sessions
        app.state.capture = CaptureService(sessions, runtime, hub, data_dir=settings.data_dir)
        app.state.tokens = TokenCache(db)
        # Tickets and viewer cookies re-check their token in the database on each use (revoked: refused).
        app.state.tickets = TicketStore(lambda token_id: authenticate_id(db, token_id))
        app.state.viewer_sessions = ViewerSessions(app.state.tickets.check)
        viewer = igtl = None
        app.state.igtl = None
        try:
            if settings.viewer_port and not should_stop():
                from app.viewer import Viewer

                # Loopback only, whatever --host says: browsers reach it through /viewer/ (contract §11).
                viewer = Viewer(runtime, UPSTREAM_HOST, settings.viewer_port)
            app.state.viewer = viewer
            # Off the event loop (it waits seconds for the first tracked frame), and abandoned as
            # soon as a stop is requested.
            await asyncio.to_thread(runtime.start, should_stop=should_stop)
            if settings.igtl_port is not None and not should_stop():  # the OpenIGTLink bridge: off by default
                from app.igtl import IgtlBridge

                igtl = IgtlBridge(runtime, host=settings.igtl_host, port=settings.igtl_port,
                                  registrations=registrations, models=models)  # fmt: skip
                igtl.start()
                app.state.igtl = igtl
            # Latency, not throughput, is what the safety loop needs from this process: hand the GIL
            # over every 2 ms (default 5) so the tick and the tracking receiver are never queued
            # long behind a request; and move everything built at start-up out of the cyclic
            # collector's reach, so a full collection scans only what requests allocate.
            sys.setswitchinterval(0.002)
            gc.collect()
            gc.freeze()
            yield
        finally:
            # Each step is bounded, and runs even if the one before failed: the process must end.
            for step in (igtl.stop if igtl is not None else None, runtime.stop,
                         viewer.stop if viewer is not None else None, audit.close, db.close):  # fmt: skip
                try:
                    if step is not None:
                        step()
                except Exception:
                    log.exception("shutdown: %s failed", getattr(step, "__qualname__", step))

    app = FastAPI(
        title="hybridcal",
        version="0.1.0",
        summary="Calibration and safety supervision of the hybrid (SCORBOT + triglide) surgical robot",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.hub = EventHub()

    app.include_router(api_router)
    app.include_router(viewer_proxy)  # /viewer/: the 3D viewer behind the service's authentication

    def _error(status: int, detail, code: str, error: str | None = None, headers: dict | None = None):
        body = {"detail": detail, "code": code} | ({"error": error} if error else {})
        return JSONResponse(body, status_code=status, headers=headers)

    async def _mapped(_: Request, exc: Exception):
        status, code = http_error(exc)
        headers = {"WWW-Authenticate": "Bearer"} if isinstance(exc, Unauthorized) else None
        return _error(status, str(exc), code, type(exc).__name__, headers)

    for cls in ERROR_TABLE:  # the handler maps by the table; anything else is a bug (a 500)
        app.add_exception_handler(cls, _mapped)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        """The framework's own answers (unknown path, wrong method)."""
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Starlette names only the first route's methods; a path has several
            headers["Allow"] = ", ".join(m for m in HTTP_METHODS if _routed(request, m))
        code = STATUS_CODES.get(exc.status_code, f"http_{exc.status_code}")
        return _error(exc.status_code, exc.detail, code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError):
        # The default handler echoes the input back, which can be megabytes: keep the reasons only.
        errors = [{"loc": e.get("loc"), "msg": e.get("msg"), "type": e.get("type")} for e in exc.errors()[:20]]
        return _error(422, errors, STATUS_CODES[422])

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    model_uploads = api_router.prefix + models_routes.router.prefix  # POST /models: bone meshes, larger
    app.add_middleware(BodyLimit, limit=settings.max_upload_bytes, paths={model_uploads: settings.max_model_bytes})
    # The page at "/" and its assets under /static: a catch-all mount at "/" would answer every
    # path the API does not know — and a wrong method on an API path with the mount's 405.
    if (FRONTEND / "index.html").is_file():

        @app.get("/", include_in_schema=False)
        async def _index():
            return FileResponse(FRONTEND / "index.html")

        app.mount("/static", StaticFiles(directory=FRONTEND), name="frontend")
    return app
