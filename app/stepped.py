"""Stepped time for the simulator: robot, camera, tracking and supervisor advance together.

With ``Settings.clock = "stepped"`` (``--sim`` only; what the in-process tests run) the runtime
does not track in a process of its own against the wall clock. One thread advances a
:class:`SteppedClock` by a fixed tick (1 / ``tick_hz``), moves the simulated robot by that tick,
renders and tracks a camera frame whenever one is due (every 1 / ``TRACK_HZ`` of stepped time,
through the real front end), and ticks the supervisor. A pose is delivered, stamped with the time
of its capture, ``latency_s`` after it (:data:`app.hardware.CAMERA_LATENCY_S`, 30 ms: the frame
shows the robot as it was then). Time passes only as the steps are computed: on a busy machine the
simulation slows down instead of going stale, so a test of the supervisor's logic does not
depend on the machine's load. Real-time margins (pose age, latency, rates) are judged by the
benchmarks on the real-time path.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from app.hardware import CAMERA_LATENCY_S
from calib_core.robot import HybridRobot
from calib_core.vision.charuco import tracker_for
from calib_core.vision.tracking import TrackedPose


class SteppedClock:
    """A monotonic clock (s) that moves only when :meth:`advance` is called; it starts at
    ``time.monotonic()``, so its readings look like the real clock's."""

    def __init__(self, start: float | None = None):
        self._t = time.monotonic() if start is None else float(start)
        self._lock = threading.Lock()

    def __call__(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        """Move on by ``dt`` s; the new time."""
        with self._lock:
            self._t += dt
            return self._t


class InProcessTracking:
    """Tracking of the simulated camera's frames in the stepping thread: :meth:`frame` grabs a
    pair, tracks it with :class:`calib_core.vision.tracking.Tracker` and hands the pose (stamped
    with the frame's time) to ``on_pose``. ``alive`` False: the camera delivers nothing.
    ``predict()``: the platform pose the kinematics expect now (or None); it resolves a board
    whose half turn the colours cannot tell (contract §7). ``latency_s``: each frame is the one
    captured that long before the call (stamped with its capture time), as a real camera's
    pipeline delivers it; 30 Hz stays 30 Hz."""

    def __init__(
        self,
        camera,
        robot: HybridRobot,
        on_pose: Callable[[TrackedPose], None],
        *,
        predict: Callable[[], object] | None = None,
        latency_s: float = CAMERA_LATENCY_S,
    ):
        self.camera, self.on_pose, self.latency_s = camera, on_pose, float(latency_s)
        self.predict = predict  # T_camera_platform the kinematics expect now, or None: resolves half turns
        self.tracker = tracker_for(camera.camera, robot)  # the chessboard's Tracker, or ChArUco's
        self.frame_seconds: list[float] = []  # recent processing times (real s), for the status endpoint
        self.ended = False

    def stop(self) -> None:
        """Nothing runs by itself here: the stepping thread's end is the tracking's."""

    def frame(self) -> None:
        t0 = time.perf_counter()
        frame = self.camera.grab(age_s=self.latency_s)
        if frame is None:  # a dead camera: no pose, tracking goes stale
            return
        pose = self.tracker.process(frame, predicted=self.predict)  # evaluated only for an ambiguous board
        self.frame_seconds = [*self.frame_seconds[-99:], time.perf_counter() - t0]
        self.on_pose(pose)
