"""What the scene draws of motion: the executed trace coloured by tracking error, the constraint's
arrow along a region's outward normal at the tool (pure geometry, no viser)."""

from __future__ import annotations

import numpy as np
import pytest

from app.supervisor.regions import Box, Sphere
from app.viewer.geometry import (
    NO_ERROR_COLOR,
    RESIDUAL_STOPS,
    TRACE_RED_MM,
    constraint_arrow,
    trace_segments,
)


def test_trace_segments_join_consecutive_points_coloured_by_their_error():
    t = np.linspace(0.0, 1.0, 6)
    measured = np.stack([10 * t, np.zeros_like(t), 100 + t], axis=1)
    errors = [None, 0.0, 0.2, TRACE_RED_MM / 2, TRACE_RED_MM, 3.0]  # first: not yet following
    segs, colors = trace_segments(measured, errors)
    assert segs.shape == (5, 2, 3) and colors.shape == (5, 2, 3) and colors.dtype == np.uint8
    np.testing.assert_array_equal(segs[:, 0], measured[:-1])
    np.testing.assert_array_equal(segs[:, 1], measured[1:])
    per_point = np.vstack([colors[:, 0], colors[-1:, 1]])  # each point's colour, from its segments
    np.testing.assert_array_equal(colors[1:, 0], colors[:-1, 1])  # a point has one colour
    assert tuple(per_point[0]) == NO_ERROR_COLOR
    assert tuple(per_point[1]) == RESIDUAL_STOPS[0]  # green at 0
    assert tuple(per_point[3]) == RESIDUAL_STOPS[1]  # amber at half the red mark
    assert tuple(per_point[4]) == tuple(per_point[5]) == RESIDUAL_STOPS[2]  # red at 0.8 mm and beyond
    red = per_point[1:, 0].astype(int)
    assert np.all(np.diff(red) >= 0), red  # redder with the error


def test_a_long_trace_is_thinned_keeping_its_ends_and_a_short_one_draws_nothing():
    n = 10_001
    measured = np.stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)], axis=1)
    segs, colors = trace_segments(measured, np.zeros(n), max_segments=500)
    assert len(segs) == len(colors) == 500
    np.testing.assert_array_equal(segs[0, 0], measured[0])
    np.testing.assert_array_equal(segs[-1, 1], measured[-1])
    for k in (0, 1):
        segs, colors = trace_segments(measured[:k], [0.0] * k)
        assert segs.shape == (0, 2, 3) and colors.shape == (0, 2, 3)
    with pytest.raises(ValueError, match="3 trace points but 2 errors"):
        trace_segments(measured[:3], [0.0, 0.1])


@pytest.mark.parametrize(
    "region, tool, direction",
    [
        (Sphere(np.array([0.0, 0.0, 0.0]), 10.0, name="s"), [0.0, 0.0, 25.0], [0, 0, 1]),  # outside: away from it
        (Sphere(np.array([0.0, 0.0, 0.0]), 10.0, name="s"), [0.0, 4.0, 0.0], [0, 1, 0]),  # inside: out of it
        (Box(np.zeros(3), np.array([5.0, 5.0, 5.0]), name="b"), [8.0, 0.0, 0.0], [1, 0, 0]),
    ],
    ids=["outside", "inside", "box"],
)
def test_the_constraint_arrow_points_out_of_the_region_from_the_tool(region, tool, direction):
    arrow = constraint_arrow(np.array(tool), region, length_mm=15.0)
    np.testing.assert_allclose(arrow[0], tool)
    np.testing.assert_allclose(arrow[1] - arrow[0], 15.0 * np.array(direction, dtype=float), atol=1e-9)
