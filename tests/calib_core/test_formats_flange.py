"""Flange poses in the measurement file (contract §8): ``T_base_flange``, a pattern-only robot,
and the one-line refusals of what is not a rigid transform or mixes kinds of poses."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from calib_core import se3
from calib_core.errors import InputError
from calib_core.formats import FLANGE_RIGID_TOLERANCE, parse_measurements, parse_robot
from calib_core.simulate import FlangeSimulationConfig, simulate_flange


@pytest.fixture(scope="module")
def flange_file() -> dict:
    return simulate_flange(FlangeSimulationConfig(n_poses=5, seed=1)).measurements


def _bad(meas: dict, index: int, T) -> str:
    meas = copy.deepcopy(meas)
    meas["poses"][index]["T_base_flange"] = T
    with pytest.raises(InputError) as exc:
        parse_measurements(meas)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_a_file_of_flange_poses_parses_and_follows_the_schema(flange_file, measurements_validator):
    measurements_validator.validate(flange_file)
    ms = parse_measurements(flange_file)
    assert ms.robot.serial is None and ms.robot.parallel is None and len(ms.robot.pattern) == 54
    assert all(p.is_flange_pose and p.q_serial is None for p in ms.poses)
    np.testing.assert_allclose(ms.poses[2].T_base_flange, flange_file["poses"][2]["T_base_flange"], atol=1e-12)


def test_a_flange_pose_within_the_rounding_tolerance_is_projected_onto_a_rotation(flange_file):
    meas = copy.deepcopy(flange_file)
    T = np.asarray(meas["poses"][0]["T_base_flange"])
    T[:3, :3] += 0.3 * FLANGE_RIGID_TOLERANCE  # a controller's printed decimals
    meas["poses"][0]["T_base_flange"] = T.tolist()
    R = parse_measurements(meas).poses[0].T_base_flange[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("make", "words"),
    [
        (lambda T: T @ np.diag([1.001, 1, 1, 1]), "not orthonormal"),  # 0.1 % scale
        (lambda T: T @ np.diag([-1.0, 1, 1, 1]), "reflection"),
        (lambda T: np.vstack([T[:3], [0, 0, 0.5, 1]]), "last row"),
        (lambda T: T[:3], "expected shape 4x4"),
        (lambda T: np.where(np.eye(4) > 0, np.nan, T), "non-finite"),
    ],
)
def test_a_flange_pose_that_is_not_a_rigid_transform_is_refused_in_one_line(flange_file, make, words):
    T = np.asarray(flange_file["poses"][3]["T_base_flange"])
    T = make(T)
    msg = _bad(flange_file, 3, T.tolist())
    assert msg.startswith("poses[3].T_base_flange") and words in msg


def test_nan_as_json_text_is_refused(flange_file, tmp_path):
    import json

    from calib_core.formats import load_measurements

    text = json.dumps(flange_file).replace("1.0", "NaN", 1)
    (tmp_path / "m.json").write_text(text)
    with pytest.raises(InputError, match="not a finite number"):
        load_measurements(tmp_path / "m.json")


def test_mixed_joint_and_flange_poses_are_refused(flange_file, raw_robot):
    from calib_core.formats import default_robot
    from calib_core.simulate import SimulationConfig, simulate

    joint = simulate(default_robot(), raw_robot, SimulationConfig(n_poses=3, seed=0)).measurements
    mixed = copy.deepcopy(joint)
    mixed["poses"].append({"T_base_flange": np.eye(4).tolist(), "points_camera": joint["poses"][0]["points_camera"]})
    with pytest.raises(InputError, match=r"mixes joint poses \(poses\[0\].*flange poses \(poses\[3\]"):
        parse_measurements(mixed)
    both = copy.deepcopy(joint)
    both["poses"][1]["T_base_flange"] = np.eye(4).tolist()
    with pytest.raises(InputError, match=r"poses\[1\]: give either 'T_base_flange' or 'q_serial'"):
        parse_measurements(both)


def test_a_pattern_only_robot_takes_flange_poses_and_refuses_joint_poses(flange_file, raw_robot):
    robot = parse_robot({"pattern": {"rows": 6, "cols": 9, "square_mm": 20}})
    assert robot.serial is None and robot.pattern.shape == (54, 3)
    meas = copy.deepcopy(flange_file)
    meas["poses"][0] = {
        "q_serial": [0.0] * 5,
        "q_parallel": [10.0] * 3,
        "points_camera": meas["poses"][0]["points_camera"],
    }
    with pytest.raises(InputError, match=r"poses\[0\]: joint values need robot.serial and robot.parallel"):
        parse_measurements(meas)
    # What is given is still checked: a bad pattern, or a bad serial arm beside it.
    with pytest.raises(InputError, match=r"robot.pattern.square_mm"):
        parse_robot({"pattern": {"rows": 6, "cols": 9, "square_mm": -1}})
    with pytest.raises(InputError, match=r"robot.serial"):
        parse_robot({"serial": [], "pattern": {"rows": 6, "cols": 9, "square_mm": 20}})
    with pytest.raises(InputError, match=r"robot.pattern: missing"):
        parse_robot({})


def test_a_full_robot_takes_flange_poses_too(flange_file, raw_robot):
    """Contract §8: a pose *may* carry T_base_flange; with a full description the model is the same."""
    meas = copy.deepcopy(flange_file)
    meas["robot"] = copy.deepcopy(raw_robot) | {"pattern": flange_file["robot"]["pattern"]}
    ms = parse_measurements(meas)
    assert ms.robot.serial is not None and all(p.is_flange_pose for p in ms.poses)


def test_too_few_flange_poses_are_refused(flange_file):
    meas = copy.deepcopy(flange_file)
    meas["poses"] = meas["poses"][:2]
    with pytest.raises(InputError, match="at least 3"):
        parse_measurements(meas)


def test_the_flange_pose_is_the_models_g(flange_file):
    from calib_core.identification.problem import build_problem

    prob = build_problem(parse_measurements(flange_file))
    G = np.array([p["T_base_flange"] for p in flange_file["poses"]])
    np.testing.assert_allclose(prob.G, G, atol=1e-9)
    assert np.all(prob.P_platform == 0)
    assert se3.is_rigid(prob.G[0])
