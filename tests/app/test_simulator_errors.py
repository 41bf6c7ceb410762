"""The simulator as a built robot (issue 12): a true arm off the nominal one, backlash between
motor and output, a camera whose poses arrive 30 ms after their capture, and the tracking process
rendering the same true arm (``calib_core.simulate.perturbed_arm``, ``app.hardware``)."""

from __future__ import annotations

import itertools
import time
from dataclasses import replace

import numpy as np
import pytest

from app.hardware import CAMERA_LATENCY_S, SERIAL_BACKLASH_DEG, SimulatedCamera, SimulatedRobot
from app.stepped import InProcessTracking, SteppedClock
from app.tracking_worker import TrackingProcess, WorkerSpec
from calib_core import se3
from calib_core.formats import default_robot, default_robot_description
from calib_core.serial import SerialArm
from calib_core.simulate import SimulationConfig, perturbed_arm, true_robot

ROBOT = default_robot()
TRUTH = SimulationConfig()


def _configurations(n: int, seed: int = 0) -> np.ndarray:
    lim = ROBOT.serial.limits
    return np.random.default_rng(seed).uniform(lim[:, 0], lim[:, 1], size=(n, ROBOT.serial.dof))


def _tool_errors(true: SerialArm, q: np.ndarray) -> np.ndarray:
    """|true − nominal| triglide mid-stroke tool point in the camera per configuration (P,), mm."""
    p = np.full((len(q), 3), np.mean(ROBOT.parallel.stroke))
    a = replace(ROBOT, serial=true).tool_in_camera(q, p, TRUTH.T_a, TRUTH.T_b)
    return np.linalg.norm(a - ROBOT.tool_in_camera(q, p, TRUTH.T_a, TRUTH.T_b), axis=-1)


def test_the_perturbed_arm_differs_by_the_magnitudes_asked_for():
    arm, q = ROBOT.serial, _configurations(50)
    # Each error alone, exactly its magnitude: zero offsets are a shift of q by ±0.5° per joint...
    only_offsets = perturbed_arm(arm, np.random.default_rng(1), link_mm=0, axis_tilt_deg=0)
    F, step = only_offsets.forward_kinematics(q), np.deg2rad(0.5)
    matches = [
        signs
        for signs in itertools.product((-1, 1), repeat=arm.dof)
        if np.allclose(F, arm.forward_kinematics(q + step * np.array(signs)), atol=1e-9)
    ]
    assert len(matches) == 1, matches
    # ... tilts turn every axis by 0.2° ...
    only_tilts = perturbed_arm(arm, np.random.default_rng(1), joint_offset_deg=0, link_mm=0)
    for j_true, j in zip(only_tilts.joints, arm.joints, strict=True):
        assert np.rad2deg(np.arccos(np.clip(j_true.axis @ j.axis, -1, 1))) == pytest.approx(0.2, abs=1e-9)
    # ... and link errors move every axis line by 1 mm (measured from the nominal point, across the axis).
    only_links = perturbed_arm(arm, np.random.default_rng(1), joint_offset_deg=0, axis_tilt_deg=0)
    for j_true, j in zip(only_links.joints, arm.joints, strict=True):
        d = j.point - j_true.point
        assert np.linalg.norm(d - (d @ j_true.axis) * j_true.axis) == pytest.approx(1.0, abs=1e-9)
    assert np.linalg.norm(only_links.home[:3, 3] - arm.home[:3, 3]) == pytest.approx(1.0)
    # Together, at the tool: several mm open loop (issue 12), a tenth of it at scale 0.1, none at 0.
    full = _tool_errors(perturbed_arm(arm, np.random.default_rng(12)), q)
    assert 2.0 < full.mean() < 8.0 and full.max() < 15.0, (full.mean(), full.max())
    tenth = _tool_errors(perturbed_arm(arm, np.random.default_rng(12), scale=0.1), q)
    assert tenth.mean() == pytest.approx(0.1 * full.mean(), rel=0.05)
    assert true_robot(ROBOT, 0.0) is ROBOT
    assert np.allclose(
        perturbed_arm(arm, np.random.default_rng(12), scale=0).forward_kinematics(q), arm.forward_kinematics(q)
    )


def _run(sim: SimulatedRobot, clock: SteppedClock, q: np.ndarray, p: np.ndarray, dt: float = 0.02) -> None:
    sim.command(q, p)
    for _ in range(10_000):
        if not sim.moving:
            return
        clock.advance(dt)
        sim.step(dt)
    raise AssertionError("the simulated robot did not arrive")


