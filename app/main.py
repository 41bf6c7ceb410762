"""The FastAPI application factory and its lifespan.

``create_app(settings)`` builds everything a running service needs; the lifespan opens the
database (migrating it), starts the runtime (hardware, tracking, the supervisor's ticks) and the
viser viewer, and stops them in reverse order. The robot always starts in ``standby``.
"""

from __future__ import annotations

import asyncio
import gc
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

from app.auth import TokenCache
from app.calibration import Calibrations, Conflict, NotFound
from app.db import open_database
from app.events import EventHub
from app.runtime import Runtime
from app.settings import Settings
from calib_core.errors import HybridCalError

log = logging.getLogger("hybridcal")

FRONTEND = Path(__file__).resolve().parent.parent / "frontend"


class BodyLimit:
    """ASGI middleware: refuse request bodies over ``limit`` bytes with 413, streamed or not.

    The body is read here first (at most ``limit`` bytes are ever held) and replayed to the app:
    raising from inside the app's ``receive`` would reach FastAPI's body parser, which answers 400.
    """

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers") or {}).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._too_large(send)
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            size += len(message.get("body", b""))
            if size > self.limit:
                return await self._too_large(send)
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

    async def _too_large(self, send):
        body = f'{{"detail":"request body over the limit of {self.limit} bytes"}}'.encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
        await send({"type": "http.response.start", "status": 413, "headers": headers})
        await send({"type": "http.response.body", "body": body})


def create_app(settings: Settings | None = None, *, stop_requested: Callable[[], bool] | None = None) -> FastAPI:
    """The service. ``stop_requested`` (the server's "a signal came": ``hybridcal serve`` passes
    uvicorn's ``should_exit``) lets the start-up end early: uvicorn waits for the lifespan's
    start-up to finish before it acts on a signal."""
    settings = settings or Settings()
    should_stop = stop_requested or (lambda: False)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.hub.bind(asyncio.get_running_loop())
        db = open_database(settings.url)
        runtime = Runtime(settings, db, app.state.hub)
        app.state.db, app.state.runtime = db, runtime
        app.state.tokens = TokenCache(db)
        app.state.calibrations = Calibrations(
            db, settings.robot_id, runtime.robot_description, settings.data_dir, runtime.stereo
        )
        app.state.capture_lock = asyncio.Lock()
        viewer = None
        try:
            if settings.viewer_port and not should_stop():
                from app.viewer import Viewer

                viewer = Viewer(runtime, settings.host, settings.viewer_port)
            app.state.viewer = viewer
            # Off the event loop (it waits seconds for the first tracked frame), and abandoned as
            # soon as a stop is requested.
            await asyncio.to_thread(runtime.start, should_stop=should_stop)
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
            for step in (runtime.stop, viewer.stop if viewer is not None else None, db.close):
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

    from app.api.routes import router

    app.include_router(router)

    @app.exception_handler(HybridCalError)
    async def _core_error(_: Request, exc: HybridCalError):
        return JSONResponse({"detail": str(exc), "error": type(exc).__name__}, status_code=422)

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, exc: NotFound):
        return JSONResponse({"detail": str(exc)}, status_code=404)

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, exc: Conflict):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Starlette names only the first route's methods; a path has several
            methods = set()
            for route in router.routes:  # the API's own routes (FastAPI wraps them once included)
                regex = getattr(route, "path_regex", None)
                if regex is not None and regex.match(request.url.path) and getattr(route, "methods", None):
                    methods |= route.methods
            headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_: Request, exc: RequestValidationError):
        # The default handler echoes the input back, which can be megabytes: keep the reasons only.
        errors = [{"loc": e.get("loc"), "msg": e.get("msg"), "type": e.get("type")} for e in exc.errors()[:20]]
        return JSONResponse({"detail": errors}, status_code=422)

    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(BodyLimit, limit=settings.max_upload_bytes)
    # The page at "/" and its assets under /static: a catch-all mount at "/" would answer every
    # path the API does not know — and a wrong method on an API path with the mount's 405.
    if (FRONTEND / "index.html").is_file():

        @app.get("/", include_in_schema=False)
        async def _index():
            return FileResponse(FRONTEND / "index.html")

        app.mount("/static", StaticFiles(directory=FRONTEND), name="frontend")
    return app
