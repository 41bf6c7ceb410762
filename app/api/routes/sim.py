"""``/sim``: the simulator's ground truth and its patient (``serve --sim`` only: 404 otherwise)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import CanRead, CanSeeSimTruth, RuntimeDep
from app.api.schemas import SimPatientOut, SimTruthOut
from app.services import sim

router = APIRouter(prefix="/sim", tags=["simulation"])


@router.get("/truth", response_model=SimTruthOut)
def truth(rt: RuntimeDep, _: CanRead, __: CanSeeSimTruth) -> dict:
    """``T_a``, ``T_b``, the simulated patient's ``T_camera_model`` and the true tool tip now (admin)."""
    return sim.truth(rt)


@router.get("/patient", response_model=SimPatientOut)
async def patient(rt: RuntimeDep, _: CanRead) -> dict:
    """The simulated patient's plan as a CT plan gives it (model frame): fiducials, targets, check points."""
    return await run_in_threadpool(sim.patient_plan, rt)


@router.get(
    "/patient.stl",
    response_class=Response,
    responses={200: {"content": {"model/stl": {}}, "description": "the bone mesh, binary STL, model frame, mm"}},
)
async def patient_stl(rt: RuntimeDep, _: CanRead) -> Response:
    return Response(await run_in_threadpool(sim.patient_stl, rt), media_type="model/stl")
