"""``WS /events``: the live event stream (mode, audit, tool, capture, pose, solve, regions)."""

from __future__ import annotations

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from app.api.deps import bearer_token, principal_of

router = APIRouter(tags=["events"])


@router.websocket("/events")
async def events(ws: WebSocket):
    """Live events. Authenticate with ``Authorization: Bearer`` or ``?token=`` (browsers cannot set
    headers on a WebSocket). The first message is ``hello`` with the current mode; a client too
    slow to keep up is told how many messages it lost (``dropped``)."""
    principal = await principal_of(ws.app.state.tokens, bearer_token(ws))
    if principal is None:
        await ws.close(code=4401, reason="missing or invalid token")
        return
    await ws.accept()
    hub = ws.app.state.hub
    subscriber, queue = hub.subscribe()
    try:
        await ws.send_json({"type": "hello", "role": principal.role, "mode": ws.app.state.runtime.mode_status()})
        while True:
            msg = await queue.get()
            dropped = hub.take_dropped(subscriber)
            if dropped:
                await ws.send_json({"type": "dropped", "count": dropped})
            await ws.send_json(msg)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.unsubscribe(subscriber)
