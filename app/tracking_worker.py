"""Live tracking in its own process: grab → track → (pose, capture time) to the service.

Tracking is CPU-bound Python (OpenCV, numpy) at 25 Hz; in the service's process it would share
the GIL with request handlers and solves, and a pose could go stale because a handler was busy.
Here it runs alone. On the simulator the worker renders the board from the joint values the
service publishes in shared memory (the true ``T_a``, ``T_b`` and arm are the simulator's, the
arm's backlash applied to the encoders it receives); capture times
are ``time.monotonic()``, which is one clock for every process on the machine (CLOCK_MONOTONIC).

No lock, event or semaphore is shared between the two processes: a process killed while it held
one (a signal to the whole process group ends the worker first) leaves the other blocked for
ever. What they share instead cannot block either side:

- the joints: a shared array written under a sequence lock (the reader retries a torn read);
- the poses: a pipe from the worker (the parent reads it to EOF: the worker ended);
- the stop: a pipe from the parent, closed to stop the worker; the worker also ends when its
  parent is gone (that pipe at EOF, a send failing, the parent pid changing).

Shutdown belongs to the parent: the worker ignores SIGINT (a terminal's Ctrl-C reaches the whole
group); SIGTERM ends it, and the parent tolerates the worker ending at any moment.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import resource_tracker

import numpy as np

from calib_core.vision.tracking import TrackedPose

log = logging.getLogger("hybridcal")


@dataclass(frozen=True)
class WorkerSpec:
    robot_description: dict
    T_a: list  # the simulator's truth
    T_b: list
    n_serial: int
    rate_hz: float
    occluders: tuple = ()  # simulated hands over a ChArUco board (polygons, board mm), as the service's camera
    arm_errors: float = 0.0  # the simulated arm's errors and backlash (Settings.sim_arm_errors), as the service's robot
    camera_source: str | None = None  # a real camera (open_source spec); None: the simulator renders
    stereo: str | None = None  # the real camera's stereo calibration file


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


# --------------------------------------------------------------------------- the joints
def _write_joints(buf, values: np.ndarray) -> None:
    """Seqlock write (one writer at a time): ``buf[0]`` is odd while ``buf[1:]`` changes."""
    view = np.frombuffer(buf, dtype=np.float64)
    seq = view[0]
    view[0] = seq + 1.0
    view[1:] = values
    view[0] = seq + 2.0


CALIBRATION_SLOTS = 1 + 16 + 16  # [in force?, T_a (4 × 4), T_b (4 × 4)] after the joints


def _pack(q_serial, q_parallel, calibration: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
    """The shared vector's payload: joints, then the calibration in force (or a zero flag)."""
    cal = np.zeros(CALIBRATION_SLOTS)
    if calibration is not None:
        cal[0] = 1.0
        cal[1:17], cal[17:] = np.asarray(calibration[0], float).ravel(), np.asarray(calibration[1], float).ravel()
    return np.concatenate([np.asarray(q_serial, float).ravel(), np.asarray(q_parallel, float).ravel(), cal])


def _unpack(values: np.ndarray, n_serial: int) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
    """Inverse of :func:`_pack`: ``(q_serial, q_parallel, (T_a, T_b) or None)``."""
    q_serial, q_parallel = values[:n_serial], values[n_serial : n_serial + 3]
    cal = values[n_serial + 3 :]
    calibration = (cal[1:17].reshape(4, 4), cal[17:].reshape(4, 4)) if cal[0] == 1.0 else None
    return q_serial, q_parallel, calibration


def _read_joints(buf, tries: int = 100) -> np.ndarray | None:
    """Seqlock read: a copy of ``buf[1:]`` that no write overlapped, None if every try was torn.

    Never blocks: the writer holds nothing the reader waits for. (Plain stores and loads: on x86
    they keep their order; elsewhere a torn read that slipped through would mix two joint vectors
    one tick apart, for one simulated frame.)"""
    view = np.frombuffer(buf, dtype=np.float64)
    for _ in range(tries):
        before = view[0]
        if int(before) % 2 == 0:
            q = view[1:].copy()
            if view[0] == before:
                return q
        time.sleep(0)  # let the writer finish
    return None


