"""``/health`` (no token), ``/roles`` and ``/me``: is the service up, and who may do what."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CanRead
from app.api.schemas import HealthOut, MeOut
from app.auth import PERMISSIONS

router = APIRouter(tags=["service"])


@router.get("/health")
async def health() -> HealthOut:
    return HealthOut(status="ok")


@router.get("/roles")
def roles(_: CanRead) -> dict[str, list[str]]:
    """Which role may do what (``read`` covers every GET)."""
    return {action: sorted(r) for action, r in PERMISSIONS.items()}


@router.get("/me")
def me(p: CanRead) -> MeOut:
    return MeOut(role=p.role, label=p.label, may=sorted(a for a in PERMISSIONS if p.may(a)))
