"""Inverse kinematics of the 5-axis arm and the triglide's placement over a path.

Targets are made by forward kinematics from joint values within the limits (so a solution exists
by construction, and the drawn q itself is one of the branches); the check is forward kinematics
of what the IK returns, on the nominal arm and on one with identification-sized errors (axes
tilted ~0.6°, joint points ~1 mm off, a flange offset): the closed form alone misses those by mm,
so passing there means the POE refinement works. Tolerances: the IK's own (1e-3 mm, 2e-3 rad;
it reaches ~1e-9 in practice), joint values within 1e-6 rad of the drawn ones (the branch is
isolated away from singularities: the draw keeps 0.15 rad from the elbow's stretch).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib_core import se3
from calib_core.errors import ApproachError, InputError, JointLimitError, OutOfReachError, ReachError
from calib_core.formats import default_robot
from calib_core.inverse_kinematics import ik_branches, place_triglide, resample_path, solve_ik
from calib_core.simulate import TABLE1_IDENTIFIED_XI_A, TABLE1_IDENTIFIED_XI_B, perturbed_arm

ROBOT = default_robot()
ARM = ROBOT.serial
T_A = se3.exp_se3(TABLE1_IDENTIFIED_XI_A)
T_B = se3.exp_se3(TABLE1_IDENTIFIED_XI_B)


# An identified-like arm: axes tilted 0.6°, joint points and the flange 1 mm off (the closed-form
# seeds then miss by mm and the POE refinement does the rest).
IDENTIFIED = perturbed_arm(ARM, np.random.default_rng(7), joint_offset_deg=0.0, link_mm=1.0, axis_tilt_deg=0.6)
ARMS = {"nominal": ARM, "identified": IDENTIFIED}
LIM = ARM.limits


@st.composite
def joint_values(draw):
    u = draw(st.lists(st.floats(0.05, 0.95), min_size=5, max_size=5))
    q = LIM[:, 0] + np.array(u) * (LIM[:, 1] - LIM[:, 0])
    # Keep away from the stretched elbow (q3 = 0, a singularity where the two branches meet).
    if abs(q[2]) < 0.15:
        q[2] = 0.15 if q[2] >= 0 else -0.15
    return q


@pytest.mark.parametrize("name", list(ARMS))
@settings(max_examples=15, deadline=None)
@given(q=joint_values())
def test_ik_recovers_the_pose_forward_kinematics_made(name, q):
    arm = ARMS[name]
    T = arm.forward_kinematics(q)
    target, approach = T[:3, 3], T[:3, 2]
    branches = ik_branches(arm, target, approach, q_current=q)
    # The drawn configuration is a branch, and the nearest to itself.
    assert np.max(np.abs(branches[0].q - q)) < 1e-6
    for b in branches:
        arm.check_limits(b.q)
        Tb = arm.forward_kinematics(b.q)
        assert np.linalg.norm(Tb[:3, 3] - target) < 1e-3
        assert np.arccos(np.clip(Tb[:3, 2] @ approach, -1, 1)) < 2e-3
        assert b.q[4] == pytest.approx(q[4])  # the roll is held


def test_the_branch_nearest_the_current_configuration_wins():
    q = np.array([0.4, 0.9, -1.1, -0.6, 0.2])
    T = ARM.forward_kinematics(q)
    branches = ik_branches(ARM, T[:3, 3], T[:3, 2], q_current=q)
    assert len(branches) >= 2  # elbow up and down both fit the limits here
    nudge = np.array([0.01, 0.01, 0.01, 0.01, 0.0])  # the roll stays (it is held, not chosen)
    for b in branches:
        assert solve_ik(ARM, T[:3, 3], T[:3, 2], q_current=b.q + nudge).q == pytest.approx(b.q, abs=1e-6)


def test_a_point_off_the_flange_and_a_given_roll():
    # The triglide's mid-stroke tool point is what the placement puts on a target.
    point = T_B[:3, :3] @ ROBOT.parallel.platform_position(np.full(3, 30.0)) + T_B[:3, 3]
    # The point is ~2 mm off the roll axis (T_b's offset), so the roll matters: the one asked is held.
    q = np.array([-0.7, 0.5, -0.9, -0.4, 1.0])
    T = ARM.forward_kinematics(q)
    target = T[:3, :3] @ point + T[:3, 3]
    sol = solve_ik(ARM, target, T[:3, 2], q_current=np.zeros(5), point_in_flange=point, roll=1.0)
    Ts = ARM.forward_kinematics(sol.q)
    assert np.linalg.norm(Ts[:3, :3] @ point + Ts[:3, 3] - target) < 1e-3
    assert sol.q[4] == 1.0


def test_unreachable_targets_say_why():
    q0 = np.zeros(5)
    with pytest.raises(OutOfReachError, match="out of the arm's reach"):
        solve_ik(ARM, [2000.0, 0.0, 0.0], [0.0, 0.0, -1.0], q_current=q0)
    # Reachable position, tool axis across the arm's plane: refused with the nearest achievable one.
    T = ARM.forward_kinematics(np.array([0.3, 0.6, -0.8, -0.5, 0.0]))
    tilted = se3.exp_so3(0.2 * T[:3, 0]) @ T[:3, 2]  # turned about the flange x: out of the plane
    with pytest.raises(ApproachError, match=r"nearest achievable approach .* \(\d+\.\d+° off\)"):
        solve_ik(ARM, T[:3, 3], tilted, q_current=q0)
    # Straight above the shoulder, pointing down: the elbow would have to fold past its limit.
    with pytest.raises(JointLimitError, match=r"joint '.*' at .* outside its limits"):
        solve_ik(ARM, [0.0, 0.0, 200.0], [0.0, 0.0, -1.0], q_current=q0)
    with pytest.raises(JointLimitError, match="roll"):
        solve_ik(ARM, T[:3, 3], T[:3, 2], q_current=q0, roll=4.0)


def test_a_small_approach_error_is_within_tolerance_or_refused_not_approximated():
    T = ARM.forward_kinematics(np.array([0.3, 0.6, -0.8, -0.5, 0.0]))
    tilted = se3.exp_so3(1e-3 * T[:3, 0]) @ T[:3, 2]
    assert solve_ik(ARM, T[:3, 3], tilted, q_current=np.zeros(5)).approach_error_rad == pytest.approx(1e-3, rel=1e-2)
    with pytest.raises(ApproachError):
        solve_ik(ARM, T[:3, 3], tilted, q_current=np.zeros(5), approach_tol_rad=5e-4)


# ---------------------------------------------------------------------------- placement
Q0 = np.array([0.2, 0.6, -0.6, -0.5, 0.3])
CENTRE = ROBOT.tool_in_camera(Q0, np.full(3, 30.0), T_A, T_B)
APPROACH = (T_A @ ARM.forward_kinematics(Q0))[:3, 2]
# A 5-axis arm with a fixed tool axis places the triglide in one vertical plane (the approach's,
# through the base axis): paths along it can be split; across it, only the stroke reaches.
_a = T_A[:3, :3].T @ APPROACH
_h = np.array([_a[0], _a[1], 0.0]) / np.hypot(_a[0], _a[1])
DIRECTION = T_A[:3, :3] @ ((_h + [0.0, 0.0, 0.5]) / np.linalg.norm(_h + [0.0, 0.0, 0.5]))
ACROSS = T_A[:3, :3] @ np.cross([0.0, 0.0, 1.0], _h)


def _check_plan(plan, margin=2.0):
    lo, hi = ROBOT.parallel.stroke
    for k, seg in enumerate(plan.segments):
        ARM.check_limits(seg.q_serial)
        assert seg.q_parallel.min() >= lo + margin - 1e-9 and seg.q_parallel.max() <= hi - margin + 1e-9
        tool = ROBOT.tool_in_camera(seg.q_serial, seg.q_parallel, T_A, T_B)
        assert np.max(np.linalg.norm(tool - plan.path_camera[seg.first : seg.last + 1], axis=1)) < 1e-6
        Tf = T_A @ ARM.forward_kinematics(seg.q_serial)
        assert np.arccos(np.clip(Tf[:3, 2] @ APPROACH, -1, 1)) < 2e-3  # the tool axis is the task's
        if k:
            assert seg.first == plan.segments[k - 1].last  # contiguous: re-placed at the shared point
    assert plan.segments[0].first == 0 and plan.segments[-1].last == len(plan.path_camera) - 1


def test_a_short_path_is_covered_from_one_placement():
    path = np.array([CENTRE - 15 * DIRECTION, CENTRE + 15 * DIRECTION])
    plan = place_triglide(ROBOT, path, APPROACH, T_a=T_A, T_b=T_B, q_current=Q0)
    assert not plan.split
    _check_plan(plan)
    assert np.max(np.linalg.norm(np.diff(plan.path_camera, axis=0), axis=1)) <= 1.0 + 1e-9


def test_a_path_longer_than_the_stroke_is_split_into_covered_segments():
    path = np.array([CENTRE - 60 * DIRECTION, CENTRE + 5 * ACROSS, CENTRE + 60 * DIRECTION])
    plan = place_triglide(ROBOT, path, APPROACH, T_a=T_A, T_b=T_B, q_current=Q0, max_spacing_mm=10.0)
    assert plan.split
    _check_plan(plan)
    # No segment could have been one point longer from its placement's own stroke (greedy: maximal
    # within the bisection's resolution), so a 120 mm path on a ~60 mm stroke needs 2-4 segments.
    assert 2 <= len(plan.segments) <= 4


def test_a_path_leaving_the_arms_plane_by_more_than_the_stroke_is_refused_with_the_offset():
    path = np.array([CENTRE, CENTRE + 80 * ACROSS])  # 8 points 10 mm apart
    with pytest.raises(ReachError, match=r"path point \d+ .* lies \d+\.\d mm off .* one vertical plane"):
        place_triglide(ROBOT, path, APPROACH, T_a=T_A, T_b=T_B, q_current=Q0, max_spacing_mm=10.0)


def test_a_path_out_of_the_arms_reach_is_refused():
    far = np.array([CENTRE + [2000.0, 0.0, 0.0], CENTRE + [2010.0, 0.0, 0.0]])
    with pytest.raises(OutOfReachError):
        place_triglide(ROBOT, far, APPROACH, T_a=T_A, T_b=T_B, q_current=Q0)
    with pytest.raises(InputError, match="stroke_margin_mm"):
        place_triglide(ROBOT, far, APPROACH, T_a=T_A, T_b=T_B, q_current=Q0, stroke_margin_mm=40.0)


def test_resample_keeps_the_points_and_bounds_the_gaps():
    pts = np.array([[0.0, 0, 0], [0, 0, 3.5], [0, 0, 3.5], [2, 0, 3.5]])
    out = resample_path(pts, 1.0)
    assert np.all(np.linalg.norm(np.diff(out, axis=0), axis=1) <= 1.0 + 1e-12)
    for p in pts:
        assert np.min(np.linalg.norm(out - p, axis=1)) < 1e-12
