"""Tasks in ``active`` (contract §10): a tool-tip path, its placement, its state and its record.

A task is planned once (:func:`plan_path`): the path into the camera frame, checked against the
forbidden regions, resampled and covered by placements of the serial arm
(:func:`calib_core.inverse_kinematics.place_triglide`) with the calibration in force. The
:class:`~app.motion.controller.MotionController` then runs it tick by tick; this module holds
what a task *is* — its state machine, progress along the path and the tracking error — so that
the controller's loop reads as the procedure.

States: ``planned`` → ``running`` ⇄ ``paused`` → ``done`` | ``aborted``. While running, the
phase says what the robot does: ``placing`` (the serial arm moves to the segment's
configuration), ``approaching`` (the triglide brings the tool onto the segment's first point,
closed loop) and ``following`` (the tool moves along the path at the task's speed).
"""

from __future__ import annotations

import hashlib
from collections import deque
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np

from app.supervisor.regions import Region
from calib_core.errors import InputError
from calib_core.inverse_kinematics import TriglidePlan, place_triglide
from calib_core.robot import HybridRobot
from calib_core.se3 import Array

MAX_POINTS = 5000
MAX_SPEED_MM_S = 20.0
TRACE_SAMPLES = 20_000  # ~11 min of frames at 30 Hz: a task's whole record, bounded
STATES = ("planned", "running", "paused", "done", "aborted")


def validate_path(points) -> Array:
    """The path as (N, 3) float, or :class:`InputError` saying what is wrong with it."""
    P = np.asarray(points, dtype=float) if not isinstance(points, np.ndarray) else points.astype(float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"points must be a list of [x, y, z] (mm), got an array of shape {list(P.shape)}")
    if not 2 <= len(P) <= MAX_POINTS:
        raise InputError(f"a task's path needs 2 to {MAX_POINTS} points, got {len(P)}")
    if not np.all(np.isfinite(P)):
        i = int(np.flatnonzero(~np.all(np.isfinite(P), axis=1))[0])
        raise InputError(f"path point {i} is not finite: {P[i].tolist()}")
    if float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=1))) < 1e-3:
        raise InputError("the path has no length: its points coincide")
    return P


def default_approach(robot: HybridRobot, T_a: Array, q_serial: Array, centre_camera: Array) -> Array:
    """The tool axis (3,) camera frame a task gets when it names none: the arm's present pitch
    (the axis' angle to the base's vertical), turned to the path's azimuth about the base axis.

    A 5-axis arm can hold a tool axis only in the vertical plane through its base axis and the
    tool (see :mod:`calib_core.inverse_kinematics`): the present axis turned about the base's z
    is always such an axis, so the default is reachable wherever the arm reaches the path."""
    F = robot.serial.forward_kinematics(q_serial)  # base ← flange
    axis = F[:3, 2]
    flange = F[:3, 3]
    T_base_camera_R, t = T_a[:3, :3].T, T_a[:3, 3]
    c = T_base_camera_R @ (np.asarray(centre_camera, float) - t)
    phi_now, phi_path = np.arctan2(flange[1], flange[0]), np.arctan2(c[1], c[0])
    turn = phi_path - phi_now
    Rz = np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    return T_a[:3, :3] @ (Rz @ axis)


def check_clear_of_regions(path: Array, regions: list[Region], margin_mm: float) -> None:
    """:class:`InputError` naming the first path point within ``margin_mm`` of a region (the
    supervisor leaves ``active`` there: a task through it could never be run)."""
    for region in regions:
        for i, p in enumerate(path):
            d = region.distance(p)
            if d < margin_mm:
                where = "inside" if d < 0 else f"{d:.1f} mm from"
                raise InputError(
                    f"path point {i} {np.round(p, 1).tolist()} mm (camera frame) lies {where} the forbidden "
                    f"region {region.name!r}, within its {margin_mm:g} mm margin: the robot cannot run it"
                )


def plan_path(
    robot: HybridRobot,
    path_camera: Array,
    *,
    approach_camera: Array | None,
    T_a: Array,
    T_b: Array,
    q_serial: Array,
    regions: list[Region],
    margin_mm: float,
    stroke_margin_mm: float = 2.0,
) -> tuple[TriglidePlan, Array]:
    """The placement of a path (camera frame, mm) with the calibration ``T_a``, ``T_b``: the
    plan and the tool axis used. Raises :class:`InputError` (a point within a region's margin,
    a bad approach) or the IK's :class:`~calib_core.errors.ReachError` (out of reach, off the
    arm's plane, joint limits)."""
    check_clear_of_regions(path_camera, regions, margin_mm)
    centre = 0.5 * (path_camera.min(axis=0) + path_camera.max(axis=0))
    if approach_camera is None:
        approach = default_approach(robot, T_a, q_serial, centre)
    else:
        approach = np.asarray(approach_camera, float)
        if approach.shape != (3,) or not np.all(np.isfinite(approach)) or np.linalg.norm(approach) < 1e-9:
            raise InputError("approach must be a non-zero direction [x, y, z]")
        approach = approach / np.linalg.norm(approach)
    plan = place_triglide(
        robot,
        path_camera,
        approach,
        T_a=T_a,
        T_b=T_b,
        q_current=q_serial,
        stroke_margin_mm=stroke_margin_mm,
    )
    check_clear_of_regions(plan.path_camera, regions, margin_mm)  # the resampled points too
    return plan, approach


