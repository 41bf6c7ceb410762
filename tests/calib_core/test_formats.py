"""Reading and writing the contract's files (``calib_core.formats``): validation at the boundary."""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.formats import load_measurements, parse_measurements, parse_robot, write_json_atomic
from calib_core.simulate import SimulationConfig, simulate


@pytest.fixture(scope="module")
def valid(robot, raw_robot) -> dict:
    """A small valid measurement file (5 noise-free poses, with nominal)."""
    return simulate(robot, raw_robot, SimulationConfig(n_poses=5, seed=7, lateral_mm=0, depth_mm=0)).measurements


def _edit(m: dict, path: list, value=None, *, delete: bool = False) -> dict:
    out = copy.deepcopy(m)
    obj = out
    for k in path[:-1]:
        obj = obj[k]
    if delete:
        del obj[path[-1]]
    else:
        obj[path[-1]] = value
    return out


def test_valid_file_parses(valid):
    ms = parse_measurements(valid)
    assert len(ms.poses) == 5 and ms.nominal is not None
    np.testing.assert_array_equal(ms.poses[0].q_serial, valid["poses"][0]["q_serial"])


# (edit path, new value or "DELETE", text the message must contain)
BAD = [
    (["poses", 2, "q_serial"], [0.1, 0.2, 0.3, 0.4], "poses[2].q_serial"),
    (["poses", 2, "q_serial", 0], "0.1", "poses[2].q_serial"),  # a string is not a number (schema: number)
    (["poses", 1, "q_parallel"], "DELETE", "poses[1].q_parallel"),
    (["poses", 3, "ordered"], "no", "poses[3].ordered"),
    (["poses", 4, "points_covariance"], [[[1, 0, 0], [0, 1, 0], [0, 0, 1]]], "poses[4].points_covariance"),
    (["robot", "parallel", "limb_lengths"], [110, -1, 110], "robot.parallel.limb_lengths"),
    (["robot", "serial", "joints", 1, "axis"], [0, 0, 0], "robot.serial.joints[1].axis"),
    (["robot", "serial", "joints", 2, "limits"], [1.0, -1.0], "robot.serial.joints[2].limits"),
    (["robot", "parallel", "rails", 1, "direction"], [0, 1], "robot.parallel.rails[1].direction"),
    (["nominal", "T_b"], np.eye(3).tolist(), "nominal.T_b"),
    (["units"], {"length": "m", "angle": "rad"}, "units"),
    (["format"], "hybrid-calibration-result/1", "format"),
    (["poses", 0, "q_serial", 0], 1e400, "poses[0].q_serial"),  # JSON 1e400 parses as inf
    # Objects of the wrong JSON type must be InputErrors too (not AttributeError/TypeError).
    (["poses", 0], 5, "poses[0]"),
    (["units"], "mm", "units"),
    (["robot", "parallel"], [], "robot.parallel"),
    (["robot", "pattern"], 5, "robot.pattern"),
    (["robot", "serial", "joints", 0], "base", "robot.serial.joints[0]"),
    (["nominal"], [1, 2], "nominal"),
]


@pytest.mark.parametrize(("path", "value", "where"), BAD, ids=[w + ":" + repr(v)[:12] for _, v, w in BAD])
def test_messages_name_the_json_path(valid, path, value, where):
    bad = _edit(valid, path, delete=True) if value == "DELETE" else _edit(valid, path, value)
    with pytest.raises(InputError, match=re.escape(where)):
        parse_measurements(bad)


def test_points_missing_and_pose_given_neither(valid):
    bad = _edit(valid, ["poses", 0, "points_camera"], delete=True)
    with pytest.raises(InputError, match=re.escape("poses[0]") + ".*points_camera.*T_camera_platform"):
        parse_measurements(bad)


def test_load_measurements_names_the_file(valid, tmp_path):
    path = tmp_path / "m.json"
    path.write_text(json.dumps(_edit(valid, ["poses", 2, "q_serial"], [1.0])))
    with pytest.raises(InputError, match=re.escape(str(path)) + ".*" + re.escape("poses[2].q_serial")):
        load_measurements(path)


def test_nan_literal_is_refused(valid, tmp_path):
    path = tmp_path / "m.json"
    path.write_text(json.dumps(valid).replace(json.dumps(valid["poses"][0]["q_parallel"][0]), "NaN", 1))
    with pytest.raises(InputError, match="NaN"):
        load_measurements(path)


# ----------------------------------------------------------------------------- pattern


def _grid(rows: int, cols: int, square: float) -> np.ndarray:
    """The contract §1 grid, written out: row-major, x along the columns, centred, z = 0."""
    pts = []
    for r in range(rows):
        for c in range(cols):
            pts.append([(c - (cols - 1) / 2) * square, (r - (rows - 1) / 2) * square, 0.0])
    return np.array(pts)


@pytest.mark.parametrize(("rows", "cols", "square"), [(6, 9, 10.0), (3, 4, 7.5)])
def test_pattern_from_rows_cols_equals_explicit_points(raw_robot, rows, cols, square):
    expected = _grid(rows, cols, square)
    by_grid = parse_robot(raw_robot | {"pattern": {"rows": rows, "cols": cols, "square_mm": square}})
    by_points = parse_robot(raw_robot | {"pattern": {"points": expected.tolist()}})
    np.testing.assert_allclose(by_grid.pattern, expected, atol=1e-12)
    np.testing.assert_array_equal(by_points.pattern, expected)
    # Point 0 is at the board's −x, −y corner; point 1 is its neighbour along x (the columns).
    assert by_grid.pattern[0, 0] < 0 and by_grid.pattern[0, 1] < 0
    assert by_grid.pattern[1, 0] - by_grid.pattern[0, 0] == pytest.approx(square)


