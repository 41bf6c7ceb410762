"""Compensation on the simulator: the triglide puts the tool on targets in its workspace, refuses
the others with a reason, and closes the loop on (simulated) camera measurements.

Set-up: the shipped robot, the seed's identified ``T_a``, ``T_b`` (Table 1) as the model; serial
configurations within the joint limits; targets made by the model itself from slider values in the
stroke (so they are reachable by construction), optionally moved by a few mm (staying reachable:
|dp/dP| ≤ 2 on this triglide, so 3 mm moves the sliders ≤ 6 mm, kept inside a stroke shrunk by 8 mm).

Tolerances: open loop, the model inverts itself — residual < 1e-6 mm (the IK is closed form, errors
are float rounding, ~1e-12). Closed loop: the issue's 0.05 mm, the loop's own default tolerance.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from calib_core.compensation import compensate, compensate_closed_loop, platform_target
from calib_core.errors import ReachError
from calib_core.formats import default_robot
from calib_core.se3 import exp_se3
from calib_core.simulate import TABLE1_IDENTIFIED_XI_A, TABLE1_IDENTIFIED_XI_B

ROBOT = default_robot()
T_A = exp_se3(TABLE1_IDENTIFIED_XI_A)
T_B = exp_se3(TABLE1_IDENTIFIED_XI_B)
LO, HI = ROBOT.parallel.stroke
SERIAL_POSES = [
    np.array([0.1, 0.5, -0.5, 0.2, 0.0]),
    np.array([-0.8, 1.2, -1.0, 0.6, 1.5]),
    np.array([1.5, 0.2, 0.4, -1.2, -2.0]),
    np.zeros(5),
]
ROBOT_WITH_TOOL = dataclasses.replace(ROBOT, tool_point=np.array([5.0, -10.0, 60.0]))  # a 60 mm tool


def reachable_targets(n: int, seed: int, *, robot=ROBOT, margin: float = 0.0):
    rng = np.random.default_rng(seed)
    for k in range(n):
        q = SERIAL_POSES[k % len(SERIAL_POSES)]
        p = rng.uniform(LO + margin, HI - margin, 3)
        yield q, p, robot.tool_in_camera(q, p, T_A, T_B)


def test_the_serial_poses_are_within_limits():
    for q in SERIAL_POSES:
        ROBOT.serial.check_limits(q)


@pytest.mark.parametrize("robot", [ROBOT, ROBOT_WITH_TOOL], ids=["platform_origin", "tool_60mm"])
def test_targets_in_the_workspace_are_reached_exactly(robot):
    for q, p, target in reachable_targets(40, seed=1, robot=robot):
        c = compensate(robot, T_A, T_B, q, target)
        assert c.reachable and c.reason == "", c
        assert c.residual_mm < 1e-6
        assert np.all(c.q_parallel >= LO - 1e-9) and np.all(c.q_parallel <= HI + 1e-9)
        # Independent check of the reported residual: put the tool there through the forward model.
        tool = robot.tool_in_camera(q, c.q_parallel, T_A, T_B)
        assert np.linalg.norm(tool - target) == pytest.approx(c.residual_mm, abs=1e-9)
        assert np.allclose(c.q_parallel, p, atol=1e-6)  # the assembly mode is unique on this stroke


def test_targets_moved_a_few_mm_inside_the_workspace_are_reached():
    rng = np.random.default_rng(2)
    for q, _, target in reachable_targets(40, seed=3, margin=8.0):
        moved = target + rng.uniform(-3.0, 3.0, 3)
        c = compensate(ROBOT, T_A, T_B, q, moved)
        assert c.reachable, c.reason
        assert c.residual_mm < 1e-6
        assert np.all((c.q_parallel >= LO) & (c.q_parallel <= HI))


def test_platform_target_is_the_forward_models_platform_position():
    for q, p, target in reachable_targets(10, seed=4):
        P = platform_target(ROBOT, T_A, T_B, q, target)
        assert np.allclose(P, ROBOT.parallel.platform_position(p), atol=1e-9)


@pytest.mark.parametrize(
    ("move", "words"),
    [
        ([0.0, 0.0, 500.0], ("reach",)),  # half a metre along the camera axis: no limb closes
        ([0.0, 0.0, -400.0], ("reach",)),
        ([0.0, 0.0, 60.0], ("stroke",)),  # within the limbs' reach but the sliders run out of stroke
        ([80.0, 0.0, 0.0], ("stroke",)),
        ([0.0, -80.0, 0.0], ("stroke",)),
    ],
)
def test_targets_outside_the_workspace_are_refused_with_a_reason(move, words):
    q = SERIAL_POSES[0]
    target = ROBOT.tool_in_camera(q, [30.0, 30.0, 30.0], T_A, T_B) + np.array(move)
    c = compensate(ROBOT, T_A, T_B, q, target)
    assert not c.reachable and c.q_parallel is None and np.isnan(c.residual_mm)
    assert any(w in c.reason for w in words), c.reason


def test_just_past_the_end_of_the_stroke_is_refused_and_just_inside_is_not():
    q = SERIAL_POSES[0]
    inside = ROBOT.tool_in_camera(q, [HI - 0.01, 30.0, 30.0], T_A, T_B)
    assert compensate(ROBOT, T_A, T_B, q, inside).reachable
    # Past the end: the platform position slider 0 would need at HI + 0.5 (found by extrapolating FK).
    P_in = ROBOT.parallel.platform_position([HI - 0.5, 30.0, 30.0])
    P_edge = ROBOT.parallel.platform_position([HI, 30.0, 30.0])
    P_out = P_edge + (P_edge - P_in)  # ≈ slider 0 at HI + 0.5
    T_pb = ROBOT.parallel_base_to_camera(q, T_A, T_B)
    outside = T_pb[:3, :3] @ P_out + T_pb[:3, 3]
    c = compensate(ROBOT, T_A, T_B, q, outside)
    assert not c.reachable and "q_parallel needed[0]" in c.reason and "stroke" in c.reason


def test_a_serial_pose_off_its_limits_is_an_error_not_a_silent_refusal():
    with pytest.raises(ReachError, match="limits"):
        compensate(ROBOT, T_A, T_B, [3.0, 0, 0, 0, 0], np.zeros(3))


# ============================================================================== closed loop


def true_T_b(seed: int) -> np.ndarray:
    """The real triglide mount: the model's T_b moved by 0.5 mm and rotated by 2 mrad, random axes."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=3)
    w = rng.normal(size=3)
    delta = np.concatenate([v / np.linalg.norm(v) * 0.5, w / np.linalg.norm(w) * 2e-3])
    return exp_se3(delta) @ T_B


