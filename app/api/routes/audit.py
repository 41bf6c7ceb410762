"""``/audit``: the supervisor's hash-chained log as stored, and its verification."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.api.deps import AuditDep, CanRead
from app.api.schemas import AuditOut

router = APIRouter(tags=["audit"])


@router.get("/audit", response_model=AuditOut)
def audit(
    store: AuditDep,
    _: CanRead,
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict:
    """Stored entries (oldest first) and the verification of the whole stored chain."""
    return store.page(offset=offset, limit=limit)
