"""The next capture pose: the reachable pose with the board in view that most improves the
identification (D-optimal), and a straight joint path to it that keeps the board in view."""

from __future__ import annotations

import numpy as np

from app.errors import Conflict
from calib_core.identification.design import next_best_pose, pose_information
from calib_core.numbers import finite_or_none
from calib_core.vision.camera import StereoCamera
from calib_core.workspace import TRACKABLE_VIEW, path_in_view, sample_poses

from .sessions import SessionService

CANDIDATES = 400  # poses drawn per plan: ~1 s of the D-optimal search on this machine


def next_pose(
    sessions: SessionService,
    session_id: str,
    *,
    stereo: StereoCamera,
    current: tuple[np.ndarray, np.ndarray] | None = None,
    tracked: np.ndarray | None = None,
    candidates: int = CANDIDATES,
    seed: int | None = None,
) -> dict:
    """The reachable, visible pose that most improves the identification (D-optimal).

    Candidates are drawn inside the joint limits and stroke with the whole board in both images
    of ``stereo`` (at the current estimate of ``T_a``, ``T_b``: :data:`TRACKABLE_VIEW`). With
    ``current`` joints, only candidates whose straight joint-space path from there keeps the
    board in view are kept: the robot moves along that path, and tracking must not go stale on
    the way. ``tracked`` (the platform pose the camera sees now, at ``current``, (4, 4)) corrects
    ``T_a`` so that the prediction passes through it: before a first solve the nominal values may
    be ~100 mm off. ``seed``: the candidates' random stream (default: the number of poses).
    """
    robot = sessions.require_kinematics(session_id, "planning a pose")
    meas, _ = sessions.measurement_file(session_id)
    est = sessions.estimate(session_id, meas)
    T_a, T_b = est.T_a, est.T_b
    if current is not None and tracked is not None:
        predicted = robot.forward(current[0], current[1], T_a, T_b)
        T_a = np.asarray(tracked) @ np.linalg.inv(predicted) @ T_a  # T_a' F(q) = tracked
    view = TRACKABLE_VIEW.seen_by(stereo)
    rng = np.random.default_rng(seed if seed is not None else len(meas["poses"]))
    cq, cp = sample_poses(robot, candidates, view=view, T_a=T_a, T_b=T_b, rng=rng)
    if current is not None:
        keep = path_in_view(robot, current, cq, cp, view=view, T_a=T_a, T_b=T_b)
        if not keep.any():
            raise Conflict("no candidate pose can be reached with the board kept in view from here")
        cq, cp = cq[keep], cp[keep]
    have_q = np.array([p["q_serial"] for p in meas["poses"]]).reshape(-1, robot.serial.dof)
    have_p = np.array([p["q_parallel"] for p in meas["poses"]]).reshape(-1, 3)
    info_now = pose_information(robot, have_q, have_p, T_a, T_b).sum(0) if len(have_q) else np.zeros((12, 12))
    best = next_best_pose(info_now, pose_information(robot, cq, cp, T_a, T_b))
    return {
        "q_serial": cq[best.index].tolist(),
        "q_parallel": cp[best.index].tolist(),
        "information_gain": best.gain,
        "condition_number": finite_or_none(best.condition_before),
        "condition_number_after": finite_or_none(best.condition_after),
        "poses": len(have_q),
        "candidates": len(cq),
    }
