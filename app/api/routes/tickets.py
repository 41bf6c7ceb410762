"""``POST /tickets``: a short-lived, single-use ticket for a URL a browser opens without headers
(a WebSocket, an iframe), so that the bearer token itself never appears in a URL (app/tickets.py)."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CanRead, TicketsDep
from app.api.schemas import TicketIn, TicketOut

router = APIRouter(tags=["service"])


@router.post("/tickets", status_code=201)
async def issue_ticket(body: TicketIn, tickets: TicketsDep, principal: CanRead) -> TicketOut:
    """A ticket that opens ``purpose`` once within ``expires_in_s`` (≈30 s), as the caller's token
    would (its role; it dies with the token): ``/api/v1/events?ticket=`` or ``/viewer/?ticket=``.
    Needs the bearer header (any role)."""
    t = tickets.issue(principal, body.purpose)
    return TicketOut(
        ticket=t.ticket, purpose=body.purpose, expires_at=t.expires_at.isoformat(), expires_in_s=t.expires_in_s
    )
