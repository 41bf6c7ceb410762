"""``/mode`` (contract §6): the robot's mode, requests to change it, e-stop, the handles, reset,
alarms, and the state table as a graph. The supervisor decides; a refusal is a 409 with its reason."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import CanAcknowledge, CanEstop, CanRead, CanRequestMode, CanReset, CanTakeOver, RuntimeDep
from app.api.schemas import ModeGraphOut, ModeIn, ModeOut, ReasonIn
from app.errors import ModeRefused
from app.runtime import Runtime
from app.supervisor import Outcome, table_dot, table_json

router = APIRouter(tags=["mode"])


def _answer(rt: Runtime, out: Outcome, *, refuse: bool = True) -> dict:
    """The mode now, with the event's own reason; a refused event is a :class:`ModeRefused`."""
    if refuse and not out.accepted:
        raise ModeRefused(out.reason)
    return rt.mode_status() | {"reason": out.reason}


@router.get("/mode", response_model=ModeOut)
async def get_mode(rt: RuntimeDep, _: CanRead) -> dict:
    return rt.mode_status()


@router.post("/mode", response_model=ModeOut)
def request_mode(body: ModeIn, rt: RuntimeDep, p: CanRequestMode) -> dict:
    return _answer(rt, rt.supervisor.request(body.target, actor=p.actor, reason=body.reason))


@router.post("/mode/estop", response_model=ModeOut)
async def estop(rt: RuntimeDep, p: CanEstop, body: ReasonIn | None = None) -> dict:
    """Always accepted, from any authenticated role: latches ``fault``.

    Runs on the event loop itself (no thread-pool hop): the supervisor's e-stop is a table lookup
    and one audit commit (a few ms of fsync), worth blocking the loop for."""
    return _answer(rt, rt.supervisor.estop(actor=p.actor, reason=body.reason if body else ""), refuse=False)


@router.post("/mode/takeover", response_model=ModeOut)
async def takeover(rt: RuntimeDep, p: CanTakeOver, body: ReasonIn | None = None) -> dict:
    """The surgeon's handles take the robot: any mode but ``fault`` goes to ``tele_surgical``."""
    return _answer(rt, rt.take_over(actor=p.actor, reason=body.reason if body else ""))


@router.post("/mode/release", response_model=ModeOut)
def release(rt: RuntimeDep, p: CanTakeOver) -> dict:
    """The surgeon lets go of the handles: ``tele_surgical`` holds in ``standby``."""
    return _answer(rt, rt.release_handles(actor=p.actor), refuse=False)


@router.post("/mode/reset", response_model=ModeOut)
def reset(rt: RuntimeDep, p: CanReset, body: ReasonIn | None = None) -> dict:
    return _answer(rt, rt.supervisor.reset(actor=p.actor, reason=body.reason if body else ""))


@router.post("/alarms/acknowledge", response_model=ModeOut)
def acknowledge(rt: RuntimeDep, p: CanAcknowledge) -> dict:
    return _answer(rt, rt.supervisor.acknowledge_alarms(actor=p.actor), refuse=False)


@router.get("/mode/graph")
def mode_graph(_: CanRead) -> ModeGraphOut:
    return ModeGraphOut(table=table_json(), dot=table_dot())
