"""The simulator's ground truth and its patient's plan (``/sim``, ``serve --sim`` only).

``GET /sim/truth`` lets an outside check judge the product against the truth: the simulated
robot's ``T_a``, ``T_b``, the simulated patient's ``T_camera_model`` and the true tool tip now
(the simulated robot's true platform pose and the tool offset, not the tracked estimate).
``GET /sim/patient`` gives the patient's plan as a CT plan would (model frame only: fiducials,
targets, touch-verification points and the bone mesh as a binary STL), never its pose.
"""

from __future__ import annotations

import threading

import numpy as np

from app.errors import NotFound
from app.runtime import Runtime

CHECK_POINTS = 4  # touch-verification points on the bone surface
CHECK_SEED = 11
NO_SIM = "the service runs without the simulator (serve --sim): there is no simulated truth or patient"
_plans: dict[int, tuple[object, dict, bytes]] = {}  # id(patient) -> (patient, plan, STL bytes)
_lock = threading.Lock()


def patient_of(runtime: Runtime):
    """The runtime's simulated patient, or :class:`NotFound` without the simulator."""
    patient = getattr(runtime.hardware, "patient", None)
    if patient is None:
        raise NotFound(NO_SIM)
    return patient


def truth(runtime: Runtime) -> dict:
    """``GET /sim/truth``: ``T_a``, ``T_b`` (4, 4), the patient's ``T_camera_model`` (4, 4) and
    the true tool tip in the camera frame (mm)."""
    robot = runtime.hardware.robot
    if not runtime.hardware.simulated or not hasattr(robot, "true_platform_pose"):
        raise NotFound(NO_SIM)
    T = robot.true_platform_pose()
    tip = T[:3, :3] @ np.asarray(runtime.supervisor.config.tool_offset_mm, float) + T[:3, 3]
    patient = runtime.hardware.patient
    return {
        "T_a": np.asarray(robot.T_a).tolist(),
        "T_b": np.asarray(robot.T_b).tolist(),
        "T_camera_model": None if patient is None else np.asarray(patient.T_camera_model).tolist(),
        "tool_tip_camera_mm": tip.tolist(),
    }


def _plan(patient) -> tuple[dict, bytes]:
    with _lock:
        hit = _plans.get(id(patient))
        if hit is not None and hit[0] is patient:
            return hit[1], hit[2]
    check = patient.surface_points_model(CHECK_POINTS, np.random.default_rng(CHECK_SEED))
    plan = {
        "mesh_stl_url": "/api/v1/sim/patient.stl",
        "fiducials_model": patient.fiducials_model.tolist(),
        "fiducial_names": [f"F{k + 1}" for k in range(len(patient.fiducials_model))],
        "targets": {name: np.asarray(p).tolist() for name, p in patient.targets_model.items()},
        "check_points_model": check.tolist(),
    }
    stl = patient.mesh.export(file_type="stl")  # binary STL (float32: the upload a user would make)
    with _lock:
        _plans[id(patient)] = (patient, plan, stl)
    return plan, stl


def patient_plan(runtime: Runtime) -> dict:
    """``GET /sim/patient``: the simulated patient's plan (model frame, mm)."""
    return _plan(patient_of(runtime))[0]


def patient_stl(runtime: Runtime) -> bytes:
    """``GET /sim/patient.stl``: the simulated patient's bone mesh as binary STL (model frame, mm)."""
    return _plan(patient_of(runtime))[1]