# --------------------------------------------------------------------------- the worker
def _worker(spec: WorkerSpec, parent: int, joints, alive, poses, control) -> None:  # pragma: no cover - child
    """The worker's loop: read the joints, render, track, send; until stopped or orphaned."""
    # SIGINT was blocked when this process was spawned (the mask is inherited): ignore it for
    # good, then unblock; a pending one is dropped. SIGTERM keeps its default: it ends us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    import cv2

    prioritise_this_thread()  # the worker's one thread
    cv2.setNumThreads(1)  # one core's worth of work: OpenCV's thread pool would only fight the service
    from app.hardware import SimulatedImages, joint_backlash
    from calib_core.formats import parse_robot
    from calib_core.simulate import true_robot
    from calib_core.vision.camera import default_stereo_camera
    from calib_core.vision.charuco import tracker_for
    from calib_core.vision.tracking import StereoFrame

    robot = parse_robot(spec.robot_description)
    source = images = None
    if spec.camera_source is not None:  # a real camera: its frames, stamped at capture (CLOCK_MONOTONIC)
        from calib_core.vision.camera import StereoCamera
        from calib_core.vision.tracking import open_source

        camera = StereoCamera.load(spec.stereo)
        source = open_source(spec.camera_source)
    else:
        camera = default_stereo_camera()
        # The built arm (the simulator's truth, as app.hardware.SimulatedRobot's): rendered at the joints'
        # outputs, the published encoders less the backlash; the prediction below uses the nominal model.
        images = SimulatedImages(
            true_robot(robot, spec.arm_errors), np.asarray(spec.T_a), np.asarray(spec.T_b), camera, seed=11,
            occluders=spec.occluders,
        )  # fmt: skip
    backlash = None
    tracker = tracker_for(camera, robot)  # the chessboard's Tracker, or ChArUco's
    period = 1.0 / spec.rate_hz
    values = _read_joints(joints)  # published before the spawn
    if values is None:
        values = np.zeros(len(joints) - 1)

    while os.getppid() == parent:  # reparented: the service is gone
        t0 = time.monotonic()
        if alive.value:
            fresh = _read_joints(joints)
            values = values if fresh is None else fresh  # torn on every try (cannot last): the last joints
            q_s, q_p, calibration = _unpack(values, spec.n_serial)
            if source is not None:
                frame = source.read()
            else:
                if backlash is None:  # the play starts centred at the first joints seen
                    backlash = joint_backlash(q_s, q_p, spec.arm_errors)
                t = time.monotonic()
                frame = StereoFrame(*images.pair(backlash[0].update(q_s), backlash[1].update(q_p)), t)

            def predicted(q_s=q_s, q_p=q_p, calibration=calibration):
                # What the kinematics expect with the calibration in force: it resolves a board whose
                # half turn the colours cannot tell (evaluated only then, by the tracker).
                return None if calibration is None else robot.forward(q_s, q_p, *calibration)

            tp = None if frame is None else tracker.process(frame, predicted=predicted)
            try:
                if tp is not None:  # no frame (a camera that gives none, a folder replayed to its end): no pose
                    poses.send(
                        (tp.timestamp, tp.valid,
                         None if tp.T_camera_platform is None else tp.T_camera_platform.tolist(),
                         tp.status, tp.reason, tp.method, time.monotonic() - t0)
                    )  # fmt: skip
            except OSError:  # the service closed its end or is gone
                return
        # Sleep out the period; any message on the control pipe, or its EOF, is the stop.
        if control.poll(max(period - (time.monotonic() - t0), 0.0)):
            return


