"""The solver's convergence history (the dashboard's convergence plot, the service's live solve events)."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core.formats import parse_measurements
from calib_core.identification import calibrate
from calib_core.identification.points_ml import point_residuals
from calib_core.identification.problem import build_problem
from calib_core.simulate import SimulationConfig, simulate


@pytest.fixture(scope="module")
def measurements(robot, raw_robot):
    return parse_measurements(simulate(robot, raw_robot, SimulationConfig(n_poses=12, seed=3)).measurements)


@pytest.mark.parametrize("method", ["points-ml", "paper"])
def test_history_starts_at_the_start_and_never_rises(measurements, method):
    seen: list[dict] = []
    cal = calibrate(measurements, method=method, on_iteration=seen.append)
    hist = cal.to_json()["convergence"]
    assert hist == seen, "the callback sees the history as it is recorded"
    assert [h["iteration"] for h in hist] == list(range(len(hist)))
    assert 2 <= len(hist) <= cal.iterations + 1
    costs = np.array([h["cost"] for h in hist])
    assert np.all(np.diff(costs) <= 0), costs  # LM accepts only steps that do not raise the cost
    assert costs[0] > costs[-1]  # the start (closed form or nominal) is not already the optimum
    assert all(h["damping"] > 0 for h in hist)


def test_points_ml_final_cost_is_the_cost_of_the_solution(measurements):
    """The last entry is the cost at the returned T_a, T_b (not a stale or unweighted value)."""
    cal = calibrate(measurements)
    noise = cal.to_json()["noise"]
    r = point_residuals(build_problem(measurements), cal.T_a, cal.T_b)  # camera frame, mm, (K, 3)
    y = build_problem(measurements).y
    ray = y / np.linalg.norm(y, axis=1, keepdims=True)
    along = np.sum(r * ray, axis=1)
    across2 = np.sum(r**2, axis=1) - along**2
    cost = 0.5 * np.sum(across2 / noise["lateral_mm"] ** 2 + along**2 / noise["depth_mm"] ** 2)
    assert cal.history[-1]["cost"] == pytest.approx(cost, rel=1e-6)
