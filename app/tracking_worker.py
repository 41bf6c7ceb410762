"""Live tracking in its own process: grab → track → (pose, capture time) to the service.

Tracking is CPU-bound Python (OpenCV, numpy) at 25 Hz; in the service's process it would share
the GIL with request handlers and solves, and a pose could go stale because a handler was busy.
Here it runs alone. On the simulator the worker renders the board from the joint values the
service publishes in shared memory (the true ``T_a``, ``T_b`` are the simulator's); capture times
are ``time.monotonic()``, which is one clock for every process on the machine (CLOCK_MONOTONIC).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from calib_core.vision.tracking import TrackedPose


@dataclass(frozen=True)
class WorkerSpec:
    robot_description: dict
    T_a: list  # the simulator's truth
    T_b: list
    n_serial: int
    rate_hz: float


SAFETY_NICE = -5  # the tracking process and the service's safety threads: ahead of request work


def prioritise_this_thread() -> bool:
    """Run the calling thread at ``SAFETY_NICE`` (Linux: nice values are per thread).

    For the threads the supervisor's watchdogs depend on (the tracking worker, the receipt of its
    poses, the tick loop): on a busy machine, planning a pose or solving a calibration in a web
    handler must not delay them past the 100 ms stale-pose limit. Needs CAP_SYS_NICE (root);
    without it the thread stays as it is and False is returned."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), SAFETY_NICE)
        return True
    except (OSError, AttributeError):
        return False


def _worker(spec: WorkerSpec, joints, alive, conn, stop) -> None:  # pragma: no cover - runs in the child
    import cv2

    prioritise_this_thread()  # the worker's one thread
    cv2.setNumThreads(1)  # one core's worth of work: OpenCV's thread pool would only fight the service
    from calib_core.formats import parse_robot
    from calib_core.vision.camera import default_stereo_camera
    from calib_core.vision.render import LiveRenderer
    from calib_core.vision.tracking import Tracker
    from calib_core.workspace import IN_IMAGES, visible

    robot = parse_robot(spec.robot_description)
    T_a, T_b = np.asarray(spec.T_a), np.asarray(spec.T_b)
    camera = default_stereo_camera()
    square = float(np.linalg.norm(robot.pattern[1] - robot.pattern[0]))
    renderer = LiveRenderer(camera, robot.pattern_rows, robot.pattern_cols, square, seed=11)
    tracker = Tracker(camera, robot.pattern, robot.pattern_rows, robot.pattern_cols)
    view = IN_IMAGES.seen_by(camera)
    w, h = camera.image_size
    blank = np.full((h, w), 40, np.uint8)
    period = 1.0 / spec.rate_hz
    from calib_core.vision.tracking import StereoFrame

    while not stop.is_set():
        t0 = time.monotonic()
        if alive.value:
            q = np.frombuffer(joints.get_obj(), dtype=np.float64).copy()
            qs, qp = q[: spec.n_serial], q[spec.n_serial :]
            T = robot.forward(qs, qp, T_a, T_b)
            t = time.monotonic()
            if visible(robot, T[None], view)[0]:
                left, right = renderer.render_pair(T)
            else:
                left, right = blank, blank
            tp = tracker.process(StereoFrame(left, right, t))
            conn.send(
                (tp.timestamp, tp.valid, None if tp.T_camera_platform is None else tp.T_camera_platform.tolist(),
                 tp.status, tp.reason, tp.method, time.monotonic() - t0)
            )  # fmt: skip
        stop.wait(max(period - (time.monotonic() - t0), 0.0))
    conn.close()


class TrackingProcess:
    """The parent's side: start the worker, publish joints, receive poses (``on_pose`` callback)."""

    def __init__(self, spec: WorkerSpec, on_pose):
        ctx = mp.get_context("spawn")  # no fork of a process with threads and open files
        self._joints = ctx.Array("d", spec.n_serial + 3)
        self._alive = ctx.Value("b", 1)
        self._stop = ctx.Event()
        parent, child = ctx.Pipe(duplex=False)
        self._conn = parent
        self._proc = ctx.Process(
            target=_worker,
            args=(spec, self._joints, self._alive, child, self._stop),
            name="hybridcal-tracking",
            daemon=True,
        )
        self.on_pose = on_pose
        self.frame_seconds: list[float] = []  # recent processing times, for the status endpoint
        self._thread = threading.Thread(target=self._receive, name="hybridcal-tracking-rx", daemon=True)

    def start(self, q_serial, q_parallel) -> None:
        self.publish_joints(q_serial, q_parallel)
        self._proc.start()
        self._thread.start()

    def publish_joints(self, q_serial, q_parallel) -> None:
        with self._joints.get_lock():
            self._joints[:] = [*map(float, q_serial), *map(float, q_parallel)]

    @property
    def alive(self) -> bool:
        return bool(self._alive.value)

    @alive.setter
    def alive(self, value: bool) -> None:
        self._alive.value = 1 if value else 0

    def _receive(self) -> None:
        prioritise_this_thread()
        while True:
            try:
                ts, valid, T, status, reason, method, seconds = self._conn.recv()  # blocks without the GIL
            except (EOFError, OSError):
                return
            self.frame_seconds = [*self.frame_seconds[-99:], seconds]
            pose = TrackedPose(ts, valid, None if T is None else np.asarray(T), None, status, reason, method)
            self.on_pose(pose)

    def stop(self) -> None:
        self._stop.set()
        if self._proc.pid is None:  # never started
            return
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()
        self._thread.join(timeout=2)
