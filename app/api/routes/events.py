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

    The handler ends as soon as the client goes away or the server shuts down (uvicorn then
    delivers a disconnect), even when no event comes: a reader of the client wakes it with a
    sentinel, so an idle stream cannot hold the server's shutdown until its graceful timeout. The
    wait itself stays one ``queue.get()``: an event is one hop of the event loop from its
    publisher (waiting on two futures at once took three, and under a request flood the e-stop's
    event then arrived ~130 ms late instead of ~15 ms)."""
    principal = await principal_of(ws.app.state.tokens, bearer_token(ws))
    if principal is None:
        await ws.close(code=4401, reason="missing or invalid token")
        return
    await ws.accept()
    hub = ws.app.state.hub
    subscriber, queue = hub.subscribe()
    gone = asyncio.ensure_future(_until_disconnect(ws))
    gone.add_done_callback(lambda _: _wake(queue))
    try:
        await ws.send_json({"type": "hello", "role": principal.role, "mode": ws.app.state.runtime.mode_status()})
        while True:
            msg = await queue.get()
            if msg is None or gone.done():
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


def _wake(queue: asyncio.Queue) -> None:
    """The client left: wake the handler (a full queue wakes it anyway, and it then sees it gone)."""
    try:
        queue.put_nowait(None)
    except asyncio.QueueFull:
        pass


async def _until_disconnect(ws: WebSocket) -> None:
    """Read (and ignore) what the client sends, until the connection closes."""
    try:
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass
    except (WebSocketDisconnect, RuntimeError):  # already closed
        pass
