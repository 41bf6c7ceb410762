"""``/viewer/``: the 3D viewer (viser) served through the service, behind its tokens and roles
(contract §11), so that one authenticated origin is all a hospital exposes; viser itself listens
on loopback only.

Who may load it: a bearer header, a single-use ``?ticket=`` (purpose ``viewer``, from
``POST /api/v1/tickets``: what the dashboard puts in its iframes' URLs) or the cookie a ticket is
exchanged for. The exchange answers ``303`` to the same URL without the ticket and sets the cookie
(:class:`app.tickets.ViewerSessions`: HttpOnly, SameSite=Strict, ``Path=/viewer``, tied to the
token): viser's page opens its WebSocket, and would load any asset, without the ticket. 401
without any of them (the WebSocket: closed with 4401 before it is accepted).

How viser's client addresses its server (viser 1.1, ``client/src/App.tsx``): the page is one
self-contained ``index.html`` (scripts, styles and the default environment map inlined), and its
WebSocket URL is the page's own URL with ``http`` → ``ws``, the query dropped and the trailing slash
cut: ``/viewer/?ticket=…`` connects to ``ws://host/viewer``. So the proxy takes ``GET /viewer/{path}``
(relative assets, should a later client have any) and the WebSocket on ``/viewer`` (and
``/viewer/``), with viser's subprotocol (``viser-v<version>``, its version check) passed through.

What a client sends into the shared scene is filtered by the principal's role
(:data:`CLIENT_MESSAGES`): viser's client → server messages are msgpack maps with a ``type``; the
panel's controls need the ``view`` action, the teleoperation gizmo (transform controls, node
drags) ``takeover``, and anything else (viser's share-URL tunnel, which would publish the scene
around this authentication; file uploads; a type this table does not know) is dropped for
everyone. Drops are logged (the first of each type per connection, and a count at its end). An
open WebSocket re-checks its token every :data:`RECHECK_S`: a revoked token loses the viewer.
The server → client stream (the scene) is relayed as it comes, message by message; HTTP bodies
are streamed.
"""

from __future__ import annotations

import asyncio
import logging
import ssl
from collections import Counter
from urllib.parse import urlencode

import httpx
import msgspec
import websockets
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import RedirectResponse, Response, StreamingResponse
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection
from starlette.websockets import WebSocketDisconnect
from websockets.asyncio.client import connect

from app.api.deps import principal_of
from app.auth import PERMISSIONS, Principal
from app.errors import Forbidden, Unauthorized, ViewerUnavailable
from app.tickets import ViewerSessions
from app.viewer import UPSTREAM_HOST

log = logging.getLogger("hybridcal.viewer")

RECHECK_S = 5.0  # an open viewer re-checks its token this often (the token cache's own 5 s)
UPSTREAM_TIMEOUT_S = 10.0

#: viser's client → server messages (viser 1.1 ``_messages.py``; the client's ``sendMessage``
#: calls) → the action (:data:`app.auth.PERMISSIONS`) a principal needs to send it. A type not
#: listed, or listed as None, is dropped for every role.
CLIENT_MESSAGES: dict[str, str | None] = {
    # The client's own camera, and answers to the server's requests: they change nothing shared.
    "ViewerCameraMessage": "read",
    "GetRenderResponseMessage": "read",
    "LocalStorageGetItemResponseMessage": "read",
    # The panel's controls (magnification, colour scale, "View the bone") and clicks: shared view.
    "GuiUpdateMessage": "view",
    "GuiButtonHoldMessage": "view",
    "GuiFormSubmitMessage": "view",
    "GuiFormDirtyMessage": "view",
    "SceneNodeClickMessage": "view",
    "ScenePointerMessage": "view",
    "CommandTriggerMessage": "view",
    # The teleoperation gizmo (app/motion/gizmo.py) and any draggable node: moving the robot.
    "TransformControlsUpdateMessage": "takeover",
    "TransformControlsDragStartMessage": "takeover",
    "TransformControlsDragEndMessage": "takeover",
    "SceneNodeDragMessage": "takeover",
    # viser's public share tunnel would expose the scene around the service's authentication.
    "ShareUrlRequest": None,
    "ShareUrlDisconnect": None,
    # No upload widgets in this scene.
    "FileTransferStartUpload": None,
    "FileTransferPart": None,
}


class _Typed(msgspec.Struct):
    type: str  # the rest of the map is not decoded


_TYPE_OF = msgspec.msgpack.Decoder(_Typed)


def message_type(data: bytes) -> str | None:
    """The ``type`` of one of viser's msgpack messages, None if it is not one."""
    try:
        return _TYPE_OF.decode(data).type
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


def refusal(principal: Principal, data: bytes) -> str | None:
    """Why ``principal`` may not send this client → server message (None: it may)."""
    kind = message_type(data)
    if kind is None:
        return "not a viser message"
    action = CLIENT_MESSAGES.get(kind, None)
    if action is None:
        return f"{kind} is not accepted from any client"
    if not principal.may(action):
        return f"{kind} needs the {action} action ({', '.join(sorted(PERMISSIONS[action]))})"
    return None