class TrackingProcess:
    """The parent's side: start the worker, publish joints, receive poses (``on_pose`` callback).

    ``stop`` is bounded (the worker is killed if it does not end by itself) and safe at any moment:
    before ``start``, twice, or after the worker died. ``ended`` says the worker is gone."""

    STOP_TIMEOUT_S = 0.5  # for the worker to end by itself (it polls every frame, 33 ms) before it is killed
    REAP_TIMEOUT_S = 0.2  # after SIGKILL: reaped in milliseconds (more only if the kernel is stuck)

    def __init__(self, spec: WorkerSpec, on_pose: Callable[[TrackedPose], None]):
        ctx = mp.get_context("spawn")  # no fork of a process with threads and open files
        # Raw shared memory, no lock: [sequence, q_serial..., q_parallel..., calibration...]
        # (see _write_joints, _pack).
        self._joints = ctx.RawArray(ctypes.c_double, 1 + spec.n_serial + 3 + CALIBRATION_SLOTS)
        self._alive = ctx.RawValue(ctypes.c_bool, True)
        self._write_lock = threading.Lock()  # this process's writers (start, the tick); never shared
        self._poses, self._poses_child = ctx.Pipe(duplex=False)  # worker -> service
        self._control_child, self._control = ctx.Pipe(duplex=False)  # service -> worker
        self._proc = ctx.Process(
            target=_worker,
            args=(spec, os.getpid(), self._joints, self._alive, self._poses_child, self._control_child),
            name="hybridcal-tracking",
            daemon=True,
        )
        self.on_pose = on_pose
        self.frame_seconds: list[float] = []  # recent processing times, for the status endpoint
        self.ended = False  # the worker's pose pipe reached EOF: it exited, was killed or never started
        self._stopping = False
        self._lifecycle = threading.Lock()  # start and stop from different threads: one at a time
        self._thread = threading.Thread(target=self._receive, name="hybridcal-tracking-rx", daemon=True)

    def start(self, q_serial, q_parallel) -> None:
        """Spawn the worker (returns at once; its first pose comes ~2 s later, on ``on_pose``)."""
        self.publish_joints(q_serial, q_parallel)
        with self._lifecycle:
            if self._stopping:
                return
            # The worker must never see a SIGINT: block it in this thread while spawning (the
            # child inherits the mask and ignores SIGINT before unblocking it). The process's
            # other threads still take a SIGINT meant for the service. The resource tracker is
            # launched first: launching it unblocks SIGINT in the calling thread.
            resource_tracker.ensure_running()
            mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
            try:
                self._proc.start()
            except OSError as exc:  # the child died before it read its start-up data (a signal to the group)
                log.warning("the tracking process did not start: %s", exc)
                self.ended = True
                return
            finally:
                signal.pthread_sigmask(signal.SIG_SETMASK, mask)
                # Only the worker may hold the ends it uses: our copies would hide its EOF from us.
                self._poses_child.close()
                self._control_child.close()
            self._thread.start()

    def publish_joints(self, q_serial, q_parallel, calibration: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """The robot's joints now and the calibration in force ``(T_a, T_b)`` (None without one),
        with which the worker predicts the board's pose to resolve an ambiguous half turn."""
        values = _pack(q_serial, q_parallel, calibration)
        with self._write_lock:
            _write_joints(self._joints, values)

    @property
    def alive(self) -> bool:
        return bool(self._alive.value)

    @alive.setter
    def alive(self, value: bool) -> None:
        self._alive.value = bool(value)

    def _receive(self) -> None:
        prioritise_this_thread()
        try:
            while True:
                try:
                    ts, valid, T, status, reason, method, seconds = self._poses.recv()  # blocks without the GIL
                except (EOFError, OSError):
                    return
                self.frame_seconds = [*self.frame_seconds[-99:], seconds]
                pose = TrackedPose(ts, valid, None if T is None else np.asarray(T), None, status, reason, method)
                self.on_pose(pose)
        finally:
            self.ended = True
            if not self._stopping:
                self._proc.join(0.5)  # reaped: its exit code says how it ended
                code = self._proc.exitcode
                how = f"killed by {signal.Signals(-code).name}" if code and code < 0 else f"exit code {code}"
                log.warning("the tracking process ended (%s): tracking stays stale", how)

    def stop(self) -> None:
        """Stop the worker: close its control pipe, give it ``STOP_TIMEOUT_S`` to end, else kill it;
        reap it, then end the receiver (its pipe is at EOF once the worker is gone). ~1 s at worst."""
        with self._lifecycle:
            self._stopping = True
            self._control.close()  # the worker's poll() sees EOF: it returns; also fine if it is dead
            if self._proc.pid is None:  # never started
                self._poses.close()
                return
            # Before its first frame the worker is still importing and cannot hear the stop: no
            # wait. Killing it is always safe: it holds nothing this process could wait on.
            self._proc.join(self.STOP_TIMEOUT_S if self.frame_seconds else 0.0)
            if self._proc.exitcode is None:
                self._proc.kill()
                self._proc.join(self.REAP_TIMEOUT_S)
            self._thread.join(timeout=self.REAP_TIMEOUT_S)  # its pipe is at EOF now
            if not self._thread.is_alive():  # closing an fd another thread reads from would race
                self._poses.close()
