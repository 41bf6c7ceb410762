"""Poses whose half turn the images could not tell (contract §7): calibrate resolves them.

Simulated data (calib_core.simulate, the shipped robot, the seed's Table 1 truth): some or all
poses have their corners reversed (point k ↔ N−1−k) and flagged ``half_turn_ambiguous``. The
reversal is random per pose, so the expected ``poses_reversed`` is known and cannot be guessed;
the solution must equal the one from the same data in the right order (same corners, same
estimator: to 1e-6 of a twist coordinate, i.e. the solver's convergence tolerance) and be near
the truth (within 5 σ of the reported std).
"""

from __future__ import annotations

import numpy as np
import pytest

from calib_core import se3
from calib_core.errors import IdentifiabilityError, InputError
from calib_core.formats import default_robot, default_robot_description, parse_measurements
from calib_core.identification import calibrate
from calib_core.simulate import SimulationConfig, ray_noise, simulate


def _data(n_poses=24, seed=3, *, nominal=True):
    robot, raw = default_robot(), default_robot_description()
    cfg = SimulationConfig(n_poses=n_poses, seed=seed)
    if not nominal:
        cfg.nominal = None
    return simulate(robot, raw, cfg), cfg


def _flag(meas: dict, flagged, seed=0) -> tuple[dict, list[int]]:
    """A copy of ``meas`` with the poses ``flagged`` marked ambiguous and about half of them reversed."""
    rng = np.random.default_rng(seed)
    out = {**meas, "poses": [dict(p) for p in meas["poses"]]}
    reversed_ = []
    for i in flagged:
        pose = out["poses"][i]
        pose["half_turn_ambiguous"] = True
        if rng.random() < 0.5:
            pose["points_camera"] = pose["points_camera"][::-1]
            reversed_.append(i)
    return out, sorted(reversed_)


def _assert_same_solution(res, ref):
    assert np.allclose(res.xi_a, ref.xi_a, atol=1e-6) and np.allclose(res.xi_b, ref.xi_b, atol=1e-6)


def _assert_near_truth(res, cfg):
    err = np.concatenate([res.xi_a - se3.log_se3(cfg.T_a), res.xi_b - se3.log_se3(cfg.T_b)])
    assert np.all(np.abs(err) < 5 * res.std + 1e-9), (err, res.std)


@pytest.fixture(scope="module")
def data():
    sim, cfg = _data()
    return sim, cfg, calibrate(parse_measurements(sim.measurements))


def test_some_poses_flagged_are_resolved_by_the_others(data):
    sim, cfg, ref = data
    meas, expected = _flag(sim.measurements, range(0, 24, 3), seed=1)
    assert expected  # the seed reverses some
    res = calibrate(parse_measurements(meas))
    assert res.poses_reversed == expected
    assert res.to_json()["poses_reversed"] == expected
    _assert_same_solution(res, ref)
    _assert_near_truth(res, cfg)


def test_every_pose_flagged_with_a_nominal(data):
    sim, _cfg, ref = data
    meas, expected = _flag(sim.measurements, range(24), seed=2)
    res = calibrate(parse_measurements(meas))
    assert res.poses_reversed == expected
    _assert_same_solution(res, ref)


def test_every_pose_flagged_without_a_nominal_by_consensus():
    """No unambiguous pose and no nominal: the consensus over a few poses' orders finds them."""
    sim, cfg = _data(nominal=False, seed=4)
    ref = calibrate(parse_measurements(sim.measurements))
    meas, expected = _flag(sim.measurements, range(24), seed=3)
    res = calibrate(parse_measurements(meas))
    assert res.poses_reversed == expected
    _assert_same_solution(res, ref)
    _assert_near_truth(res, cfg)


def test_all_reversed_and_flagged(data):
    sim, _, ref = data
    meas = {**sim.measurements, "poses": [dict(p) for p in sim.measurements["poses"]]}
    for p in meas["poses"]:
        p["points_camera"], p["half_turn_ambiguous"] = p["points_camera"][::-1], True
    res = calibrate(parse_measurements(meas), method="paper")
    assert res.poses_reversed == list(range(24))
    ref_paper = calibrate(parse_measurements(sim.measurements), method="paper")
    _assert_same_solution(res, ref_paper)
    assert ref is not None


def test_no_flag_no_reversal_reported(data):
    _, _, ref = data
    assert ref.poses_reversed == [] and ref.to_json()["poses_reversed"] == []


def test_undecidable_when_the_platform_never_moves_sideways():
    """Every pose ambiguous, no nominal, and the triglide at one position: reversing every pose is
    absorbed by a half turn of T_b, so the orders cannot be told apart: refused in one line."""
    robot, raw = default_robot(), default_robot_description()
    cfg = SimulationConfig(n_poses=20, seed=6)
    sim = simulate(robot, raw, cfg)
    rng = np.random.default_rng(0)
    q_p = np.tile(sim.q_parallel[0], (len(sim.q_parallel), 1))
    T = robot.forward(sim.q_serial, q_p, cfg.T_a, cfg.T_b)
    pts = robot.pattern_in_camera(T)
    pts = pts + ray_noise(pts, 0.1, 0.3, rng)
    poses = [
        {"q_serial": a.tolist(), "q_parallel": b.tolist(), "points_camera": c.tolist(), "half_turn_ambiguous": True}
        for a, b, c in zip(sim.q_serial, q_p, pts, strict=True)
    ]
    meas = {**sim.measurements, "poses": poses}
    meas.pop("nominal")
    with pytest.raises(IdentifiabilityError, match="half turn") as exc:
        calibrate(parse_measurements(meas))
    assert "\n" not in str(exc.value)


def test_flag_on_a_given_pose_is_refused(data):
    sim, _, _ = data
    meas = {**sim.measurements, "poses": [dict(p) for p in sim.measurements["poses"]]}
    T = np.eye(4)
    T[2, 3] = 700
    meas["poses"][0] = {**meas["poses"][0], "T_camera_platform": T.tolist(), "half_turn_ambiguous": True}
    del meas["poses"][0]["points_camera"]
    with pytest.raises(InputError, match=r"poses\[0\].half_turn_ambiguous"):
        parse_measurements(meas)
    meas["poses"][0] = {**sim.measurements["poses"][0], "half_turn_ambiguous": "yes"}
    with pytest.raises(InputError, match="true or false"):
        parse_measurements(meas)


def test_mirrored_corners_are_refused_as_the_wrong_printed_face(data):
    """Corners read with the wrong printed face come mirrored (columns reversed): a clear error
    naming printed_face instead of 'the solution does not explain the measurements'."""
    sim, _, _ = data
    robot = default_robot()
    grid = np.arange(robot.pattern_rows * robot.pattern_cols).reshape(robot.pattern_rows, robot.pattern_cols)
    perm = grid[:, ::-1].ravel()
    meas = {**sim.measurements, "poses": [dict(p) for p in sim.measurements["poses"]]}
    for p in meas["poses"]:
        p["points_camera"] = np.asarray(p["points_camera"])[perm].tolist()
    with pytest.raises(InputError, match=r"wrong printed face.*--printed-face") as exc:
        calibrate(parse_measurements(meas))
    assert "\n" not in str(exc.value)