def test_pattern_rows_cols_mismatch_with_points_is_rejected(raw_robot):
    pattern = {"points": _grid(6, 9, 10.0).tolist(), "rows": 5, "cols": 9}
    with pytest.raises(InputError, match=re.escape("robot.pattern")):
        parse_robot(raw_robot | {"pattern": pattern})
    # Consistent rows and cols with the points are fine.
    parse_robot(raw_robot | {"pattern": pattern | {"rows": 6}})


# ----------------------------------------------------------------------------- transforms and axes


def _bad_rotations() -> dict[str, np.ndarray]:
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    out = {}
    T = np.eye(4)
    T[:3, :3] = 1.01 * R  # scaled
    out["scaled"] = T
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, 1.0, -1.0])  # reflection, det −1
    out["reflection"] = T
    T = np.eye(4)
    T[3] = [0, 0, 1, 1]  # not an affine last row
    out["last row"] = T
    T = np.eye(4)
    T[0, 1] = 0.05  # sheared
    out["shear"] = T
    return out


@pytest.mark.parametrize("kind", list(_bad_rotations()))
def test_non_rigid_nominal_is_rejected(valid, kind):
    bad = _edit(valid, ["nominal", "T_a"], _bad_rotations()[kind].tolist())
    with pytest.raises(InputError, match=re.escape("nominal.T_a")):
        parse_measurements(bad)


def test_non_unit_axes_are_normalised(raw_robot, robot):
    scaled = copy.deepcopy(raw_robot)
    scaled["serial"]["joints"][0]["axis"] = [0.0, 0.0, 2.5]
    scaled["serial"]["joints"][4]["axis"] = [0.0, 0.0, -0.2]
    for rail in scaled["parallel"]["rails"]:
        rail["direction"] = (3.0 * np.array(rail["direction"])).tolist()
    r = parse_robot(scaled)
    np.testing.assert_allclose(r.serial.joints[0].axis, [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(r.serial.joints[4].axis, [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(r.parallel.rail_directions, axis=1), 1.0, atol=1e-15)
    # Same kinematics as the unit-axis description: a scaled axis is a direction, not a pitch.
    rng = np.random.default_rng(0)
    lim = robot.serial.limits
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(10, len(lim)))
    p = rng.uniform(*robot.parallel.stroke, size=(10, 3))
    np.testing.assert_allclose(r.serial.forward_kinematics(q), robot.serial.forward_kinematics(q), atol=1e-9)
    np.testing.assert_allclose(r.parallel.platform_position(p), robot.parallel.platform_position(p), atol=1e-9)


# ----------------------------------------------------------------------------- atomic writes


def test_write_json_atomic_writes_and_leaves_no_temp_files(tmp_path):
    path = tmp_path / "out.json"
    write_json_atomic(path, {"a": [1.5, 2]})
    write_json_atomic(path, {"a": [3]})  # overwrite through the same path
    assert json.loads(path.read_text()) == {"a": [3]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_write_json_atomic_refuses_non_finite(tmp_path, value):
    fresh, existing = tmp_path / "fresh.json", tmp_path / "existing.json"
    existing.write_text('{"keep": true}\n')
    for path in (fresh, existing):
        with pytest.raises(ValueError):
            write_json_atomic(path, {"x": [1.0, value]})
    assert not fresh.exists()
    assert existing.read_text() == '{"keep": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing.json"]


# ------------------------------------------------------------------ contract §7: orientation
def test_printed_face_defaults_to_minus_z_and_accepts_plus_z(raw_robot):
    assert parse_robot(raw_robot).printed_face == "-z"
    raw = copy.deepcopy(raw_robot)
    raw["pattern"]["printed_face"] = "+z"
    assert parse_robot(raw).printed_face == "+z"


@pytest.mark.parametrize("face", ["z", "+Z", "", None, 1, ["-z"]])
def test_bad_printed_face_is_one_clear_line(raw_robot, face):
    raw = copy.deepcopy(raw_robot)
    raw["pattern"]["printed_face"] = face
    with pytest.raises(InputError, match=r"^robot\.pattern\.printed_face: expected '-z' or '\+z'") as exc:
        parse_robot(raw)
    assert "\n" not in str(exc.value)


def test_half_turn_flag_is_parsed(valid):
    m = _edit(valid, ["poses", 1, "half_turn_ambiguous"], True)
    ms = parse_measurements(m)
    assert ms.poses[1].half_turn_ambiguous and not ms.poses[0].half_turn_ambiguous


@pytest.mark.parametrize("value", ["true", 1, None])
def test_half_turn_flag_must_be_a_boolean(valid, value):
    with pytest.raises(InputError, match=r"poses\[2\]\.half_turn_ambiguous: expected true or false"):
        parse_measurements(_edit(valid, ["poses", 2, "half_turn_ambiguous"], value))


def test_half_turn_flag_needs_ordered_points(valid):
    m = _edit(_edit(valid, ["poses", 0, "half_turn_ambiguous"], True), ["poses", 0, "ordered"], False)
    with pytest.raises(InputError, match=r"poses\[0\]\.half_turn_ambiguous: applies to ordered"):
        parse_measurements(m)