@pytest.mark.parametrize("seed", range(5))
def test_closed_loop_converges_on_a_robot_that_differs_from_the_model(seed):
    Tb_true = true_T_b(seed)
    for q, _, target in reachable_targets(6, seed=10 + seed, margin=5.0):

        def measure(qp, q=q):
            return ROBOT.tool_in_camera(q, qp, T_A, Tb_true)  # the camera sees the real robot

        open_loop = compensate(ROBOT, T_A, T_B, q, target)
        open_error = np.linalg.norm(measure(open_loop.q_parallel) - target)
        assert open_error > 0.1  # the model error is real: open loop misses by more than the tolerance
        c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, measure, tolerance_mm=0.05)
        assert c.reachable, c.reason
        assert c.residual_mm <= 0.05 and c.iterations <= 4
        assert np.linalg.norm(measure(c.q_parallel) - target) == pytest.approx(c.residual_mm, abs=1e-9)
        assert np.all((c.q_parallel >= LO) & (c.q_parallel <= HI))


def test_closed_loop_on_a_perfect_model_stops_at_the_first_iteration():
    q, _, target = next(reachable_targets(1, seed=5))
    c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, lambda qp: ROBOT.tool_in_camera(q, qp, T_A, T_B))
    assert c.reachable and c.iterations == 1 and c.residual_mm < 1e-6


