"""The tool servo: the triglide puts the tool where the camera says it should be (seed §2).

The serial arm positions roughly and stands; the triglide translates the tool. The model (the
nominal kinematics with the calibration in force) predicts the tool from the joints; the camera
measures it. Their difference, the **bias** ``b = measured − model(joints at capture)`` (camera
frame, mm), is what the serial arm's kinematic errors, backlash and the calibration's residual
add at this configuration: it changes slowly while the arm stands, so it is estimated with a
first-order filter over the frames and taken out of every command — the seed's compensation of
the serial arm's error, closed on the camera. Open loop, the bias stays 0.

Frames and times: camera frame, mm; the runtime's clock (s). A measurement is judged against the
joints the encoders read at its capture time (the camera's latency is not the servo's lag).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.history import History
from calib_core.compensation import platform_target
from calib_core.errors import ReachError
from calib_core.robot import HybridRobot
from calib_core.se3 import Array

HISTORY_S = 2.0  # joint readings kept to find those of a frame's capture (latency ≪ this)


@dataclass(frozen=True)
class ServoConfig:
    gain_per_frame: float = 0.2  # the bias filter's step per frame (time constant ~5 frames: 0.17 s at 30 Hz)
    max_correction_mm: float = 0.3  # per frame: a bad frame cannot throw the tool
    stroke_margin_mm: float = 0.5  # the sliders stop this short of their ends


class ToolServo:
    """Bias estimate and slider commands for one placement of the serial arm."""

    def __init__(
        self, robot: HybridRobot, T_a: Array, T_b: Array, *, closed_loop: bool, config: ServoConfig | None = None
    ):
        self.robot, self.T_a, self.T_b = robot, np.asarray(T_a, float), np.asarray(T_b, float)
        self.closed_loop = closed_loop
        self.config = config or ServoConfig()
        self.bias = np.zeros(3)
        self.initialised = not closed_loop  # open loop: nothing to learn
        self.frames = 0
        self._joints = History(max_age_s=HISTORY_S)  # the encoders by time
        self._last_capture = -np.inf

    # -------------------------------------------------------------------- observations
    @property
    def last_capture(self) -> float:
        """The capture time of the last frame taken in (−inf: none)."""
        return self._last_capture

    def ignore_frames_before(self, t: float) -> None:
        """Frames captured at or before ``t`` are not this placement's (the arm was moving)."""
        self._last_capture = max(self._last_capture, float(t))

    def observe_joints(self, t: float, q_serial: Array, q_parallel: Array) -> None:
        """The encoders at ``t`` (call every tick, in time order)."""
        self._joints.append(t, q_serial, q_parallel)

    def joints_at(self, t: float) -> tuple[Array, Array] | None:
        """The readings at ``t``, linear between the ticks around it (a frame's capture time
        falls between ticks: the reading before it would be up to a tick old, 0.04 mm at 2 mm/s);
        the newest after the last tick; None before the first kept."""
        return self._joints.at(t, before_first="none")

    def model_tool(self, q_serial: Array, q_parallel: Array) -> Array:
        """The tool (3,) the model puts at these joints, camera frame, mm."""
        return self.robot.tool_in_camera(q_serial, q_parallel, self.T_a, self.T_b)

    def observe_tool(self, measured_mm: Array, captured_at: float) -> Array | None:
        """A camera measurement of the tool (3,) captured at ``captured_at``: updates the bias and
        returns the model's tool for the joints of that moment (None: an old or unplaceable frame)."""
        if captured_at <= self._last_capture:
            return None
        joints = self.joints_at(captured_at)
        if joints is None:
            return None
        self._last_capture = captured_at
        predicted = self.model_tool(*joints)
        if self.closed_loop:
            innovation = np.asarray(measured_mm, float) - predicted - self.bias
            if not self.initialised:  # the first frame of a placement: the bias as measured
                self.bias = self.bias + innovation
                self.initialised = True
            else:
                step = self.config.gain_per_frame * innovation
                n = float(np.linalg.norm(step))
                if n > self.config.max_correction_mm:
                    step *= self.config.max_correction_mm / n
                self.bias = self.bias + step
        self.frames += 1
        return predicted

    def estimated_tool(self, q_serial: Array, q_parallel: Array) -> Array:
        """Where the tool really is by the model and the bias (3,), camera frame, mm."""
        return self.model_tool(q_serial, q_parallel) + self.bias

    # ------------------------------------------------------------------------ command
    def sliders_for(self, q_serial: Array, tool_mm: Array) -> Array:
        """Slider values (3,) mm that put the true tool at ``tool_mm`` (camera frame) with the
        serial arm at ``q_serial``: the model aimed at ``tool − bias``. :class:`ReachError`
        when they fall within ``stroke_margin_mm`` of the stroke's ends."""
        aim = np.asarray(tool_mm, float) - self.bias
        P = platform_target(self.robot, self.T_a, self.T_b, q_serial, aim)
        p = self.robot.parallel.inverse_kinematics(P)
        lo, hi = self.robot.parallel.stroke
        m = self.config.stroke_margin_mm
        if np.any(p < lo + m) or np.any(p > hi - m):
            raise ReachError(
                f"the triglide's stroke is exhausted: sliders {np.round(p, 2).tolist()} mm "
                f"(stroke {lo:g}–{hi:g} mm less {m:g} mm at each end)"
            )
        return p

    def camera_rotation_of_parallel_base(self, q_serial: Array) -> Array:
        """``R_camera_parallelbase`` (3, 3) at ``q_serial`` (for the stroke's rate bounds)."""
        return self.robot.parallel_base_to_camera(q_serial, self.T_a, self.T_b)[:3, :3]
