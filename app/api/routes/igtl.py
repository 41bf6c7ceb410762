"""``/igtl``: the OpenIGTLink bridge's state (docs/slicer.md): where it listens, the client,
what it sent, took and dropped, and its last error."""

from __future__ import annotations

from fastapi import APIRouter, Request

from app.api.deps import CanRead
from app.api.schemas import IgtlOut

router = APIRouter(tags=["igtl"])


@router.get("/igtl")
async def igtl(request: Request, _: CanRead) -> IgtlOut:
    """Enabled only with ``serve --igtl-port``; the counts since the service started."""
    bridge = getattr(request.app.state, "igtl", None)
    return IgtlOut(enabled=False) if bridge is None else IgtlOut(**bridge.status())