def test_a_constant_measurement_bias_is_taken_out():
    # A bias the loop *can* remove: integral action cancels any constant offset the camera sees.
    q, _, target = next(reachable_targets(1, seed=6, margin=10.0))
    bias = np.array([1.5, -2.0, 0.7])
    c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, lambda qp: ROBOT.tool_in_camera(q, qp, T_A, T_B) + bias)
    assert c.reachable and c.residual_mm <= 0.05
    # ... by moving the real tool to target − bias (what the camera reports is target).
    assert np.allclose(ROBOT.tool_in_camera(q, c.q_parallel, T_A, T_B), target - bias, atol=0.05)


def test_wildly_noisy_measurements_are_reported_as_not_reachable():
    q, _, target = next(reachable_targets(1, seed=7, margin=10.0))
    rng = np.random.default_rng(0)

    def noisy(qp):
        return ROBOT.tool_in_camera(q, qp, T_A, T_B) + rng.normal(0.0, 5.0, 3)  # σ = 5 mm

    c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, noisy, tolerance_mm=0.05)
    assert not c.reachable and "stopped shrinking" in c.reason
    assert c.residual_mm > 0.05 and np.isfinite(c.residual_mm)


def test_a_measurement_that_moves_the_wrong_way_is_reported():
    # A mirrored camera axis: each correction doubles the error along x.
    q, _, target = next(reachable_targets(1, seed=8, margin=10.0))

    def mirrored(qp):
        tool = ROBOT.tool_in_camera(q, qp, T_A, T_B)
        return np.array([2 * target[0] - tool[0] + 1.0, tool[1], tool[2]])

    c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, mirrored)
    assert not c.reachable and c.reason


def test_a_correction_that_leaves_the_workspace_is_refused_with_the_reason():
    # The target is at the very end of slider 0's stroke; the real robot sits 3 mm off, so the
    # correction asks for more stroke than there is.
    q = SERIAL_POSES[0]
    target = ROBOT.tool_in_camera(q, [HI, 30.0, 30.0], T_A, T_B)
    T_pb = ROBOT.parallel_base_to_camera(q, T_A, T_B)
    push = T_pb[:3, :3] @ (
        ROBOT.parallel.platform_position([HI - 1, 30, 30]) - ROBOT.parallel.platform_position([HI, 30, 30])
    )
    push = 3.0 * push / np.linalg.norm(push)  # the real tool lands 3 mm back along slider 0's motion

    def measure(qp):
        return ROBOT.tool_in_camera(q, qp, T_A, T_B) + push

    c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, measure)
    assert not c.reachable and "workspace" in c.reason and "stroke" in c.reason
    assert c.iterations == 2 and c.residual_mm == pytest.approx(3.0, abs=1e-6)
    assert c.q_parallel is not None  # the last reachable command is reported


def test_out_of_reach_from_the_start_is_refused_at_the_first_iteration():
    q = SERIAL_POSES[0]
    target = ROBOT.tool_in_camera(q, [30.0, 30.0, 30.0], T_A, T_B) + np.array([0.0, 0.0, 500.0])
    c = compensate_closed_loop(ROBOT, T_A, T_B, q, target, lambda qp: pytest.fail("must not move"))
    assert not c.reachable and c.iterations == 1 and "reach" in c.reason and c.q_parallel is None


def test_not_converged_within_the_iteration_budget_is_reported():
    Tb_true = true_T_b(0)
    q, _, target = next(reachable_targets(1, seed=9, margin=5.0))
    c = compensate_closed_loop(
        ROBOT,
        T_A,
        T_B,
        q,
        target,
        lambda qp: ROBOT.tool_in_camera(q, qp, T_A, Tb_true),
        tolerance_mm=1e-9,
        max_iterations=2,
    )
    assert not c.reachable and c.iterations == 2 and "after 2 iterations" in c.reason
    assert 1e-9 < c.residual_mm < 0.05
