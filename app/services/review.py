"""The review before activation, and activation: a result goes in force only if it passes.

``GET /calibrations/{id}/review`` shows the same checks that ``POST /calibrations/{id}/activate``
enforces: blocking ones (with the refusal activation answers) and advice.
"""

from __future__ import annotations

from app.errors import Conflict
from app.runtime import Runtime
from calib_core.formats import mean_position_error_mm

from .sessions import SessionService

CONDITION_ADVICE = 100.0  # above it, more varied poses would sharpen the estimate markedly


def review(result: dict, *, max_error_mm: float) -> list[dict]:
    """The checks a result passes or fails before it may be put in force (``blocking``, with the
    ``refusal`` that ``activate`` answers) and the advice that does not block (``blocking: False``)."""
    err = mean_position_error_mm(result)
    indices = result.get("pose_indices")  # outliers are numbered in the solved file: say the session's
    outliers = [o["pose"] if indices is None else indices[o["pose"]] for o in result.get("outlier_poses") or []]
    cond = (result.get("identifiability") or {}).get("condition_number")
    converged = bool(result.get("converged", False))
    return [
        {
            "id": "converged",
            "check": "the solve converged",
            "value": converged,
            "limit": True,
            "passed": converged,
            "blocking": True,
            "refusal": "the solve did not converge: this result cannot be put in force",
        },
        {
            "id": "error",
            "check": "mean position error after calibration |t_c - t_m| (mm)",
            "value": err,
            "limit": max_error_mm,
            "passed": err <= max_error_mm,
            "blocking": True,
            "refusal": f"mean position error after calibration {err:.3f} mm exceeds the limit {max_error_mm} mm",
        },
        {
            "id": "outliers",
            "check": "poses whose corners fit far worse than the median pose (outliers)",
            "value": outliers,
            "limit": [],
            "passed": not outliers,
            "blocking": False,
        },
        {
            "id": "condition",
            "check": "identification Jacobian condition number (columns equilibrated)",
            "value": cond,
            "limit": CONDITION_ADVICE,
            "passed": cond is not None and cond <= CONDITION_ADVICE,
            "blocking": False,
        },
    ]


def review_latest(sessions: SessionService, session_id: str, *, max_error_mm: float) -> dict:
    """``GET /calibrations/{id}/review``: the latest result's checks, whether the blocking ones
    pass, and the nominal twists (the seed's Table 1 shows them beside the identified ones)."""
    result_id, result = sessions.latest_result(session_id)
    checks = review(result, max_error_mm=max_error_mm)
    return {
        "result_id": result_id,
        "checks": checks,
        "passed": all(c["passed"] for c in checks if c["blocking"]),
        "nominal_xi": sessions.nominal_twists(session_id),
    }


def activate_latest(sessions: SessionService, runtime: Runtime, session_id: str, actor: str) -> dict:
    """Put the session's latest result in force: stored first (it survives a restart), then in
    the supervisor. :class:`Conflict` with the first blocking check's refusal if it fails one."""
    result_id, result = sessions.latest_result(session_id)
    if sessions.has_flange_poses(session_id):
        raise Conflict(
            "this result comes from flange poses (contract §8): its T_b is the platform on the flange, not "
            "the triglide's base, so it cannot be the hybrid robot's calibration in force"
        )
    checks = review(result, max_error_mm=runtime.settings.calibration_max_error_mm)
    refusals = [c["refusal"] for c in checks if c["blocking"] and not c["passed"]]
    if refusals:
        raise Conflict(refusals[0])
    with sessions.activation_lock:  # the supervisor takes them in the order they are stored
        activated_at = sessions.record_activation(result_id, actor)
        out = runtime.activate(result, activated_at=activated_at, result_id=result_id, actor=actor)
    return {
        "result_id": result_id,
        "activated_at": activated_at.isoformat(),
        "error_mm": mean_position_error_mm(result),
        "reason": out.reason,
    }
