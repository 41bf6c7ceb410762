"""``/registrations`` and ``/registration`` (contract §9): registrations of the patient's anatomy,
their decision (accept puts one in force, reject withdraws it), and the one in force."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from app.api.deps import CanRead, CanRegister, RegistrationsDep
from app.api.schemas import RegistrationIn, RegistrationOut, RegistrationSummaryOut

router = APIRouter(tags=["registration"])


@router.post("/registrations", status_code=201, response_model=RegistrationOut, response_model_exclude_unset=True)
async def create_registration(body: RegistrationIn, registrations: RegistrationsDep, p: CanRegister) -> dict:
    """Fit ``T_camera_model`` (stored as ``proposed``); the core's refusals are 422, nothing stored."""
    return await run_in_threadpool(registrations.create, body.model_dump(exclude_none=True), p.actor)


@router.get("/registrations", response_model=list[RegistrationSummaryOut])
def list_registrations(registrations: RegistrationsDep, _: CanRead) -> list[dict]:
    return registrations.list()


@router.get("/registrations/{reg_id}", response_model=RegistrationOut, response_model_exclude_unset=True)
def get_registration(reg_id: int, registrations: RegistrationsDep, _: CanRead) -> dict:
    return registrations.get(reg_id)


@router.post("/registrations/{reg_id}/accept", response_model=RegistrationOut, response_model_exclude_unset=True)
def accept_registration(reg_id: int, registrations: RegistrationsDep, p: CanRegister) -> dict:
    """Put the registration in force (the previous one is superseded); 409 if rejected or superseded."""
    return registrations.accept(reg_id, p.actor)


@router.post("/registrations/{reg_id}/reject", response_model=RegistrationOut, response_model_exclude_unset=True)
def reject_registration(reg_id: int, registrations: RegistrationsDep, p: CanRegister) -> dict:
    """Reject it (withdrawn if it was in force: ``active`` is left); 409 if already rejected."""
    return registrations.reject(reg_id, p.actor)


@router.get("/registration", response_model=RegistrationOut, response_model_exclude_unset=True)
def registration_in_force(registrations: RegistrationsDep, _: CanRead) -> dict:
    """The registration in force (404 if none)."""
    return registrations.require_in_force()
