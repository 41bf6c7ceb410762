"""``WS /events``: the live event stream (mode, audit, tool, capture, pose, solve, regions)."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.api.deps import bearer_token, principal_of

router = APIRouter(tags=["events"])


@router.websocket("/events")
async def events(ws: WebSocket):
    """Live events. Authenticate with ``Authorization: Bearer`` or ``?token=`` (browsers cannot set
    headers on a WebSocket). The first message is ``hello`` with the current mode; a client too
    slow to keep up is told how many messages it lost (``dropped``).

    Waits on the next event and on the client at once: the handler ends as soon as the client goes
    away or the server shuts down (uvicorn then delivers a disconnect), even when no event comes;
    otherwise an idle stream would hold the server's shutdown until its graceful timeout."""
    principal = await principal_of(ws.app.state.tokens, bearer_token(ws))
    if principal is None:
        await ws.close(code=4401, reason="missing or invalid token")
        return
    await ws.accept()
    hub = ws.app.state.hub
    subscriber, queue = hub.subscribe()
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
            dropped = hub.take_dropped(subscriber)
            if dropped:
                await ws.send_json({"type": "dropped", "count": dropped})
            await ws.send_json(msg)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(subscriber)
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
