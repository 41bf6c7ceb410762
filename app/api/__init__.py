"""``/api/v1``: the contract's endpoints (§6) and what the dashboard and hospital tools need.

One router per resource in :mod:`.routes`; handlers parse, call one service function and shape
the answer. Their dependencies (who asks, which service) are :mod:`.deps`' aliases; errors are
mapped to HTTP once, by class (:mod:`app.errors`).
"""

from __future__ import annotations

from fastapi import APIRouter

from .routes import (
    audit,
    calibrations,
    capture,
    events,
    health,
    igtl,
    mode,
    models,
    motion,
    pointer,
    regions,
    registrations,
    sim,
    tickets,
    tracking,
    viewer,
)
from .schemas import ErrorOut

ERROR_DESCRIPTIONS = {
    401: "missing or invalid bearer token",
    403: "the role may not do this",
    404: "unknown id",
    409: "refused in the current state (the reason is in detail, the kind in code)",
    413: "request body over the size limit",
    422: "invalid input: pydantic's reasons (a list) or the core's message (a sentence)",
}

api_router = APIRouter(
    prefix="/api/v1",
    responses={status: {"model": ErrorOut, "description": text} for status, text in ERROR_DESCRIPTIONS.items()},
)
for module in (health, mode, calibrations, capture, tracking, regions, audit, viewer, events):
    api_router.include_router(module.router)
for module in (models, registrations, sim, pointer):  # the registration of the anatomy, and its pointer
    api_router.include_router(module.router)
api_router.include_router(motion.router)  # tasks and teleoperation
api_router.include_router(igtl.router)  # the OpenIGTLink bridge (3D Slicer, PLUS)
api_router.include_router(tickets.router)  # single-use tickets for WebSockets and the viewer's iframes

__all__ = ["api_router"]
