"""ChArUco boards in the contract's files (§7): ``pattern.type`` and a pose's ``ids``."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.formats import parse_measurements, parse_robot
from calib_core.robot import pattern_grid
from calib_core.simulate import SimulationConfig, simulate

CHARUCO = {"type": "charuco", "dictionary": "DICT_5X5_100", "rows": 7, "cols": 10, "square_mm": 12, "marker_mm": 9}


@pytest.fixture(scope="module")
def charuco_robot(raw_robot) -> dict:
    return {**raw_robot, "pattern": dict(CHARUCO)}


@pytest.fixture(scope="module")
def partial(charuco_robot) -> dict:
    """A noise-free measurement file of the ChArUco robot, most poses partly covered (with ids)."""
    robot = parse_robot(charuco_robot)
    cfg = SimulationConfig(n_poses=6, seed=3, lateral_mm=0, depth_mm=0, occlusion=0.8)
    return simulate(robot, charuco_robot, cfg).measurements


def test_a_charuco_pattern_gives_its_inner_corners_centred_row_major(charuco_robot):
    robot = parse_robot(charuco_robot)
    assert robot.charuco is not None and robot.charuco.dictionary == "DICT_5X5_100"
    assert (robot.pattern_rows, robot.pattern_cols) == (6, 9)  # inner corners of 7 × 10 squares
    np.testing.assert_allclose(robot.pattern, pattern_grid(6, 9, 12.0))


def test_a_chessboard_is_still_the_default(raw_robot):
    robot = parse_robot(raw_robot)
    assert robot.charuco is None
    typed = parse_robot({**raw_robot, "pattern": {**raw_robot["pattern"], "type": "chessboard"}})
    np.testing.assert_array_equal(typed.pattern, robot.pattern)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"type": "aruco"}, "robot.pattern.type: expected one of 'chessboard', 'charuco', got 'aruco'"),
        ({"dictionary": "DICT_5X5_7"}, "robot.pattern: unknown ArUco dictionary 'DICT_5X5_7'"),
        ({"marker_mm": 12}, "robot.pattern: marker_mm (12) must be smaller than square_mm (12)"),
        ({"rows": 2}, "robot.pattern: rows: a ChArUco board needs an integer ≥ 3 squares"),
        ({"marker_mm": None}, "robot.pattern.marker_mm: missing"),
        ({"points": [[0, 0, 0]] * 54}, "robot.pattern.points: a ChArUco board's points follow from its squares"),
    ],
)
def test_bad_charuco_patterns_are_refused_in_one_line(charuco_robot, edit, message):
    pattern = {**CHARUCO, **edit}
    if edit.get("marker_mm", 0) is None:
        del pattern["marker_mm"]
    with pytest.raises(InputError) as info:
        parse_robot({**charuco_robot, "pattern": pattern})
    assert str(info.value).startswith(message), str(info.value)
    assert "\n" not in str(info.value)


def test_poses_with_ids_parse_and_keep_their_ids(partial):
    ms = parse_measurements(partial)
    with_ids = [p for p in ms.poses if p.ids is not None]
    assert with_ids, "the occlusion hid nothing: the fixture tests nothing"
    for p in with_ids:
        assert len(p.ids) == len(p.points_camera) < 54
        assert np.all(np.diff(p.ids) > 0)


def _bad(m: dict, pose: dict) -> dict:
    out = copy.deepcopy(m)
    out["poses"][0] = pose
    return out


def _pose_with_ids(m: dict) -> dict:
    return copy.deepcopy(next(p for p in m["poses"] if "ids" in p))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p["ids"].pop(), "ids for {n} rows of points_camera"),
        (lambda p: p["ids"].__setitem__(1, p["ids"][0]), "is given twice"),
        (lambda p: p["ids"].__setitem__(-1, 54), "id 54 is not a pattern point (the pattern has points 0…53)"),
        (lambda p: p["ids"].__setitem__(0, -1), "id -1 is not a pattern point"),
        (lambda p: p["ids"].__setitem__(0, 1.5), "expected a list of integer pattern point indices"),
        (lambda p: p.__setitem__("ids", "0,1,2"), "expected a list of integer pattern point indices"),
        (lambda p: p.__setitem__("ordered", False), 'leave out "ordered": false'),
    ],
)
def test_bad_ids_are_refused_in_one_line(partial, change, message):
    pose = _pose_with_ids(partial)
    n = len(pose["points_camera"])
    change(pose)
    with pytest.raises(InputError) as info:
        parse_measurements(_bad(partial, pose))
    assert str(info.value).startswith("poses[0].") and message.format(n=n) in str(info.value), str(info.value)


def test_ids_need_points(partial):
    pose = _pose_with_ids(partial)
    pose["T_camera_platform"] = np.eye(4).tolist()
    del pose["points_camera"]
    with pytest.raises(InputError, match=r"poses\[0\]\.ids: only a pose with 'points_camera' can carry ids"):
        parse_measurements(_bad(partial, pose))


def test_a_subset_without_ids_is_still_refused(partial):
    pose = _pose_with_ids(partial)
    del pose["ids"]
    with pytest.raises(InputError, match="give all of them in pattern order"):
        parse_measurements(_bad(partial, pose))


def test_the_schema_accepts_ids_and_charuco_patterns(partial, measurements_validator):
    assert not list(measurements_validator.iter_errors(partial))
