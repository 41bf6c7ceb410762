"""The triglide (3-DOF translational parallel manipulator) of calib_core.triglide."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
from scipy.optimize import least_squares

from calib_core.errors import ReachError
from calib_core.formats import default_robot
from calib_core.triglide import Triglide


@pytest.fixture(scope="module")
def tri() -> Triglide:
    return default_robot().parallel


def _stroke_grid(tri: Triglide, n: int = 4) -> np.ndarray:
    lo, hi = tri.stroke
    vals = np.linspace(lo, hi, n)  # includes both stroke ends, so all 8 corners
    return np.array(list(itertools.product(vals, repeat=3)))


def _sliders(tri: Triglide, p: np.ndarray) -> np.ndarray:
    """Slider positions s_i = origin_i + p_i d_i, computed here from the raw geometry."""
    return tri.rail_origins + p[:, None] * tri.rail_directions


def _limb_residuals(tri: Triglide, p: np.ndarray, P: np.ndarray) -> np.ndarray:
    """|P + b_i − s_i| − L_i for i = 1..3 (zero when the limbs close)."""
    return np.linalg.norm(P + tri.platform_joints - _sliders(tri, p), axis=1) - tri.limb_lengths


def _both_assemblies(tri: Triglide, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two solutions of the three sphere equations, by least squares from above and below."""
    centroid = (_sliders(tri, p) - tri.platform_joints).mean(axis=0)
    L = tri.limb_lengths.mean()
    sols = []
    for sign in (+1.0, -1.0):
        res = least_squares(
            lambda P: _limb_residuals(tri, p, P),
            centroid + sign * np.array([0.0, 0.0, L]),
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
        )
        assert np.abs(res.fun).max() < 1e-9
        sols.append(res.x)
    hi, lo = sorted(sols, key=lambda P: -P[2])
    assert np.linalg.norm(hi - lo) > 1.0  # two distinct intersection points
    return hi, lo


# ------------------------------------------------------------------------------ FK / IK
def test_fk_closes_the_limbs(tri):
    rng = np.random.default_rng(30)
    p = np.concatenate([rng.uniform(*tri.stroke, size=(200, 3)), _stroke_grid(tri)])
    P = tri.platform_position(p)  # batched
    assert P.shape == (len(p), 3)
    for pi, Pi in zip(p, P, strict=True):
        # |P + b_i − s_i| = L_i = 110 mm to rounding (~1e-13 mm); 1e-9 mm leaves a wide margin.
        assert np.abs(_limb_residuals(tri, pi, Pi)).max() < 1e-9


def test_ik_of_fk_is_identity(tri):
    rng = np.random.default_rng(31)
    p = np.concatenate([rng.uniform(*tri.stroke, size=(200, 3)), _stroke_grid(tri)])
    P = tri.platform_position(p)
    back = np.stack([tri.inverse_kinematics(Pi) for Pi in P])
    # The Jacobian's condition number is ≤ ~7 over the stroke, so ~1e-13 mm of rounding in P maps
    # to ≲ 1e-12 mm in p; 1e-9 mm is a safe bound.
    np.testing.assert_allclose(back, p, rtol=0, atol=1e-9)


def test_fk_of_ik_is_identity(tri):
    # Platform positions drawn in a box around the workspace (not from FK); keep the reachable ones.
    rng = np.random.default_rng(32)
    P = rng.uniform([-60.0, -60.0, 90.0], [60.0, 60.0, 150.0], size=(400, 3))
    hits = 0
    for Pi in P:
        try:
            p = tri.inverse_kinematics(Pi)
        except ReachError:
            continue
        hits += 1
        lo, hi = tri.stroke
        assert np.all((p >= lo - 1e-9) & (p <= hi + 1e-9))
        assert np.abs(_limb_residuals(tri, p, Pi)).max() < 1e-9  # rounding of 110 mm lengths
        # See test_ik_of_fk_is_identity for the tolerance.
        np.testing.assert_allclose(tri.platform_position(p), Pi, rtol=0, atol=1e-9)
    assert hits >= 100  # the box overlaps the workspace substantially


def test_transform_is_pure_translation_to_fk(tri):
    p = np.array([[10.0, 20.0, 30.0], [60.0, 0.0, 45.0]])
    T = tri.forward_kinematics(p)
    np.testing.assert_array_equal(T[:, :3, :3], np.broadcast_to(np.eye(3), (2, 3, 3)))
    np.testing.assert_array_equal(T[:, :3, 3], tri.platform_position(p))
    np.testing.assert_array_equal(T[:, 3], [[0, 0, 0, 1], [0, 0, 0, 1]])


