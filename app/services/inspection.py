"""Registration inspection: how well the best estimate explains each pose's corners, how well the
poses determine it, and what its uncertainty means at the tool tip.

All at one :class:`~app.services.sessions.Estimate` per call (the latest result, else a quick
solve, else the nominal), in the camera frame, mm.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from calib_core.identification.design import condition_number, flange_pose_information, pose_information
from calib_core.identification.uncertainty import point_uncertainty
from calib_core.numbers import finite_or_none
from calib_core.robot import HybridRobot

from .sessions import SessionService


def corners_of(robot: HybridRobot, pose: dict, T_a: np.ndarray, T_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A pose's measured corners and those predicted by ``T_a``, ``T_b`` ((M, 3) each, paired row
    by row; camera frame, mm).

    A pose given as ``T_camera_platform`` (no points) is measured as the board at that pose;
    unordered points (possibly fewer than the board's corners) are paired with the predicted
    corners by the optimal assignment."""
    if pose.get("T_base_flange") is not None:  # contract §8: T_a · T_base_flange · T_b
        predicted = robot.pattern_in_camera(T_a @ np.asarray(pose["T_base_flange"], float) @ T_b)
    else:
        predicted = robot.pattern_in_camera(robot.forward(pose["q_serial"], pose["q_parallel"], T_a, T_b))
    if pose.get("points_camera") is None:
        return robot.pattern_in_camera(np.asarray(pose["T_camera_platform"], float)), predicted
    measured = np.asarray(pose["points_camera"], float)
    if pose.get("ids") is not None:  # the corners seen of a partly covered board (contract §7)
        return measured, predicted[np.asarray(pose["ids"], int)]
    if not pose.get("ordered", True):
        cost = np.linalg.norm(measured[:, None, :] - predicted[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)  # rectangular: every measured point gets a corner
        order = np.argsort(cols)
        return measured[rows[order]], predicted[cols[order]]
    return measured, predicted


def residual_summary(d: np.ndarray) -> dict:
    """RMS and max (mm) of corner residual magnitudes ``d`` (M,)."""
    return {"rms_mm": float(np.sqrt(np.mean(d**2))), "max_mm": float(d.max())}


def observability_at(robot: HybridRobot, meas: dict, T_a: np.ndarray, T_b: np.ndarray) -> dict:
    """The condition number of the poses' Fisher information at ``T_a``, ``T_b``."""
    if meas["poses"] and meas["poses"][0].get("T_base_flange") is not None:
        G = np.array([p["T_base_flange"] for p in meas["poses"]], float)
        info = flange_pose_information(robot.pattern, G, T_a, T_b).sum(0)
        return {"poses": len(G), "condition_number": finite_or_none(condition_number(info))}
    q = np.array([p["q_serial"] for p in meas["poses"]]).reshape(-1, robot.serial.dof)
    p = np.array([p["q_parallel"] for p in meas["poses"]]).reshape(-1, 3)
    if not len(q):
        return {"poses": 0, "condition_number": None}
    info = pose_information(robot, q, p, T_a, T_b).sum(0)
    return {"poses": len(q), "condition_number": finite_or_none(condition_number(info))}


def tool_tip_error(robot: HybridRobot, current, result: tuple[int, dict] | None) -> dict | None:
    """The result's predicted error at the tool tip at the ``current`` joints (None without either)."""
    if current is None or result is None or robot.serial is None:
        return None
    rid, res = result
    u = point_uncertainty(
        robot, current[0], current[1], res["xi_a"], res["xi_b"], res["covariance_xi"], robot.tool_point
    )
    return {
        "result_id": rid,
        "position_mm": u.position_mm.tolist(),
        "sigma_mm": u.sigma_mm.tolist(),
        "rms_mm": u.rms_mm,
        "bound95_mm": u.bound_mm(0.95),
    }


def observability(sessions: SessionService, session_id: str) -> dict:
    """``GET /calibrations/{id}/observability``: the used poses' condition number at the estimate."""
    robot = sessions.robot(session_id)
    meas, _ = sessions.measurement_file(session_id)
    if not meas["poses"]:
        return {"poses": 0, "condition_number": None}
    est = sessions.estimate(session_id, meas)
    return observability_at(robot, meas, est.T_a, est.T_b)


def pose_corners(sessions: SessionService, session_id: str, index: int) -> dict:
    """One pose's measured and predicted corners (camera frame, mm) at the best estimate."""
    pose = sessions.get_pose(session_id, index)
    est = sessions.estimate(session_id)
    measured, predicted = corners_of(sessions.robot(session_id), pose, est.T_a, est.T_b)
    d = np.linalg.norm(measured - predicted, axis=1)
    return {
        "index": index,
        "excluded": pose["excluded"],
        "source": est.source,
        "measured_mm": measured.tolist(),
        "predicted_mm": predicted.tolist(),
        "residual_mm": d.tolist(),
        **residual_summary(d),
    }


def inspection(sessions: SessionService, session_id: str, current: tuple[np.ndarray, np.ndarray] | None) -> dict:
    """Every pose's corner residual at the best estimate (excluded poses too: why was it bad?),
    statistics over the used poses, the observability at the same estimate, and the latest
    result's predicted error at the tool tip at the ``current`` joints."""
    robot = sessions.robot(session_id)
    rows = sessions.poses(session_id, full=True)
    if not rows:
        empty = {"poses": 0, "condition_number": None}
        return {"source": None, "poses": [], "statistics": None, "tool_tip": None, "observability": empty}
    used_meas, _ = sessions.measurement_file(session_id)
    est = sessions.estimate(session_id, used_meas)
    per_pose, used, used_index = [], [], []
    for row in rows:
        measured, predicted = corners_of(robot, row, est.T_a, est.T_b)
        d = np.linalg.norm(measured - predicted, axis=1)
        per_pose.append(
            {"index": row["index"], "excluded": row["excluded"], "source": row["source"]} | residual_summary(d)
        )
        if not row["excluded"]:
            used.append(d)
            used_index.append(row["index"])
    stats = None
    if used:
        all_d = np.concatenate(used)
        stats = {
            "poses": len(used),
            "corners": int(all_d.size),
            "rms_mm": float(np.sqrt(np.mean(all_d**2))),
            "median_mm": float(np.median(all_d)),
            "p95_mm": float(np.percentile(all_d, 95)),
            "max_mm": float(all_d.max()),
            "worst_pose": used_index[int(np.argmax([np.mean(d**2) for d in used]))],
        }
    return {
        "source": est.source,
        "poses": per_pose,
        "statistics": stats,
        "tool_tip": tool_tip_error(robot, current, est.result),
        "observability": observability_at(robot, used_meas, est.T_a, est.T_b),
    }