router = APIRouter(include_in_schema=False)
_TLS = ssl.create_default_context()


async def _principal(conn: HTTPConnection) -> tuple[Principal | None, str, str | None]:
    """The principal of a viewer request, how it came (``token``: the bearer header, ``ticket``,
    ``cookie``; "" for none) and, by cookie, the cookie's value (an open WebSocket keeps that
    session alive). Never a token in the URL: the point of tickets is that none is ever there."""
    state = conn.app.state
    scheme, _, token = conn.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and token.strip():
        return await principal_of(state.tokens, token.strip()), "token", None
    ticket = conn.query_params.get("ticket", "")
    if ticket:
        return await run_in_threadpool(state.tickets.redeem, ticket, "viewer"), "ticket", None
    cookie = conn.cookies.get(ViewerSessions.COOKIE, "")
    if not cookie:
        return None, "", None
    return await run_in_threadpool(state.viewer_sessions.principal, cookie), "cookie", cookie


def _query_without(conn: HTTPConnection, *names: str) -> str:
    """The request's query string without the credentials in it, with its ``?`` (or "")."""
    query = urlencode([(k, v) for k, v in conn.query_params.multi_items() if k not in names])
    return f"?{query}" if query else ""


def _check_view(principal: Principal | None) -> Principal:
    if principal is None:
        raise Unauthorized("the 3D viewer needs a bearer token, a ticket (POST /api/v1/tickets) or its cookie")
    if not principal.may("view"):
        raise Forbidden(f"role '{principal.role}' may not view the 3D scene")
    return principal


def _viewer_port(conn: HTTPConnection) -> int:
    viewer = getattr(conn.app.state, "viewer", None)
    if viewer is None:
        raise ViewerUnavailable("the 3D viewer is not running (the service was started with --viewer-port 0)")
    return viewer.port


@router.get("/viewer")
async def viewer_without_slash(request: Request) -> Response:
    """``/viewer`` → ``/viewer/`` (the page's relative URLs and WebSocket assume the slash)."""
    query = request.url.query
    return RedirectResponse("viewer/" + (f"?{query}" if query else ""), status_code=307)


@router.get("/viewer/{path:path}")
async def viewer_http(request: Request, path: str) -> Response:
    """viser's page (and any relative asset), streamed from the loopback viser server."""
    principal, how, _ = await _principal(request)
    principal = _check_view(principal)
    port = _viewer_port(request)
    if how == "ticket":
        # Exchanged: the cookie carries the session from now on, and the ticket leaves the URL
        # (the page's location, its history, a reload). Relative, so a path prefix added by a
        # reverse proxy in front of the service is kept.
        sessions: ViewerSessions = request.app.state.viewer_sessions
        target = "./" + path.rsplit("/", 1)[-1] + _query_without(request, "ticket")
        response = RedirectResponse(target, status_code=303)
        response.set_cookie(
            ViewerSessions.COOKIE,
            sessions.open(principal),
            max_age=int(sessions.max_age_s),
            path=ViewerSessions.PATH,
            httponly=True,
            samesite="strict",
            secure=request.url.scheme == "https",
        )
        response.headers["Cache-Control"] = "no-store"
        return response
    # No proxy from the environment; the TLS context built once (plain HTTP to loopback never uses it,
    # but httpx builds one per client: ~40 ms a request).
    client = httpx.AsyncClient(timeout=UPSTREAM_TIMEOUT_S, trust_env=False, verify=_TLS)
    upstream = client.build_request(
        "GET",
        f"http://{UPSTREAM_HOST}:{port}/{path}" + _query_without(request, "ticket", "token"),
        headers={k: v for k, v in request.headers.items() if k in ("accept", "accept-encoding")},
    )
    try:
        answer = await client.send(upstream, stream=True)
    except httpx.HTTPError as exc:
        await client.aclose()
        raise ViewerUnavailable(f"the 3D viewer does not answer ({type(exc).__name__})") from None
    headers = {k: v for k, v in answer.headers.items() if k in ("content-type", "content-length", "content-encoding")}
    headers |= {"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff"}

    async def close() -> None:
        await answer.aclose()
        await client.aclose()

    return StreamingResponse(
        answer.aiter_raw(), status_code=answer.status_code, headers=headers, background=BackgroundTask(close)
    )