# ------------------------------------------------------------------------------ branches
def test_branch_plus_z_is_the_upper_intersection(tri):
    assert tri.branch == "+z"
    tri_minus = dataclasses.replace(tri, branch="-z")
    rng = np.random.default_rng(33)
    for p in np.concatenate([rng.uniform(*tri.stroke, size=(10, 3)), _stroke_grid(tri, 2)]):
        hi, lo = _both_assemblies(tri, p)
        # least_squares polishes to ~1e-13 mm residual; the solutions are well separated (≥ 100 mm)
        # and the intersection is transversal, so 1e-8 mm is a generous agreement bound.
        np.testing.assert_allclose(tri.platform_position(p), hi, rtol=0, atol=1e-8)
        np.testing.assert_allclose(tri_minus.platform_position(p), lo, rtol=0, atol=1e-8)
        assert np.abs(_limb_residuals(tri, p, tri.platform_position(p))).max() < 1e-9
        assert np.abs(_limb_residuals(tri, p, tri_minus.platform_position(p))).max() < 1e-9


def test_branch_minus_z_ik_gives_a_valid_inverse(tri):
    # On the -z branch the two roots of a rail's quadratic can both lie on the stroke (near
    # p_i = 0 with the other sliders high, e.g. p = (0, 60, 60) has roots p_0 ∈ {0, 0.577}): the
    # platform position does not determine the sliders there, so only FK∘IK = id is required.
    tri_minus = dataclasses.replace(tri, branch="-z")
    rng = np.random.default_rng(34)
    p = np.concatenate([rng.uniform(*tri.stroke, size=(50, 3)), _stroke_grid(tri, 2)])
    P = tri_minus.platform_position(p)
    assert np.all(P[:, 2] < tri.platform_position(p)[:, 2])
    for Pi in P:
        q = tri_minus.inverse_kinematics(Pi)
        assert np.abs(_limb_residuals(tri, q, Pi)).max() < 1e-9  # rounding of 110 mm lengths
        # Well conditioned away from the double root: rounding-level agreement.
        np.testing.assert_allclose(tri_minus.platform_position(q), Pi, rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------ Jacobian
def test_jacobian_matches_finite_differences(tri):
    rng = np.random.default_rng(35)
    h = 1e-5
    lo, hi = tri.stroke
    for p in rng.uniform(lo + h, hi - h, size=(30, 3)):
        J = tri.jacobian(p)
        N = np.zeros((3, 3))
        for i in range(3):
            e = np.zeros(3)
            e[i] = h
            N[:, i] = (tri.platform_position(p + e) - tri.platform_position(p - e)) / (2 * h)
        # Central difference, h = 1e-5 mm: rounding ε·|P|/h ~ 1e-16·150/1e-5 ~ 1e-9, truncation
        # h²·|P'''| with curvature scale ~1/L ~ 1e-2/mm² → ~1e-12; J entries are O(1).
        np.testing.assert_allclose(J, N, rtol=0, atol=1e-7)


# ------------------------------------------------------------------------------ errors
@pytest.mark.parametrize(
    "p, index",
    [([-0.5, 10.0, 10.0], 0), ([10.0, 60.5, 10.0], 1), ([10.0, 10.0, 1e3], 2), ([0.0, 0.0, -1.0], 2)],
)
def test_fk_off_stroke_raises(tri, p, index):
    with pytest.raises(ReachError) as info:
        tri.platform_position(p)
    msg = str(info.value)
    assert "stroke" in msg
    assert f"q_parallel[{index}]" in msg


def test_stroke_ends_are_accepted(tri):
    lo, hi = tri.stroke
    tri.check_stroke([lo, hi, lo])
    tri.platform_position(_stroke_grid(tri, 2))


def test_fk_cannot_assemble_raises(tri):
    # Limbs of 30 mm cannot reach from the sliders (~48 mm from the centre after the platform
    # offset) to a common point.
    short = dataclasses.replace(tri, limb_lengths=np.array([30.0, 30.0, 30.0]))
    with pytest.raises(ReachError) as info:
        short.platform_position([10.0, 20.0, 30.0])
    msg = str(info.value)
    # Not a stroke or reach problem of one value: the message says the mechanism cannot close,
    # and where.
    assert "cannot assemble" in msg and "[10.0, 20.0, 30.0]" in msg, msg


def test_ik_out_of_reach_raises(tri):
    with pytest.raises(ReachError) as info:
        tri.inverse_kinematics([0.0, 0.0, 500.0])
    assert "reach" in str(info.value)


def test_ik_needing_slider_off_stroke_raises(tri):
    # Reachable by the limbs, but only with a slider beyond the stroke: the platform position of
    # p = (70, 30, 30) on a triglide with a longer stroke.
    longer = dataclasses.replace(tri, stroke=(-100.0, 200.0))
    P = longer.platform_position([70.0, 30.0, 30.0])
    np.testing.assert_allclose(longer.inverse_kinematics(P), [70.0, 30.0, 30.0], atol=1e-9)
    with pytest.raises(ReachError) as info:
        tri.inverse_kinematics(P)
    msg = str(info.value)
    assert "stroke" in msg and "[0]" in msg
