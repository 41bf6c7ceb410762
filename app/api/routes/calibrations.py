"""``/calibrations`` (contract §6): sessions, their poses, the solve and its result, the review
before activation, activation, and the registration inspection."""

from __future__ import annotations

from fastapi import APIRouter, Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import CanCalibrate, CanRead, HubDep, RuntimeDep, SessionsDep, SettingsDep
from app.api.schemas import (
    ActivationOut,
    CornersOut,
    InspectionOut,
    MeasurementsOut,
    NextPoseOut,
    ObservabilityOut,
    PoseIn,
    PoseOut,
    PosePatch,
    ResultOut,
    ReviewOut,
    SessionIn,
    SessionOut,
    SolveIn,
)
from app.services import inspection as insp
from app.services import planning
from app.services.review import activate_latest, review_latest

router = APIRouter(prefix="/calibrations", tags=["calibrations"])


# ------------------------------------------------------------------------------- sessions
@router.post("", status_code=201, response_model=SessionOut)
def create_session(sessions: SessionsDep, p: CanCalibrate, body: SessionIn | None = None) -> dict:
    body = body or SessionIn()
    nominal = body.nominal.model_dump() if body.nominal else None
    return sessions.create(p.actor, robot=body.robot, nominal=nominal)


@router.get("", response_model=list[SessionOut], response_model_exclude_unset=True)
def list_sessions(sessions: SessionsDep, _: CanRead) -> list[dict]:
    return sessions.list()


@router.get("/{sid}", response_model=SessionOut)
def get_session(sid: str, sessions: SessionsDep, _: CanRead) -> dict:
    return sessions.get(sid)


@router.delete("/{sid}", status_code=204)
def delete_session(sid: str, sessions: SessionsDep, _: CanCalibrate) -> Response:
    sessions.delete(sid)
    return Response(status_code=204)


# ---------------------------------------------------------------------------------- poses
@router.post("/{sid}/poses", status_code=201, response_model=PoseOut, response_model_exclude_unset=True)
def add_pose(sid: str, body: PoseIn, sessions: SessionsDep, hub: HubDep, _: CanCalibrate) -> dict:
    out = sessions.add_pose(sid, body.model_dump(exclude_none=True))
    hub.publish("pose", session=sid, index=out["index"], source="api")
    return out


@router.get("/{sid}/poses", response_model=list[PoseOut], response_model_exclude_unset=True)
def list_poses(sid: str, sessions: SessionsDep, _: CanRead, full: bool = True) -> list[dict]:
    return sessions.poses(sid, full=full)


@router.get("/{sid}/poses/{index}", response_model=PoseOut, response_model_exclude_unset=True)
def get_pose(sid: str, index: int, sessions: SessionsDep, _: CanRead) -> dict:
    return sessions.get_pose(sid, index)


@router.patch("/{sid}/poses/{index}", response_model=PoseOut, response_model_exclude_unset=True)
def patch_pose(sid: str, index: int, body: PosePatch, sessions: SessionsDep, _: CanCalibrate) -> dict:
    return sessions.set_excluded(sid, index, excluded=body.excluded)


@router.delete("/{sid}/poses/{index}", status_code=204)
def delete_pose(sid: str, index: int, sessions: SessionsDep, _: CanCalibrate) -> Response:
    sessions.delete_pose(sid, index)
    return Response(status_code=204)


@router.get("/{sid}/poses/{index}/corners", response_model=CornersOut)
def pose_corners(sid: str, index: int, sessions: SessionsDep, _: CanRead) -> dict:
    """One pose's measured and predicted corners (camera frame, mm) at the best estimate."""
    return insp.pose_corners(sessions, sid, index)


@router.get("/{sid}/measurements", response_model=MeasurementsOut, response_model_exclude_unset=True)
def export_measurements(sid: str, sessions: SessionsDep, _: CanRead) -> dict:
    """The session as the contract's measurement file (§2), excluded poses left out."""
    return sessions.measurement_file(sid)[0]


# ------------------------------------------------------------------------------- planning
@router.get("/{sid}/observability", response_model=ObservabilityOut)
def observability(sid: str, sessions: SessionsDep, _: CanRead) -> dict:
    return insp.observability(sessions, sid)


@router.get("/{sid}/next-pose", response_model=NextPoseOut)
def next_pose(sid: str, sessions: SessionsDep, rt: RuntimeDep, _: CanRead) -> dict:
    """The pose a capture would move to now (D-optimal, reachable with the board in view)."""
    return planning.next_pose(
        sessions, sid, stereo=rt.stereo, current=rt.hardware.robot.joints(), tracked=rt.tracked_pose()
    )


# -------------------------------------------------------------------------------- results
@router.post("/{sid}/solve", response_model=ResultOut)
async def solve(sid: str, sessions: SessionsDep, hub: HubDep, p: CanCalibrate, body: SolveIn | None = None) -> dict:
    """Identify ``T_a``, ``T_b`` from the session's used poses; each LM step is published as it
    is taken (``solve`` events: started, iteration …, finished or failed)."""
    body = body or SolveIn()
    hub.publish("solve", session=sid, state="started", method=body.method)

    def progress(step: dict) -> None:  # from the solver's thread
        hub.publish("solve", session=sid, state="iteration", **step)

    try:
        result = await run_in_threadpool(
            sessions.solve,
            sid,
            p.actor,
            method=body.method,
            robust=body.robust,
            robot_noise=body.robot_noise,
            on_iteration=progress,
        )
    except Exception as exc:
        hub.publish("solve", session=sid, state="failed", reason=str(exc))
        raise
    hub.publish("solve", session=sid, state="finished", result_id=result["result_id"], iterations=result["iterations"])
    return result


@router.get("/{sid}/result", response_model=ResultOut)
def get_result(sid: str, sessions: SessionsDep, _: CanRead) -> dict:
    return sessions.latest_result(sid)[1]


@router.get("/{sid}/review", response_model=ReviewOut, response_model_exclude_unset=True)
def review(sid: str, sessions: SessionsDep, settings: SettingsDep, _: CanRead) -> dict:
    """The latest result's checks before activation: blocking ones (``activate`` refuses a result
    that fails them) and advice."""
    return review_latest(sessions, sid, max_error_mm=settings.calibration_max_error_mm)


@router.post("/{sid}/activate", response_model=ActivationOut)
def activate(sid: str, sessions: SessionsDep, rt: RuntimeDep, p: CanCalibrate) -> dict:
    """Make the session's latest result the calibration in force (refused if it fails the review)."""
    return activate_latest(sessions, rt, sid, p.actor)


@router.get("/{sid}/inspection", response_model=InspectionOut)
def inspection(sid: str, sessions: SessionsDep, rt: RuntimeDep, _: CanRead) -> dict:
    """Registration inspection: per-pose corner residuals at the best estimate (the latest result,
    else a quick solve, else the nominal), their statistics, and the predicted error at the tool
    tip at the robot's current joints (from the latest result's covariance)."""
    return insp.inspection(sessions, sid, rt.hardware.robot.joints())
