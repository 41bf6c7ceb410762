"""The tracking worker's process and its IPC (``app/tracking_worker.py``): no side's death can
block the other, the worker ignores SIGINT from the moment it is spawned, and ``stop`` is
bounded whatever state the worker is in."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from app.hardware import SimulatedRobot
from app.tracking_worker import TrackingProcess, WorkerSpec, _pack, _read_joints, _unpack, _write_joints
from calib_core.formats import default_robot, default_robot_description
from calib_core.simulate import SimulationConfig

FIRST_FRAME_S = 90.0  # the worker imports and builds its renderer: ~2 s idle, far more on a loaded machine
# stop() is bounded by its own timeouts (0.9 s); what a test can judge on a shared machine is that
# it returns at all, not how fast: a hang is forever, a loaded machine a few seconds.
STOP_RETURNS_S = 15.0


def _tracking(poses: list) -> TrackingProcess:
    truth, robot = SimulationConfig(), default_robot()
    spec = WorkerSpec(default_robot_description(), truth.T_a.tolist(), truth.T_b.tolist(), robot.serial.dof, 30.0)
    return TrackingProcess(spec, poses.append)


def _joints():
    """Joints at which the simulated camera sees the board (the simulated robot's home)."""
    truth = SimulationConfig()
    return SimulatedRobot(default_robot(), truth.T_a, truth.T_b).joints()


def _start(tp: TrackingProcess) -> None:
    tp.start(*_joints())


def _wait(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_the_seqlock_reads_what_was_written():
    import ctypes
    import multiprocessing as mp

    buf = mp.get_context("spawn").RawArray(ctypes.c_double, 1 + 9)
    for k in range(3):
        _write_joints(buf, [float(k + i) for i in range(9)])
        assert list(_read_joints(buf)) == [float(k + i) for i in range(9)]
    buf[0] = 7.0  # a write in progress (odd): the reader gives up rather than wait
    assert _read_joints(buf, tries=3) is None


def test_the_worker_receives_the_calibration_in_force_with_the_joints():
    """What the tick publishes reaches the worker's side of the shared vector: the joints, and the
    calibration in force (with which it predicts the board's pose to resolve an ambiguous half
    turn), or none."""
    truth = SimulationConfig()
    tp = _tracking([])
    q, p = _joints()
    for calibration in (None, (truth.T_a, truth.T_b), None):
        tp.publish_joints(q, p, calibration)
        q_s, q_p, cal = _unpack(_read_joints(tp._joints), len(q))
        np.testing.assert_array_equal(q_s, q)
        np.testing.assert_array_equal(q_p, p)
        if calibration is None:
            assert cal is None
        else:
            np.testing.assert_array_equal(cal[0], truth.T_a)
            np.testing.assert_array_equal(cal[1], truth.T_b)
    tp.stop()
    # The flag, not the values, says "none": a zero calibration is not a calibration.
    assert _unpack(_pack(q, p, None), len(q))[2] is None


def test_a_sigint_at_spawn_does_not_reach_the_worker():
    """Ctrl-C reaches the whole group, the worker included, maybe while it is still starting:
    it must go on (the service decides when it stops), and then stop when asked."""
    poses: list = []
    tp = _tracking(poses)
    starter = threading.Thread(target=_start, args=(tp,))  # as the service does: off the main thread
    starter.start()
    starter.join()
    try:
        pid = tp._proc.pid
        for _ in range(20):  # throughout its start-up
            os.kill(pid, signal.SIGINT)
            time.sleep(0.01)
        assert _wait(lambda: poses, FIRST_FRAME_S), "no frame from the worker"
        os.kill(pid, signal.SIGINT)
        n = len(poses)
        assert _wait(lambda: len(poses) > n + 3, 10.0) and not tp.ended
    finally:
        # What is judged is that it ends by itself when asked (exit 0), not within the service's
        # 0.5 s grace: on a loaded machine the worker may not run in that time and would be killed.
        tp.STOP_TIMEOUT_S = STOP_RETURNS_S
        t0 = time.monotonic()
        tp.stop()
        assert time.monotonic() - t0 < STOP_RETURNS_S + 1.0
    assert tp.ended and tp._proc.exitcode == 0  # it ended by itself, when asked


@pytest.mark.parametrize("when", ["starting", "running"])
def test_the_worker_killed_at_any_moment_blocks_nothing(when):
    poses: list = []
    tp = _tracking(poses)
    _start(tp)
    if when == "running":
        assert _wait(lambda: poses, FIRST_FRAME_S), "no frame from the worker"
    os.kill(tp._proc.pid, signal.SIGKILL)
    assert _wait(lambda: tp.ended, 10.0), "the receiver did not see the worker go"
    tp.publish_joints(*_joints())  # the shared joints take no lock the dead worker could hold
    tp.alive = False
    t0 = time.monotonic()
    tp.stop()
    tp.stop()  # twice: still fine
    assert time.monotonic() - t0 < STOP_RETURNS_S
    assert tp._proc.exitcode == -signal.SIGKILL


def test_stop_before_start_and_a_worker_deaf_while_it_imports():
    tp = _tracking([])
    tp.stop()  # never started
    tp = _tracking([])
    _start(tp)
    t0 = time.monotonic()
    tp.stop()  # at once: still importing, it cannot hear the stop; it is killed, not waited for
    assert time.monotonic() - t0 < STOP_RETURNS_S and tp._proc.exitcode is not None
