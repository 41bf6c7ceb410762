"""``WS /events``: the live event stream (mode, audit, tool, capture, pose, solve, regions)."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import ValidationError

from app.api.deps import connection_principal
from app.api.schemas import TeleopIn
from app.errors import ServiceError
from calib_core.errors import HybridCalError

router = APIRouter(tags=["events"])


@router.websocket("/events")
async def events(ws: WebSocket):
    """Live events. Authenticate with ``Authorization: Bearer``, a single-use ``?ticket=`` from
    ``POST /tickets`` (purpose ``events``: what the dashboard uses, as browsers cannot set headers on
    a WebSocket and a token in a URL lands in proxies' access logs) or ``?token=`` (kept for
    existing clients). The first message is ``hello`` with the current mode; a client too
    slow to keep up is told how many messages it lost (``dropped``).

    The handler ends as soon as the client goes away or the server shuts down (uvicorn then
    delivers a disconnect), even when no event comes: a reader of the client wakes it with a
    sentinel, so an idle stream cannot hold the server's shutdown until its graceful timeout. The
    wait itself stays one ``queue.get()``: an event is one hop of the event loop from its
    publisher (waiting on two futures at once took three, and under a request flood the e-stop's
    event then arrived ~130 ms late instead of ~15 ms)."""
    principal = await connection_principal(ws, "events")
    if principal is None:
        await ws.close(code=4401, reason="missing or invalid token")
        return
    await ws.accept()
    hub = ws.app.state.hub
    subscriber, queue = hub.subscribe()
    standing = _Standing()
    gone = asyncio.ensure_future(_until_disconnect(ws, principal, queue, standing))
    gone.add_done_callback(lambda _: _wake(queue))
    recheck = asyncio.ensure_future(_recheck(ws, principal, standing, queue))
    try:
        await ws.send_json({"type": "hello", "role": principal.role, "mode": ws.app.state.runtime.mode_status()})
        while True:
            msg = await queue.get()
            if msg is None or gone.done() or standing.revoked:
                return
            dropped = hub.take_dropped(subscriber)
            if dropped:
                await ws.send_json({"type": "dropped", "count": dropped})
            await ws.send_json(msg)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(subscriber)
        gone.cancel()
        recheck.cancel()
        if standing.revoked:
            try:
                await ws.close(code=4401, reason="the token was revoked")
            except RuntimeError:  # already closed
                pass


#: An open stream re-checks its token this often (the token cache's own 5 s, and the viewer's): a
#: revoked token's stream is closed, and its teleop messages are refused from the check on.
RECHECK_S = 5.0


class _Standing:
    """Whether the stream's token still stands (set by :func:`_recheck`)."""

    revoked = False


async def _recheck(ws: WebSocket, principal, standing: _Standing, queue: asyncio.Queue) -> None:
    """Every :data:`RECHECK_S`, the token in the database (in the thread pool): revoked, or its
    role changed, ends the stream (4401), as it ends the viewer's."""
    from app.auth import authenticate_id

    db = ws.app.state.db
    while True:
        await asyncio.sleep(RECHECK_S)
        try:
            now = await asyncio.to_thread(authenticate_id, db, principal.token_id)
        except Exception:  # the database not answering is not a revocation: check again later
            continue
        if now is None or now.role != principal.role:
            standing.revoked = True
            _wake(queue)
            return


def _wake(queue: asyncio.Queue) -> None:
    """The client left: wake the handler (a full queue wakes it anyway, and it then sees it gone)."""
    try:
        queue.put_nowait(None)
    except asyncio.QueueFull:
        pass


async def _until_disconnect(ws: WebSocket, principal, queue: asyncio.Queue, standing: _Standing) -> None:
    """Read what the client sends until the connection closes: teleop messages (contract §10) are
    applied; anything else is ignored. A refused teleop message is answered on the stream."""
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text and '"teleop"' in text:
                reply = _teleop(ws, principal, text, revoked=standing.revoked)
                if reply is not None:
                    try:
                        queue.put_nowait(reply)
                    except asyncio.QueueFull:
                        pass
    except (WebSocketDisconnect, RuntimeError):  # already closed
        pass


def _teleop(ws: WebSocket, principal, text: str, *, revoked: bool = False) -> dict | None:
    """Apply one ``{"type": "teleop", ...}`` message (on the event loop, as ``POST /teleop``);
    None when applied, else the refusal to send back."""
    try:
        data = json.loads(text)
    except ValueError:
        return {"type": "teleop_refused", "seq": None, "reason": "not JSON"}
    if not isinstance(data, dict) or data.get("type") != "teleop":
        return None
    seq = data.get("seq")
    if revoked:
        return {"type": "teleop_refused", "seq": seq, "reason": "the token was revoked"}
    if not principal.may("takeover"):
        return {"type": "teleop_refused", "seq": seq, "reason": f"the role {principal.role} may not teleoperate"}
    try:
        body = TeleopIn(**{k: v for k, v in data.items() if k != "type"})
        ws.app.state.runtime.motion.teleop_message(
            seq=body.seq, delta_mm=body.delta_mm, deadman=body.deadman, clutch=body.clutch
        )
    except ValidationError as exc:
        return {"type": "teleop_refused", "seq": seq, "reason": _first_error(exc)}
    except (ServiceError, HybridCalError) as exc:
        return {"type": "teleop_refused", "seq": seq, "reason": str(exc)}
    return None


def _first_error(exc: ValidationError) -> str:
    e = exc.errors()[0]
    return f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}"
