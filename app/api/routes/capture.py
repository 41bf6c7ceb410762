"""``POST /calibrations/{id}/capture``: the guided capture (the robot moves, in ``calibrating`` only)."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CanCalibrate, CaptureDep
from app.api.schemas import CapturedPoseOut, CaptureIn

router = APIRouter(prefix="/calibrations", tags=["calibrations"])


@router.post("/{sid}/capture", status_code=201, response_model=CapturedPoseOut, response_model_exclude_unset=True)
async def capture(sid: str, capture: CaptureDep, _: CanCalibrate, body: CaptureIn | None = None) -> dict:
    """Move to the next suggested (or the given) pose, grab a stereo pair, measure it, store it.

    Only in ``calibrating`` mode (the robot moves on its own); one capture at a time. A frame
    without a measurable board is a 409 (``board_not_measured``): the request was fine."""
    body = body or CaptureIn()
    return await capture.capture(sid, q_serial=body.q_serial, q_parallel=body.q_parallel)
