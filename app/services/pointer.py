"""The tracked pointer (stylus): its pivot calibration and digitising points with it, camera frame, mm.

The pointer carries a ChArUco board (:func:`calib_core.anatomy.pointer.default_pointer_tool`)
that the stereo camera's frames show; every measurement runs the real ChArUco front end on them
(:func:`calib_core.anatomy.pointer.measure_tip`). With ``--sim`` the frames are rendered by
:class:`app.pointer.SimulatedPointer`, which the simulation moves (:meth:`PointerService.sim_touch`)
and pivots in a divot for a calibration; without it they are the camera's own frames.

The pivot calibration lives in this service's memory (and the log): a restart needs a new one,
as a real pointer's should after being re-seated. A measurement renders and measures ~70 ms a
frame: the routes call these methods from the thread pool, one measurement at a time.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime

import numpy as np

from app.errors import CameraUnavailable, NotFound, PointerNotCalibrated, PointerNotVisible
from app.pointer import SimulatedPointer
from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.pointer import (
    MIN_PIVOT_POSES,
    PivotResult,
    PointerTool,
    default_pointer_tool,
    measure_pointer,
    measure_tip,
    pivot_calibration,
    tip_in_camera,
)
from calib_core.errors import InputError
from calib_core.vision.measure import MeasurementError

log = logging.getLogger("hybridcal")

MIN_TOUCH_DEPTH_MM = 200.0  # the simulated pointer's tip: at least this far in front of the camera
MAX_TOUCH_MM = 10_000.0  # and within this of it, per axis (the operating room)
PIVOT_FRAME_INTERVAL_S = 0.1  # a real pointer pivoting: frames this far apart (a still one: all at once)


class PointerService:
    """The pointer of one runtime: its tool, its calibration in force, its simulation (``--sim``)."""

    def __init__(self, runtime, *, tool: PointerTool | None = None, seed: int = 11):
        self.runtime = runtime
        self.camera = runtime.stereo
        self.tool = tool or default_pointer_tool()
        self.simulated: SimulatedPointer | None = (
            SimulatedPointer(self.camera, self.tool, seed=seed) if runtime.hardware.simulated else None
        )
        self.calibration: PivotResult | None = None
        self.calibrated_at: datetime | None = None
        self.calibrated_by: str | None = None
        self._measuring = threading.Lock()  # one measurement at a time (the renderer, the camera)

    # ------------------------------------------------------------------------- frames
    def _pairs(self, n: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``n`` stereo pairs of the still pointer."""
        for _ in range(n):
            if self.simulated is not None:
                yield self.simulated.pair()
                continue
            frame = self.runtime.hardware.camera.grab()
            if frame is None:
                raise CameraUnavailable("the stereo camera delivers no frames")
            yield frame.left, frame.right

    def _pivot_pairs(self, k: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``k`` pairs of the pointer pivoting in a divot: in simulation about its tip where it is
        now (the pointer is back where it was afterwards); a real one is pivoted by hand while
        frames are taken :data:`PIVOT_FRAME_INTERVAL_S` apart."""
        sim = self.simulated
        if sim is None:
            for i, pair in enumerate(self._pairs(k)):
                if i:
                    time.sleep(PIVOT_FRAME_INTERVAL_S)
                yield pair
            return
        for T in sim.pivot_poses(sim.tip_camera_mm, k):
            yield sim.render(T)

    # ------------------------------------------------------------------------ actions
    def status(self) -> dict:
        """``GET /pointer``: whether one frame shows the board now, its measured pose, and the tip
        there if calibrated."""
        tracked, reason, tip, T = False, "", None, None
        with self._measuring:
            try:
                left, right = next(self._pairs(1))
                pose = measure_pointer(self.camera, left, right, self.tool.spec)
                tracked, T = True, pose.T_camera_pointer.tolist()
                if self.calibration is not None:
                    tip = tip_in_camera(pose.T_camera_pointer, self.calibration.tip_offset_mm).point.tolist()
            except (MeasurementError, CameraUnavailable) as exc:
                reason = str(exc)
        cal = self.calibration
        return {
            "tracked": tracked,
            "calibrated": cal is not None,
            "tip_offset_mm": None if cal is None else cal.tip_offset_mm.tolist(),
            "pivot_rms_mm": None if cal is None else cal.rms_mm,
            "tip_camera_mm": tip,
            "T_camera_pointer": T,
            "reason": reason,
            "simulated": self.simulated is not None,
            "tool": self.tool.to_json(),
        }

    def pivot(self, poses: int = 16, *, actor: str) -> dict:
        """``POST /pointer/pivot``: measure ``poses`` pairs of the pivoting pointer and calibrate its tip.

        Pairs without a measurable board are left out; fewer than :data:`MIN_PIVOT_POSES` measured
        is :class:`PointerNotVisible`; the core's guards (too little rotation) are a 422. The new
        calibration replaces the old one only when it succeeds."""
        with self._measuring:
            measured, last = [], ""
            for left, right in self._pivot_pairs(poses):
                try:
                    measured.append(measure_pointer(self.camera, left, right, self.tool.spec).T_camera_pointer)
                except MeasurementError as exc:
                    last = str(exc)
            if len(measured) < MIN_PIVOT_POSES:
                raise PointerNotVisible(
                    f"the pointer's board was measured in {len(measured)} of {poses} pivot poses, at least "
                    f"{MIN_PIVOT_POSES} are needed (last: {last})"
                )
            result = pivot_calibration(np.asarray(measured))
            self.calibration, self.calibrated_at, self.calibrated_by = result, datetime.now(UTC), actor
        log.info(
            "pointer pivot calibration by %s: tip offset %s mm, RMS %.3f mm over %d poses (%.1f° spread)",
            actor,
            np.round(result.tip_offset_mm, 3).tolist(),
            result.rms_mm,
            result.n_poses,
            result.spread_deg,
        )
        return self.calibration_json()

    def calibration_json(self) -> dict:
        """The calibration in force as ``POST /pointer/pivot`` answers it; :class:`PointerNotCalibrated` if none."""
        cal = self._calibration()
        return {
            **cal.to_json(),
            "tip_offset_sigma_mm": np.sqrt(np.diag(cal.tip_offset_covariance)).tolist(),
            "calibrated_at": self.calibrated_at.isoformat(),
            "operator": self.calibrated_by,
        }

    def _calibration(self) -> PivotResult:
        if self.calibration is None:
            raise PointerNotCalibrated("the pointer is not calibrated: run a pivot calibration (POST /pointer/pivot)")
        return self.calibration

    def digitise(self, frames: int = 8, *, actor: str = "") -> dict:
        """``POST /pointer/digitise``: the tip in the camera frame from ``frames`` pairs of the still
        pointer, with its covariance (the front end's, propagated; the pivot's included)."""
        cal = self._calibration()
        with self._measuring:
            try:
                d = measure_tip(
                    self.camera, self._pairs(frames), self.tool.spec, cal.tip_offset_mm, cal.tip_offset_covariance
                )
            except MeasurementError as exc:
                raise PointerNotVisible(f"the pointer's board is not seen: {exc}") from None
        log.info("pointer digitised by %s: %s mm (%d frames)", actor, np.round(d.point, 3).tolist(), d.n_frames)
        return {
            "point_camera_mm": d.point.tolist(),
            "covariance_mm2": d.covariance.tolist(),
            "n_frames": d.n_frames,
            "tool_rms_mm": d.tool_rms_mm,
            # The tip offset's error is shared by every point of this pivot calibration: for a
            # registration, the camera's part per point and the shared part once (common_error).
            "measurement_covariance_mm2": d.measurement_covariance.tolist(),
            "R_camera_pointer": d.R_camera_pointer.tolist(),
            "tip_offset_covariance_mm2": np.asarray(cal.tip_offset_covariance, float).tolist(),
            "pivot_calibrated_at": None if self.calibrated_at is None else self.calibrated_at.isoformat(),
        }

    def sim_touch(self, *, camera_mm=None, model_mm=None) -> dict:
        """``POST /sim/pointer``: put the simulated pointer's tip on a point of the camera frame or of
        the simulated patient (model frame, through its true ``T_camera_model``), the board facing
        the camera. :class:`NotFound` without ``--sim`` or without a simulated patient."""
        sim = self.simulated
        if sim is None:
            raise NotFound("there is no simulated pointer: the service runs without --sim")
        if (camera_mm is None) == (model_mm is None):
            raise InputError("give exactly one of touch_model_mm and touch_camera_mm")
        if model_mm is not None:
            patient = getattr(self.runtime.hardware, "patient", None)
            if patient is None:
                raise NotFound("no simulated patient")
            camera_mm = transform_points(patient.T_camera_model, np.asarray(model_mm, float)[None])[0]
        point = np.asarray(camera_mm, dtype=float)
        if not (point.shape == (3,) and np.all(np.isfinite(point)) and np.all(np.abs(point) <= MAX_TOUCH_MM)):
            raise InputError(f"the touched point must be 3 finite numbers within {MAX_TOUCH_MM:g} mm of the camera")
        if point[2] < MIN_TOUCH_DEPTH_MM:
            raise InputError(
                f"the touched point is {point[2]:.0f} mm in front of the camera (camera frame z): the simulated "
                f"pointer reaches {MIN_TOUCH_DEPTH_MM:g} mm or more"
            )
        with self._measuring:
            T = sim.touch(point)
        return {"tip_camera_mm": sim.tip_camera_mm.tolist(), "T_camera_pointer": T.tolist(), "in_view": sim.in_view(T)}