@dataclass
class TrackingRecord:
    """The tool measured by the camera against the path point it should have been at when the
    frame was captured (camera frame, mm), over the ``following`` phase."""

    t: deque = field(default_factory=lambda: deque(maxlen=TRACE_SAMPLES))
    measured: deque = field(default_factory=lambda: deque(maxlen=TRACE_SAMPLES))
    target: deque = field(default_factory=lambda: deque(maxlen=TRACE_SAMPLES))
    error: deque = field(default_factory=lambda: deque(maxlen=TRACE_SAMPLES))
    _sum_sq: float = 0.0
    _max: float = 0.0
    _n: int = 0

    def add(self, t: float, measured: Array, target: Array) -> float:
        e = float(np.linalg.norm(np.asarray(measured) - np.asarray(target)))
        self.t.append(float(t))
        self.measured.append([float(v) for v in measured])
        self.target.append([float(v) for v in target])
        self.error.append(e)
        self._sum_sq += e * e
        self._max = max(self._max, e)
        self._n += 1
        return e

    def summary(self) -> dict:
        """``{"rms", "max", "samples"}`` over every sample (not only those kept)."""
        if not self._n:
            return {"rms": None, "max": None, "samples": 0}
        return {"rms": float(np.sqrt(self._sum_sq / self._n)), "max": self._max, "samples": self._n}

    def to_json(self) -> dict:
        return {
            "t": list(self.t),
            "measured_mm": list(self.measured),
            "target_mm": list(self.target),
            "error_mm": list(self.error),
        }


@dataclass
class Task:
    """One task: its input, its plan (camera frame), its state and its record."""

    id: int
    name: str
    frame: str
    points: Array  # (N, 3) as given, in ``frame``
    speed_mm_s: float
    closed_loop: bool
    plan: TriglidePlan
    approach_camera: Array
    calibration_id: str
    registration_id: str | None  # the registration a model-frame task was placed with
    created_by: str
    origin: str = "rest"  # who proposed it: "rest" (POST /tasks) or "igtl" (3D Slicer over OpenIGTLink)
    created_at: datetime = field(default_factory=lambda: datetime.now(UTC))
    state: str = "planned"
    phase: str | None = None
    reason: str = ""
    segment: int = 0
    s_mm: float = 0.0  # progress: arc length along the path reached by the reference
    record: TrackingRecord = field(default_factory=TrackingRecord)
    last_error_mm: float | None = None
    last_tool_mm: Array | None = None
    power_enabled: bool = True

    def __post_init__(self):
        steps = np.linalg.norm(np.diff(self.plan.path_camera, axis=0), axis=1)
        self.arc = np.concatenate([[0.0], np.cumsum(steps)])  # (N,) mm along the resampled path

    @property
    def path_camera(self) -> Array:
        return self.plan.path_camera

    @property
    def length_mm(self) -> float:
        return float(self.arc[-1])

    @property
    def progress(self) -> float:
        return 1.0 if self.state == "done" else float(np.clip(self.s_mm / max(self.length_mm, 1e-12), 0.0, 1.0))

    def point_at(self, s_mm: float) -> Array:
        """The path point (3,) at arc length ``s_mm`` (clamped to the path)."""
        s = float(np.clip(s_mm, 0.0, self.length_mm))
        i = int(np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.arc) - 2))
        f = (s - self.arc[i]) / max(self.arc[i + 1] - self.arc[i], 1e-12)
        return self.path_camera[i] + f * (self.path_camera[i + 1] - self.path_camera[i])

    def segment_end_mm(self) -> float:
        return float(self.arc[self.plan.segments[self.segment].last])

    def digest(self) -> str:
        """sha256 of the path as planned (camera frame) and the speed: what the audit names."""
        h = hashlib.sha256(np.ascontiguousarray(self.path_camera, dtype="<f8").tobytes())
        h.update(f"{self.speed_mm_s:.6g}|{int(self.closed_loop)}".encode())
        return h.hexdigest()

    def audit_summary(self) -> str:
        return (
            f"task {self.id} ({self.frame} frame, {self.length_mm:.1f} mm at {self.speed_mm_s:g} mm/s, "
            f"{len(self.plan.segments)} segment(s), {'closed' if self.closed_loop else 'open'} loop, "
            f"sha256 {self.digest()[:16]})"
        )

    def to_json(self, *, path: bool = True) -> dict:
        out = {
            "id": self.id,
            "name": self.name,
            "state": self.state,
            "phase": self.phase,
            "progress": self.progress,
            "tracking_error_mm": self.record.summary(),
            "reason": self.reason,
            "frame": self.frame,
            "speed_mm_s": self.speed_mm_s,
            "closed_loop": self.closed_loop,
            "length_mm": self.length_mm,
            "segments": len(self.plan.segments),
            "segment": self.segment,
            "approach_camera": [float(v) for v in self.approach_camera],
            "calibration_id": self.calibration_id,
            "registration_id": self.registration_id,
            "power_enabled": self.power_enabled,
            "created_by": self.created_by,
            "origin": self.origin,
            "created_at": self.created_at.isoformat(),
        }
        if path:
            out["path_camera"] = self.path_camera.tolist()
        return out
