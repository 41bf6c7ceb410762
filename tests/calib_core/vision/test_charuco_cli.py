"""``hybridcal simulate / measure / remeasure / calibrate`` with a ChArUco board (contract §7), run
for real: a simulated data set with partly covered boards and images, measured back from its
images and calibrated against its truth; bad options end in one line."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from .vision_support import assert_one_line_error, run_cli

# 6 × 8 squares of 24 mm: the simulator's poses are 1.1–1.8 m away, where a marker of 18 mm is
# ≈ 3 px per bit (smaller markers are not decoded there); 35 inner corners.
BOARD = ["--board", "charuco", "--dictionary", "DICT_4X4_50", "--squares-x", "8", "--squares-y", "6",
         "--square", "24", "--marker", "18"]  # fmt: skip
N_CORNERS = 35


@pytest.fixture(scope="module")
def charuco_set(tmp_path_factory) -> dict:
    """``simulate --board charuco ... --occlusion 0.5 --images imgs``, then ``remeasure`` and ``calibrate``."""
    d = tmp_path_factory.mktemp("charuco")
    args = ["simulate", "-o", "M.json", "--poses", "14", "--seed", "2", "--images", "imgs", "--occlusion", "0.5"]
    sim = run_cli([*args, *BOARD], cwd=d)
    assert sim.returncode == 0, sim.stderr
    rem = run_cli(["remeasure", "M.json", "--stereo", "imgs/stereo.yaml", "-o", "R.json"], cwd=d)
    assert rem.returncode == 0, rem.stderr
    cal = run_cli(["calibrate", "R.json", "-o", "result.json", "-q"], cwd=d)
    assert cal.returncode == 0, cal.stderr
    return {"dir": d, "truth": json.loads((d / "M.truth.json").read_text())}


def test_simulate_writes_a_charuco_robot_and_partly_covered_poses(charuco_set, measurements_validator):
    m = json.loads((charuco_set["dir"] / "M.json").read_text())
    assert m["robot"]["pattern"] == {"type": "charuco", "dictionary": "DICT_4X4_50", "rows": 6, "cols": 8,
                                     "square_mm": 24.0, "marker_mm": 18.0}  # fmt: skip
    covered = [p for p in m["poses"] if "ids" in p]
    assert covered and all(len(p["ids"]) == len(p["points_camera"]) < N_CORNERS for p in covered)
    assert len(charuco_set["truth"]["occluders"]) == 14
    assert not list(measurements_validator.iter_errors(m))


def test_remeasured_corners_come_with_ids_and_match_the_truth(charuco_set):
    d, truth = charuco_set["dir"], charuco_set["truth"]
    m = json.loads((d / "R.json").read_text())
    pattern = _pattern()
    assert len(m["poses"]) >= 12  # a pair may fail, never silently
    covered = 0
    for pose in m["poses"]:
        ids = np.asarray(pose["ids"])
        covered += len(ids) < N_CORNERS
        k = _pose_index(pose)
        T = np.asarray(truth["T_camera_platform"][k])
        X = pattern[ids] @ T[:3, :3].T + T[:3, 3]
        err = np.linalg.norm(np.asarray(pose["points_camera"]) - X, axis=1)
        assert np.sqrt(np.mean(err**2)) < 1.0, (k, err.max())
    assert covered > 0, "no remeasured pose was partly covered"


def test_calibration_from_the_images_finds_the_truth(charuco_set):
    result = json.loads((charuco_set["dir"] / "result.json").read_text())
    for name in ("T_a", "T_b"):
        dt = np.linalg.norm(np.asarray(result[name])[:3, 3] - np.asarray(charuco_set["truth"][name])[:3, 3])
        assert dt < 1.0, (name, dt)


def test_measure_a_pair_with_the_charuco_options(charuco_set):
    d, truth = charuco_set["dir"], charuco_set["truth"]
    args = ["measure", "--stereo", "imgs/stereo.yaml", "--left", "imgs/pose_000_left.png",
            "--right", "imgs/pose_000_right.png", *BOARD, "-o", "one.json"]  # fmt: skip
    proc = run_cli(args, cwd=d)
    assert proc.returncode == 0, proc.stderr
    out = json.loads((d / "one.json").read_text())
    ids = np.asarray(out["ids"])
    assert len(ids) == len(out["points_camera"]) >= 6
    T = np.asarray(truth["T_camera_platform"][0])
    X = _pattern()[ids] @ T[:3, :3].T + T[:3, 3]
    assert np.abs(np.asarray(out["points_camera"]) - X).max() < 2.0


def _pattern() -> np.ndarray:
    from calib_core.robot import pattern_grid

    return pattern_grid(5, 7, 24.0)


def _pose_index(pose: dict) -> int:
    return int(pose["images"]["left"].split("_")[1])


PAIR = ["--stereo", "imgs/stereo.yaml", "--left", "imgs/pose_000_left.png", "--right", "imgs/pose_000_right.png"]


def _with(option: str, value: str) -> list[str]:
    out = list(BOARD)
    out[out.index(option) + 1] = value
    return out


BAD = {
    "unknown dictionary": (["measure", *PAIR, *_with("--dictionary", "DICT_3X3_9")], "unknown ArUco dictionary"),
    "marker not below square": (["measure", *PAIR, *_with("--marker", "24")], "must be smaller than square_mm"),
    "too few squares": (["measure", *PAIR, *_with("--squares-y", "2")], "rows: a ChArUco board needs"),
    "another board": (["measure", *PAIR, *_with("--dictionary", "DICT_6X6_250")], "no ChArUco markers"),
    "wrong square count": (["measure", *PAIR, *_with("--squares-x", "5")], "no chessboard corners between them"),
    "wrong square size": (["measure", *PAIR, *_with("--square", "20")], "the board's squares are not 20 mm"),
    "missing marker": (["measure", *PAIR, *BOARD[:-2]], "--board charuco needs --marker"),
    "rows with charuco": (["measure", *PAIR, *BOARD, "--rows", "6"], "a ChArUco board takes --squares-x"),
    "dictionary without board": (
        ["measure", *PAIR, "--rows", "6", "--cols", "9", "--square", "10", "--dictionary", "DICT_5X5_100"],
        "--dictionary describes a ChArUco board: add --board charuco",
    ),
    "occlusion on a chessboard": (["simulate", "-o", "X.json", "--occlusion", "0.5"], "add --board charuco"),
    "serve with a bad board": (
        ["serve", "--sim", "--port", "18799", "--viewer-port", "0", "--data-dir", "srv", *_with("--marker", "30")],
        "--board charuco: marker_mm (30.0) must be smaller than square_mm (24.0)",
    ),
}


@pytest.fixture(scope="module")
def bad_runs(charuco_set) -> dict:
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {k: pool.submit(run_cli, args, charuco_set["dir"]) for k, (args, _) in BAD.items()}
        return {k: f.result() for k, f in futures.items()}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_charuco_input_ends_in_one_line_and_writes_nothing(bad_runs, charuco_set, case):
    line = assert_one_line_error(bad_runs[case], case)
    assert BAD[case][1] in line, line
    assert bad_runs[case].returncode == 2
    assert bad_runs[case].stdout == ""
    assert not (charuco_set["dir"] / "X.json").exists() and not (charuco_set["dir"] / "srv").exists()
