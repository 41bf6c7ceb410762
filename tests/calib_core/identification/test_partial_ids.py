"""Identification from partly seen boards: poses whose ``points_camera`` are a subset with ``ids``
(contract §7), against the simulated truth."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from calib_core.formats import parse_measurements, parse_robot
from calib_core.identification import calibrate
from calib_core.identification.problem import build_problem
from calib_core.simulate import SimulationConfig, simulate

CHARUCO = {"type": "charuco", "dictionary": "DICT_5X5_100", "rows": 7, "cols": 10, "square_mm": 12, "marker_mm": 9}


@pytest.fixture(scope="module")
def data(raw_robot):
    raw = {**raw_robot, "pattern": dict(CHARUCO)}
    return simulate(parse_robot(raw), raw, _cfg())


def test_the_problem_holds_each_pose_s_own_corners(data):
    ms = parse_measurements(data.measurements)
    prob = build_problem(ms)
    counts = [len(p.points_camera) for p in ms.poses]
    assert min(counts) < 54 and max(counts) == 54  # covered poses and whole ones
    np.testing.assert_array_equal(prob.points_per_pose, counts)
    # u = pattern point (by id) + the triglide's translation: the ids pick the pattern rows.
    k = next(i for i, p in enumerate(ms.poses) if p.ids is not None)
    rows = prob.pose_of == k
    np.testing.assert_allclose(prob.u[rows] - prob.P_platform[k], ms.robot.pattern[ms.poses[k].ids])
    # The measured pose of a covered board is the true one (noise only).
    T_true = np.asarray(data.truth["T_camera_platform"][k])
    assert np.linalg.norm(prob.T_measured[k][:3, 3] - T_true[:3, 3]) < 1.0


def _cfg(**kw) -> SimulationConfig:
    return SimulationConfig(**{"n_poses": 25, "seed": 4, "lateral_mm": 0.1, "depth_mm": 0.3, "occlusion": 0.7} | kw)


@pytest.mark.parametrize("method", ["points-ml", "paper"])
def test_noise_free_partly_seen_boards_give_the_exact_truth(raw_robot, method):
    raw = {**raw_robot, "pattern": dict(CHARUCO)}
    data = simulate(parse_robot(raw), raw, _cfg(lateral_mm=0, depth_mm=0))
    assert any("ids" in p for p in data.measurements["poses"])
    out = calibrate(parse_measurements(data.measurements), method=method).to_json()
    for name in ("T_a", "T_b"):
        np.testing.assert_allclose(out[name], data.truth[name], atol=1e-6, err_msg=name)  # mm and rotation entries


def test_noisy_partly_seen_boards_are_within_the_reported_uncertainty(raw_robot, data):
    """The error over the reported std (12 twist coordinates) stays within ±4.5 (a std off by the
    missing corners would show as errors of many σ), and the std is larger than with whole boards
    of the same poses (fewer corners, less information)."""
    cal = calibrate(parse_measurements(data.measurements))
    xi = np.concatenate([cal.xi_a, cal.xi_b])
    xi_true = np.concatenate([data.truth["xi_a"], data.truth["xi_b"]])
    z = (xi - xi_true) / cal.std
    assert np.all(np.abs(z) < 4.5), z.round(2)
    raw = {**raw_robot, "pattern": dict(CHARUCO)}
    whole = simulate(parse_robot(raw), raw, _cfg(occlusion=0.0))
    std_whole = calibrate(parse_measurements(whole.measurements)).std
    assert np.all(cal.std >= 0.98 * std_whole) and np.mean(cal.std / std_whole) > 1.02


def test_ids_decide_the_correspondence_not_the_row_order(data):
    """Rows shuffled with their ids: the same answer. Ids shuffled without their rows: the fit
    falls apart (so the ids are what the estimator uses)."""
    rng = np.random.default_rng(0)
    shuffled, wrong = copy.deepcopy(data.measurements), copy.deepcopy(data.measurements)
    for good, bad in zip(shuffled["poses"], wrong["poses"], strict=True):
        if "ids" not in good:
            continue
        perm = rng.permutation(len(good["ids"]))
        good["ids"] = [good["ids"][j] for j in perm]
        good["points_camera"] = [good["points_camera"][j] for j in perm]
        bad["ids"] = [bad["ids"][j] for j in perm]
    ref = calibrate(parse_measurements(data.measurements)).to_json()
    same = calibrate(parse_measurements(shuffled)).to_json()
    np.testing.assert_allclose(same["T_a"], ref["T_a"], atol=1e-6)
    prob = build_problem(parse_measurements(wrong))
    k = next(i for i, p in enumerate(wrong["poses"]) if "ids" in p)
    assert np.sqrt(np.mean(prob.fit_residuals[prob.pose_of == k] ** 2)) > 5.0  # mm: corners ≥ a square off
