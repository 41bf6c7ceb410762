"""What the devices report: the robot (joints, the calibration in force), the camera tracking's
health, the tool's clearance, and the camera's live thumbnail."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import CanRead, RuntimeDep
from app.api.schemas import RobotOut, ToolOut, TrackingOut
from app.errors import CameraUnavailable
from app.services.preview import board_label, preview_jpeg

router = APIRouter(tags=["robot"])


@router.get("/robot", response_model=RobotOut)
def robot(rt: RuntimeDep, _: CanRead) -> dict:
    return rt.robot_status()


@router.get("/tracking", response_model=TrackingOut, response_model_exclude_unset=True)
async def tracking(rt: RuntimeDep, _: CanRead) -> dict:
    """The camera tracking's health: rate, latency, gaps, invalid frames, the last failure."""
    return rt.tracking_status()


@router.get("/tool", response_model=ToolOut)
async def tool(rt: RuntimeDep, _: CanRead) -> dict:
    return rt.tool_status()


@router.get(
    "/camera/preview",
    response_class=Response,
    responses={200: {"content": {"image/jpeg": {}}, "description": "left | right, detected corners drawn"}},
)
async def camera_preview(rt: RuntimeDep, _: CanRead, width: Annotated[int, Query(ge=120, le=1280)] = 480) -> Response:
    """Both camera images side by side (each ``width`` px wide) with the detected chessboard drawn:
    the technician's check that the camera sees the board. ``X-Board-Left`` / ``X-Board-Right``
    carry each image's detection status (``ok``, ``not_found``, ...) and reason."""
    frame = await run_in_threadpool(rt.hardware.camera.grab)
    if frame is None:
        raise CameraUnavailable("the camera delivers no frames")
    jpeg, status = await run_in_threadpool(preview_jpeg, frame, rt.robot, width)
    headers = {f"X-Board-{side.title()}": f"{st}; {why}".strip("; ") for side, (st, why) in status.items()}
    headers["X-Board-Type"] = board_label(rt.robot)  # which board the camera looks for (chessboard, ChArUco)
    return Response(jpeg, media_type="image/jpeg", headers=headers | {"Cache-Control": "no-store"})
