"""The forbidden-region velocity filter: adversarial command streams never put the tool inside a
region's margin, never exceed the speed limit, and leave sliding along a boundary free.

The streams are integrated exactly as the runtime will (``p += v dt`` per tick) and judged by the
regions' exact signed distances (app.supervisor.regions), not by the filter's linearisation.
Tolerances: 1e-6 mm on the margin (the filter's own exact-step slack is 1e-6 mm; quadprog's
solutions are exact to ~1e-12), 1e-9 relative on the speed.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from app.motion.constraints import (
    ConstraintConfig,
    StrokeRate,
    VelocityFilter,
    bounding_sphere,
    region_state,
    stroke_rate,
)
from app.supervisor.regions import Box, Capsule, Mesh, Sphere, icosphere
from calib_core.errors import InputError
from calib_core.formats import default_robot

CFG = ConstraintConfig(d_safe_mm=5.0, eta_per_s=20.0, max_speed_mm_s=40.0)
DT = 0.02  # η dt = 0.4


def _concave_mesh() -> Mesh:
    """A closed, non-convex mesh: an L-shaped prism (two boxes' union), 12 triangles on 8 + 4 faces."""
    # L in x-y (outline of 6 corners), extruded over z ∈ [-10, 10]; centred near (0, 40, 0).
    xy = np.array([[-20, 20], [20, 20], [20, 30], [-10, 30], [-10, 60], [-20, 60]], float)
    V = np.vstack([np.c_[xy, np.full(6, -10.0)], np.c_[xy, np.full(6, 10.0)]])
    bottom = [(0, 2, 1), (0, 3, 2), (0, 5, 3), (3, 5, 4)]
    top = [(6 + a, 6 + c, 6 + b) for a, b, c in bottom]
    sides = []
    for i in range(6):
        j = (i + 1) % 6
        sides += [(i, j, 6 + j), (i, 6 + j, 6 + i)]
    return Mesh(V, np.array(bottom + top + sides), "L")


REGIONS = [
    Sphere(np.array([0.0, 0.0, 0.0]), 12.0, "sphere"),
    Box(np.array([40.0, 0.0, 0.0]), np.array([8.0, 15.0, 6.0]), name="box"),
    Capsule(np.array([-40.0, -10.0, -5.0]), np.array([-30.0, 20.0, 5.0]), 6.0, "capsule"),
    icosphere([0.0, -45.0, 0.0], 10.0, 1, "mesh"),
    _concave_mesh(),
]


def _clearance(p):
    return min(r.distance(p) for r in REGIONS)


starts = st.tuples(st.floats(-70, 70), st.floats(-70, 90), st.floats(-30, 30)).map(np.array)
velocity = st.tuples(*(st.floats(-120, 120),) * 3).map(np.array)


@settings(max_examples=12, deadline=None)
@given(
    start=starts,
    commands=st.lists(st.one_of(velocity, st.integers(0, len(REGIONS) - 1)), min_size=4, max_size=10),
    speed=st.floats(5.0, 60.0),
)
def test_random_and_region_seeking_streams_never_enter_a_margin_nor_speed(start, commands, speed):
    """Each command is held for 12 ticks: a random velocity, or "head for region i's centre" at
    three times the speed limit (the adversary: it pushes straight in)."""
    f = VelocityFilter(REGIONS, CFG)
    p = start
    if _clearance(p) < CFG.d_safe_mm:
        p, ok = f.project_goal(p)
        assume(ok and _clearance(p) >= CFG.d_safe_mm)  # counted by Hypothesis, not a silent pass
    for cmd in commands:
        for _ in range(12):
            if isinstance(cmd, int):
                r = REGIONS[cmd]
                centre = getattr(r, "centre", None)
                centre = r.vertices.mean(axis=0) if centre is None and isinstance(r, Mesh) else centre
                centre = 0.5 * (r.a + r.b) if centre is None else centre
                v_d = 3 * speed * (centre - p) / max(np.linalg.norm(centre - p), 1e-9)
            else:
                v_d = cmd
            out = f.filter(p, v_d, DT, speed_limit_mm_s=speed)
            assert np.linalg.norm(out.velocity) <= min(speed, CFG.max_speed_mm_s) * (1 + 1e-9)
            p = p + out.velocity * DT
            assert _clearance(p) >= CFG.d_safe_mm - 1e-6
            assert out.power_enabled


def test_sliding_along_a_boundary_keeps_the_tangential_component():
    box = Box(np.zeros(3), np.array([100.0, 100.0, 10.0]), name="table")
    f = VelocityFilter([box], CFG)
    p = np.array([3.0, -4.0, 10.0 + CFG.d_safe_mm])  # on the margin above the top face
    out = f.filter(p, np.array([20.0, -10.0, -30.0]), DT)
    assert out.velocity == pytest.approx([20.0, -10.0, 0.0], abs=1e-9)  # the slide, untouched
    assert out.active == ("table",) and out.status == "constrained"
    # Leaving is free, and so is approaching slowly enough from farther out.
    assert f.filter(p, np.array([5.0, 0.0, 8.0]), DT).status == "free"
    far = p + [0.0, 0.0, 2.0]  # 2 mm beyond the margin: approach ≤ η · 2 = 40 mm/s
    assert f.filter(far, np.array([0.0, 0.0, -39.0]), DT).status == "free"
    assert f.filter(far, np.array([0.0, 0.0, -45.0]), DT).velocity[2] == pytest.approx(-40.0)


def test_a_corner_between_two_regions_is_solved_jointly():
    """Two walls meeting at a right angle: pushing into the corner stops both normal components;
    sequential clipping would let the second clip re-open the first."""
    floor = Box(np.array([0.0, 0.0, -10.0]), np.array([50.0, 50.0, 10.0]), name="floor")
    wall = Box(np.array([60.0, 0.0, 20.0]), np.array([10.0, 50.0, 40.0]), name="wall")
    f = VelocityFilter([floor, wall], CFG)
    p = np.array([50.0 - CFG.d_safe_mm, 0.0, CFG.d_safe_mm])
    out = f.filter(p, np.array([30.0, 7.0, -30.0]), DT)
    assert out.velocity == pytest.approx([0.0, 7.0, 0.0], abs=1e-9)
    assert set(out.active) == {"floor", "wall"}


def test_inside_the_margin_the_tool_retreats_slowly_and_its_power_is_off():
    f = VelocityFilter([Sphere(np.zeros(3), 10.0, "s")], CFG)
    p = np.array([0.0, 0.0, 12.0])  # 2 mm from the surface, inside the 5 mm margin
    out = f.filter(p, np.zeros(3), DT)
    assert not out.power_enabled
    assert out.velocity == pytest.approx([0.0, 0.0, CFG.recover_mm_s])
    # Along is allowed (while retreating), deeper is not.
    out = f.filter(p, np.array([10.0, 0.0, -10.0]), DT)
    assert out.velocity[2] >= CFG.recover_mm_s - 1e-9 and out.velocity[0] == pytest.approx(10.0)


def test_goals_inside_are_projected_out_to_the_margin():
    f = VelocityFilter(REGIONS, CFG)
    for goal in ([0.0, 0.0, 3.0], [40.0, 1.0, 0.0], [-35.0, 5.0, 0.0]):
        g, ok = f.project_goal(goal)
        assert ok and _clearance(g) == pytest.approx(CFG.d_safe_mm, abs=1e-3)
    g, ok = f.project_goal([0.0, 80.0, 0.0])  # already outside: unchanged
    assert ok and g == pytest.approx([0.0, 80.0, 0.0])


def test_the_stroke_bounds_the_tick_and_the_filter_reports_it():
    f = VelocityFilter([], CFG)
    stroke = StrokeRate(np.eye(3), lo=np.array([-40.0, -40.0, -40.0]), hi=np.array([40.0, 5.0, 40.0]))
    out = f.filter(np.zeros(3), np.array([10.0, 20.0, 0.0]), DT, stroke=stroke)
    assert out.velocity == pytest.approx([10.0, 5.0, 0.0]) and out.stroke_limited
    # From the triglide itself: the slider rates of the commanded velocity stay in the room left.
    robot = default_robot()
    q = np.array([1.0, 30.0, 58.0])  # slider 0 near its low end, slider 2 near its high end
    sr = stroke_rate(robot.parallel, q, np.eye(3), DT)
    for v_d in np.random.default_rng(3).normal(0, 60, (20, 3)):
        v = f.filter(np.zeros(3), v_d, DT, stroke=sr).velocity
        rates = sr.A @ v
        assert np.all(rates >= sr.lo - 1e-9) and np.all(rates <= sr.hi + 1e-9)
        assert np.all(q + rates * DT >= -1e-9) and np.all(q + rates * DT <= 60 + 1e-9)


def test_normals_point_out_on_both_sides_and_on_the_surface():
    s = Sphere(np.zeros(3), 10.0, "s")
    for p, n in (([0, 0, 15.0], [0, 0, 1]), ([0, 0, 5.0], [0, 0, 1]), ([0, 0, 10.0], [0, 0, 1])):
        st_ = region_state(s, np.array(p))
        assert st_.normal == pytest.approx(n, abs=1e-6)


def test_a_tick_too_long_for_the_damper_is_refused():
    with pytest.raises(InputError, match="1/η"):
        VelocityFilter([], CFG).filter(np.zeros(3), np.zeros(3), 0.1)


def test_a_concave_corner_is_held_by_the_exact_step_check():
    """Outside the L's inner corner the nearest face is one arm's (its normal alone enters the
    damper); a command along that face heads straight at the other arm, which the linearisation
    cannot see. The exact step check must stop it at the margin."""
    L = _concave_mesh()
    f = VelocityFilter([L], CFG)
    p = np.array([-10.0 + 5.5, 30.0 + 5.2, 0.0])  # 5.2 mm above the top face, 5.5 mm right of the arm
    assert L.distance(p) == pytest.approx(5.2)
    for _ in range(10):
        out = f.filter(p, np.array([-40.0, 0.0, 0.0]), DT)
        p = p + out.velocity * DT
        assert L.distance(p) >= CFG.d_safe_mm - 1e-6


def test_bounding_spheres_bound_every_region_distance_from_below():
    """The filter skips the exact query of a region whose bound is out of reach: the bound must hold."""
    pts = np.random.default_rng(5).uniform(-120, 120, (300, 3))
    for r in REGIONS:
        c, R = bounding_sphere(r)
        for p in pts:
            assert r.distance(p) >= np.linalg.norm(p - c) - R - 1e-9
