"""``/pointer`` and ``/sim/pointer``: the tracked pointer's state, pivot calibration and digitising.

Each measurement renders (in simulation) and measures stereo frames, ~70 ms a frame: plain ``def``
handlers, so FastAPI runs them in its thread pool, off the event loop.
"""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CanPoint, CanRead, PointerDep
from app.api.schemas import DigitiseIn, DigitiseOut, PivotIn, PivotOut, PointerOut, SimPointerIn, SimPointerOut

router = APIRouter(tags=["pointer"])


@router.get("/pointer")
def pointer_state(pointer: PointerDep, _: CanRead) -> PointerOut:
    """Whether the camera sees the pointer now, its calibration, and its board."""
    return PointerOut(**pointer.status())


@router.post("/pointer/pivot")
def pivot_calibrate(pointer: PointerDep, p: CanPoint, body: PivotIn | None = None) -> PivotOut:
    """Pivot calibration: the tip offset from ``poses`` frames of the pointer pivoted in a divot."""
    return PivotOut(**pointer.pivot((body or PivotIn()).poses, actor=p.actor))


@router.post("/pointer/digitise")
def digitise(pointer: PointerDep, p: CanPoint, body: DigitiseIn | None = None) -> DigitiseOut:
    """The pointer's tip in the camera frame (mm), with its covariance (mm²)."""
    return DigitiseOut(**pointer.digitise((body or DigitiseIn()).frames, actor=p.actor))


@router.post("/sim/pointer", responses={404: {"description": "without --sim, or no simulated patient"}})
def sim_touch(body: SimPointerIn, pointer: PointerDep, _: CanPoint) -> SimPointerOut:
    """Simulation: put the simulated pointer's tip on a point of the patient (model frame) or the camera frame."""
    return SimPointerOut(**pointer.sim_touch(camera_mm=body.touch_camera_mm, model_mm=body.touch_model_mm))