def test_backlash_the_output_lags_by_the_play_on_a_reversal_and_the_encoders_do_not_show_it():
    clock = SteppedClock(0.0)
    sim = SimulatedRobot(ROBOT, TRUTH.T_a, TRUTH.T_b, arm_errors=1.0, clock=clock)
    play = np.deg2rad(SERIAL_BACKLASH_DEG)
    q0, p0 = sim.joints()
    k = 1  # the shoulder
    forward = q0.copy()
    forward[k] += 0.05
    _run(sim, clock, forward, p0)
    q_enc, _ = sim.joints()
    q_out, _ = sim.outputs()
    np.testing.assert_array_equal(q_enc, forward)  # the encoders read the motor
    assert q_out[k] == pytest.approx(forward[k] - play / 2)  # the output trails by half the play
    # Reverse by less than the play: the motor moves, the output (and the platform) does not.
    T_before = sim.true_platform_pose()
    back = forward.copy()
    back[k] -= 0.8 * play
    _run(sim, clock, back, p0)
    np.testing.assert_array_equal(sim.joints()[0], back)
    assert sim.outputs()[0][k] == pytest.approx(q_out[k])
    np.testing.assert_allclose(sim.true_platform_pose(), T_before, atol=1e-12)
    # Reverse further: once the play is taken up the output follows, now the play behind the forward run.
    back[k] = q0[k]
    _run(sim, clock, back, p0)
    assert sim.outputs()[0][k] == pytest.approx(q0[k] + play / 2)
    assert (forward[k] - play / 2) - sim.outputs()[0][k] == pytest.approx(forward[k] - q0[k] - play)


def test_in_stepped_time_a_pose_arrives_latency_s_after_its_capture():
    clock = SteppedClock(100.0)
    sim = SimulatedRobot(ROBOT, TRUTH.T_a, TRUTH.T_b, arm_errors=1.0, clock=clock)
    camera = SimulatedCamera(sim, clock=clock)
    poses: list = []
    tracking = InProcessTracking(camera, ROBOT, poses.append)
    assert tracking.latency_s == CAMERA_LATENCY_S == 0.03
    q0, p0 = sim.joints()
    target = q0.copy()
    target[0] += 0.2  # the base turns at 1.2 rad/s: 36 mrad in the latency, ~10 mm at the board
    sim.command(target, p0)
    truth_at: dict[float, np.ndarray] = {}
    for i in range(1, 9):  # 8 ticks of 20 ms; a frame (30 Hz) when one is due
        clock.advance(0.02)
        sim.step(0.02)
        truth_at[round(clock(), 6)] = sim.true_platform_pose()
        if i in (4, 7):
            n = len(poses)
            tracking.frame()
            assert len(poses) == n + 1
            pose = poses[-1]
            assert pose.valid, pose.reason
            assert pose.timestamp == pytest.approx(clock() - 0.03)  # stamped with its capture time
            captured = truth_at[round(clock() - 0.04, 6)], truth_at[round(clock() - 0.02, 6)]  # the ticks around it
            expected = (captured[0][:3, 3] + captured[1][:3, 3]) / 2  # halfway: the robot moves steadily
            now = sim.true_platform_pose()[:3, 3]
            got = pose.T_camera_platform[:3, 3]
            assert np.linalg.norm(got - expected) < 1.0  # the robot as it was at the capture ...
            assert np.linalg.norm(now - expected) > 5.0  # ... which is far from where it is now


def test_the_tracking_process_renders_the_same_true_arm():
    """The real-time path: the worker's frames show the built arm (several mm off the nominal one
    at these joints), the same one the service's SimulatedRobot moves."""
    sim = SimulatedRobot(ROBOT, TRUTH.T_a, TRUTH.T_b, arm_errors=1.0)
    q, p = sim.joints()
    true_T, nominal_T = sim.true_platform_pose(), ROBOT.forward(q, p, TRUTH.T_a, TRUTH.T_b)
    assert np.linalg.norm(true_T[:3, 3] - nominal_T[:3, 3]) > 2.0
    spec = WorkerSpec(
        default_robot_description(), TRUTH.T_a.tolist(), TRUTH.T_b.tolist(), ROBOT.serial.dof, 30.0, arm_errors=1.0
    )
    poses: list = []
    tp = TrackingProcess(spec, poses.append)
    tp.start(q, p)
    try:
        deadline = time.monotonic() + 90.0  # the worker's start-up: ~2 s idle, far more on a loaded machine
        while not any(x.valid for x in poses) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        tp.stop()
    pose = next(x for x in poses if x.valid)
    assert np.linalg.norm(pose.T_camera_platform[:3, 3] - true_T[:3, 3]) < 1.0
    assert se3.rotation_angle(pose.T_camera_platform[:3, :3].T @ true_T[:3, :3]) < 5e-3


def test_the_knob_from_the_command_line_and_its_default():
    import argparse

    from app.cli import _settings, add_service_commands
    from app.settings import Settings
    from calib_core.errors import InputError

    ap = argparse.ArgumentParser()
    add_service_commands(ap.add_subparsers())
    assert _settings(ap.parse_args(["serve", "--sim", "--sim-arm-errors", "0.5"])).sim_arm_errors == 0.5
    assert _settings(ap.parse_args(["serve", "--sim"])).sim_arm_errors == Settings().sim_arm_errors == 0.1
    with pytest.raises(InputError, match="sim_arm_errors"):
        _settings(ap.parse_args(["serve", "--sim", "--sim-arm-errors", "-1"]))
