"""The POE serial arm of calib_core.serial against an independent DH model and finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core import se3
from calib_core.errors import ReachError
from calib_core.formats import default_robot
from calib_core.serial import Joint, SerialArm

# Standard DH table of the SCORBOT-ER 4u (mm, rad), theta_i = q_i, no offsets.
DH_D = (349.0, 0.0, 0.0, 0.0, 145.0)
DH_A = (16.0, 221.0, 221.0, 0.0, 0.0)
DH_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, 0.0)


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)


def _rx(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]], dtype=float)


def _trans(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _dh_fk(q: np.ndarray) -> np.ndarray:
    """Standard DH: T = Π Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i), written without calib_core."""
    T = np.eye(4)
    for th, d, a, al in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        T = T @ _rz(th) @ _trans(0, 0, d) @ _trans(a, 0, 0) @ _rx(al)
    return T


@pytest.fixture(scope="module")
def arm() -> SerialArm:
    return default_robot().serial


def _random_q(arm: SerialArm, rng: np.random.Generator, n: int) -> np.ndarray:
    lim = arm.limits
    return rng.uniform(lim[:, 0], lim[:, 1], size=(n, arm.dof))


def test_poe_matches_independent_dh(arm):
    rng = np.random.default_rng(20)
    q = _random_q(arm, rng, 200)
    q[0] = 0.0  # the zero configuration too
    q[1] = arm.limits[:, 0]  # and the limit corners
    q[2] = arm.limits[:, 1]
    T_poe = arm.forward_kinematics(q)  # batched call
    T_dh = np.stack([_dh_fk(qi) for qi in q])
    # Positions ~500 mm: rounding ~1e-13 mm, so 1e-9 mm is a pure-rounding bound; rotation
    # entries are O(1).
    np.testing.assert_allclose(T_poe[:, :3, 3], T_dh[:, :3, 3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(T_poe[:, :3, :3], T_dh[:, :3, :3], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(T_poe[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(q), 1)))


def test_batched_fk_equals_single_calls(arm):
    rng = np.random.default_rng(21)
    q = _random_q(arm, rng, 12).reshape(3, 4, arm.dof)
    T = arm.forward_kinematics(q)
    assert T.shape == (3, 4, 4, 4)
    for i in range(3):
        for j in range(4):
            # Only last-bit differences between vectorised and scalar paths.
            np.testing.assert_allclose(T[i, j], arm.forward_kinematics(q[i, j]), rtol=0, atol=1e-10)


def test_space_jacobian_matches_finite_differences(arm):
    rng = np.random.default_rng(22)
    h = 1e-6
    for q in _random_q(arm, rng, 20):
        J = arm.space_jacobian(q)
        assert J.shape == (6, arm.dof)
        Finv = se3.inverse(arm.forward_kinematics(q))
        N = np.zeros_like(J)
        for i in range(arm.dof):
            e = np.zeros(arm.dof)
            e[i] = h
            dF = (arm.forward_kinematics(q + e) - arm.forward_kinematics(q - e)) / (2 * h)
            N[:, i] = se3.twist_vee(dF @ Finv)
        # Central difference, h = 1e-6 rad: rounding ε·|F|/h ~ 1e-16·600/1e-6 ~ 1e-7 mm on the
        # v rows (|v| up to ~600 mm/rad), truncation h²·|F'''| ~ 1e-9; rotation rows O(1).
        np.testing.assert_allclose(J[:3], N[:3], rtol=0, atol=1e-6)
        np.testing.assert_allclose(J[3:], N[3:], rtol=0, atol=1e-9)


def test_check_limits_accepts_values_inside(arm):
    rng = np.random.default_rng(23)
    arm.check_limits(_random_q(arm, rng, 50))
    arm.check_limits(arm.limits[:, 0])
    arm.check_limits(arm.limits[:, 1])


@pytest.mark.parametrize("side", [0, 1])
@pytest.mark.parametrize("joint", range(5))
def test_check_limits_raises_naming_the_joint(arm, joint, side):
    q = arm.limits.mean(axis=1)
    q[joint] = arm.limits[joint, side] + (0.01 if side else -0.01)
    with pytest.raises(ReachError) as info:
        arm.check_limits(q)
    msg = str(info.value)
    assert arm.joints[joint].name in msg
    assert f"q_serial[{joint}]" in msg


def test_check_limits_names_the_pose_in_a_batch(arm):
    q = np.tile(arm.limits.mean(axis=1), (4, 1))
    q[2, 1] = arm.limits[1, 1] + 0.5
    with pytest.raises(ReachError) as info:
        arm.check_limits(q)
    msg = str(info.value)
    assert "pose 2" in msg and "shoulder" in msg


def test_prismatic_joint_translates_along_its_axis():
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    home = se3.make_transform(np.diag([1.0, -1.0, -1.0]), [10.0, 20.0, 30.0])
    arm = SerialArm(
        name="slide",
        joints=(Joint("slide", "prismatic", axis, np.zeros(3), (-100.0, 100.0)),),
        home=home,
    )
    for q in (-75.0, 0.0, 12.5, 100.0):
        T = arm.forward_kinematics([q])
        # Pure translation of the home pose by q·axis: exact up to rounding (~1e-14 mm).
        np.testing.assert_allclose(T[:3, :3], home[:3, :3], atol=1e-15)
        np.testing.assert_allclose(T[:3, 3], home[:3, 3] + q * axis, atol=1e-12)
    with pytest.raises(ReachError, match="mm"):
        arm.check_limits([100.5])


def test_revolute_then_prismatic_arm():
    """An RP arm: the slide direction turns with the first joint (order of the POE product)."""
    arm = SerialArm(
        name="rp",
        joints=(
            Joint("turn", "revolute", np.array([0.0, 0.0, 1.0]), np.array([5.0, 0.0, 0.0]), (-3.0, 3.0)),
            Joint("slide", "prismatic", np.array([1.0, 0.0, 0.0]), np.zeros(3), (0.0, 200.0)),
        ),
        home=_trans(50.0, 0.0, 10.0),
    )
    for q1, q2 in [(0.0, 0.0), (0.7, 30.0), (-2.0, 150.0)]:
        expected = _trans(5, 0, 0) @ _rz(q1) @ _trans(-5, 0, 0) @ _trans(q2, 0, 0) @ _trans(50, 0, 10)
        # Rounding only (entries ≤ ~200 mm).
        np.testing.assert_allclose(arm.forward_kinematics([q1, q2]), expected, atol=1e-12)