@router.websocket("/viewer")
@router.websocket("/viewer/")
async def viewer_ws(ws: WebSocket) -> None:
    """viser's WebSocket, relayed to the loopback server; the client's messages filtered by role."""
    principal, _, cookie = await _principal(ws)
    if principal is None or not principal.may("view"):
        await ws.close(code=4401 if principal is None else 4403, reason="the 3D viewer needs a token")
        return
    viewer = getattr(ws.app.state, "viewer", None)
    if viewer is None:
        await ws.close(code=4409, reason="the 3D viewer is not running")
        return
    try:
        upstream = await connect(
            f"ws://{UPSTREAM_HOST}:{viewer.port}/",
            subprotocols=ws.scope.get("subprotocols") or None,
            compression=None,  # as viser serves it: compressing meshes costs more than it saves on a LAN
            max_size=None,  # viser's own limit (50 MB) applies on its side
            proxy=None,
            open_timeout=UPSTREAM_TIMEOUT_S,
            close_timeout=1.0,  # viser answers a close at once; a stuck one must not hold the handler
        )
    except (OSError, TimeoutError, websockets.exceptions.WebSocketException) as exc:
        log.warning("viewer: the loopback viser server refused the connection (%s)", exc)
        await ws.close(code=1011, reason="the 3D viewer does not answer")
        return
    await ws.accept(subprotocol=upstream.subprotocol)
    relay = _Relay(ws, upstream, principal, Counter())
    tasks = [
        asyncio.ensure_future(relay.to_viser()),
        asyncio.ensure_future(relay.to_browser()),
        asyncio.ensure_future(relay.recheck(cookie)),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        # In a task of its own, shielded: a handler cancelled (the server's shutdown) still closes
        # its connection to viser, and says what it dropped.
        await asyncio.shield(asyncio.ensure_future(_end(ws, upstream, relay, tasks)))


async def _end(ws: WebSocket, upstream, relay: _Relay, tasks: list[asyncio.Future]) -> None:
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    await _close(upstream)
    code, reason = relay.close_with
    try:
        await ws.close(code=code, reason=reason)
    except (WebSocketDisconnect, RuntimeError, OSError):  # the browser left first (Starlette: 1006)
        pass
    if relay.dropped:
        log.warning("viewer: %s's connection ended; dropped messages: %s", relay.principal.actor, dict(relay.dropped))


async def _close(upstream) -> None:
    """Close the connection to viser, reading (and discarding) what it still sends meanwhile: in
    tele_surgical it sends 30 frames a second, and a connection nobody reads stops reading its
    socket once its queue is full — viser's answer to the close would then never be seen."""

    async def drain() -> None:
        try:
            async for _ in upstream:
                pass
        except websockets.exceptions.ConnectionClosed:
            pass

    reader = asyncio.ensure_future(drain())
    try:
        await upstream.close()
    finally:
        reader.cancel()


class _Relay:
    """Both directions of one viewer connection, and its token's re-check."""

    def __init__(self, ws: WebSocket, upstream, principal: Principal, dropped: Counter[str]):
        self.ws, self.upstream, self.principal, self.dropped = ws, upstream, principal, dropped
        self.close_with: tuple[int, str] = (1000, "")

    async def to_viser(self) -> None:
        """Browser → viser, what the principal's role may send."""
        try:
            while True:
                message = await self.ws.receive()
                if message["type"] == "websocket.disconnect":
                    return
                data = message.get("bytes")
                if data is None:  # viser's client sends binary frames only
                    data = (message.get("text") or "").encode()
                why = refusal(self.principal, data)
                if why is None:
                    await self.upstream.send(data)
                    continue
                kind = message_type(data) or "?"
                if not self.dropped[kind]:
                    log.warning("viewer: dropped a message from %s: %s", self.principal.actor, why)
                self.dropped[kind] += 1
        except (WebSocketDisconnect, RuntimeError, OSError, websockets.exceptions.ConnectionClosed):
            return

    async def to_browser(self) -> None:
        """viser → browser, as it comes (the scene, the panel); viser's close code is passed on
        (1002: its version check, which its client shows)."""
        try:
            async for data in self.upstream:
                if isinstance(data, bytes):
                    await self.ws.send_bytes(data)
                else:
                    await self.ws.send_text(data)
        except websockets.exceptions.ConnectionClosed:
            pass
        except (WebSocketDisconnect, RuntimeError, OSError):  # the browser left
            return
        rcvd = self.upstream.close_rcvd
        if rcvd is not None and rcvd.code in (1000, 1001, 1002):
            self.close_with = (rcvd.code, rcvd.reason)
        else:
            self.close_with = (1011, "the 3D viewer closed the connection")

    async def recheck(self, cookie: str | None) -> None:
        """Every :data:`RECHECK_S`: is the token still valid (and the cookie's session kept alive)?"""
        state = self.ws.app.state
        while True:
            await asyncio.sleep(RECHECK_S)
            if cookie is not None:
                valid = await run_in_threadpool(state.viewer_sessions.principal, cookie)
            else:
                valid = await run_in_threadpool(state.tickets.check, self.principal.token_id)
            if valid is None:
                log.warning("viewer: %s's token is no longer valid: connection closed", self.principal.actor)
                self.close_with = (4401, "the token was revoked")
                return
