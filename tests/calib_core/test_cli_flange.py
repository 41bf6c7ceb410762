"""``hybridcal simulate --robot generic`` and ``calibrate`` on flange poses (contract §8), run as
subprocesses like ``test_cli.py``: a valid run near the truth, and one line + a non-zero exit for
each kind of bad flange input."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from calib_core import se3

from .test_cli import _run, _run_all


@pytest.fixture(scope="module")
def generic(tmp_path_factory):
    d = tmp_path_factory.mktemp("generic")
    proc = _run(["simulate", "--robot", "generic", "-o", "G.json", "--poses", "25", "--seed", "2"], d)
    assert proc.returncode == 0, proc.stderr
    return d, json.loads((d / "G.json").read_text()), json.loads((d / "G.truth.json").read_text())


def _write(d, name: str, meas: dict) -> str:
    (d / name).write_text(json.dumps(meas))
    return name


def _bad_inputs(d, meas: dict) -> dict[str, tuple[list[str], object]]:
    cases = {}
    m = copy.deepcopy(meas)
    m["poses"][4]["T_base_flange"][0][0] *= 1.01  # not a rotation
    cases["not_rigid"] = ["calibrate", _write(d, "not_rigid.json", m)]
    text = json.dumps(meas)
    i = text.index('"T_base_flange": [[') + len('"T_base_flange": [[')
    (d / "nan.json").write_text(text[:i] + "NaN, " + text[i:].split(",", 1)[1])
    cases["nan"] = ["calibrate", "nan.json"]
    m = copy.deepcopy(meas)
    m["poses"][1] = {"q_serial": [0.0] * 5, "q_parallel": [10.0] * 3, "points_camera": m["poses"][1]["points_camera"]}
    cases["joint_in_pattern_only"] = ["calibrate", _write(d, "joints.json", m)]
    m = copy.deepcopy(meas)
    m["poses"] = m["poses"][:2]
    cases["too_few"] = ["calibrate", _write(d, "few.json", m)]
    m = copy.deepcopy(meas)
    G0 = np.asarray(m["poses"][0]["T_base_flange"])
    for k, p in enumerate(m["poses"]):  # every flange pose a turn of pose 0 about its own z axis
        p["T_base_flange"] = (G0 @ se3.exp_se3([0, 0, 0, 0, 0, 0.05 * k])).tolist()
    cases["one_axis"] = ["calibrate", _write(d, "one_axis.json", m)]
    return cases


@pytest.fixture(scope="module")
def runs(generic):
    d, meas, _ = generic
    jobs = {
        "ok": (["calibrate", "G.json", "-o", "R.json"], d),
        "off": (["calibrate", "G.json", "-o", "O.json", "--robot-noise", "off", "-q"], d),
    }
    jobs |= {name: (argv, d) for name, argv in _bad_inputs(d, meas).items()}
    return d, _run_all(jobs)


def test_simulate_generic_writes_flange_poses_and_the_truth(generic, measurements_validator):
    _, meas, truth = generic
    measurements_validator.validate(meas)
    assert set(meas["robot"]) == {"pattern"} and len(meas["poses"]) == 25
    assert all("T_base_flange" in p and "q_serial" not in p for p in meas["poses"])
    assert truth["noise"]["robot_translation_mm"] == 0.5
    assert truth["noise"]["robot_rotation_rad"] == pytest.approx(np.deg2rad(0.02), rel=1e-6)
    G = np.array([p["T_base_flange"] for p in meas["poses"]])
    rel = se3.log_so3(G[1:, :3, :3] @ np.swapaxes(G[:1, :3, :3], 1, 2))
    assert np.linalg.svd(rel, compute_uv=False)[1] > 0.1  # rotations about at least two axes


@pytest.mark.parametrize(("run", "out"), [("ok", "R.json"), ("off", "O.json")])
def test_calibrate_on_flange_poses_is_near_the_truth(runs, generic, result_validator, run, out):
    d, procs = runs
    proc = procs[run]
    assert proc.returncode == 0, proc.stderr
    result = json.loads((d / out).read_text())
    result_validator.validate(result)
    truth = generic[2]
    # 25 poses with 0.5 mm flange noise: T_a's translation to ~0.3 mm (σ); 2 mm is far outside.
    assert np.linalg.norm(np.asarray(result["T_a"])[:3, 3] - np.asarray(truth["T_a"])[:3, 3]) < 2.0
    assert np.linalg.norm(np.asarray(result["T_b"])[:3, 3] - np.asarray(truth["T_b"])[:3, 3]) < 2.0


def test_the_report_and_result_tell_the_robots_share(runs):
    d, procs = runs
    noise = json.loads((d / "R.json").read_text())["noise"]
    assert noise["robot_translation_mm"] == pytest.approx(0.5, rel=0.4)
    assert "is the robot's" in procs["ok"].stderr


@pytest.mark.parametrize(
    ("name", "code", "words"),
    [
        ("not_rigid", 2, ("poses[4].T_base_flange", "not a rigid transform")),
        ("nan", 2, ("NaN",)),
        ("joint_in_pattern_only", 2, ("poses[1]", "'T_base_flange' instead")),
        ("too_few", 2, ("at least 3",)),
        ("one_axis", 3, ("only rotates about one direction",)),
    ],
)
def test_bad_flange_input_is_one_line_and_a_non_zero_exit(runs, name, code, words):
    _, procs = runs
    proc = procs[name]
    assert proc.returncode == code, proc.stderr
    assert proc.stdout == "" and proc.stderr.count("\n") == 1 and proc.stderr.startswith("hybridcal: error: ")
    for w in words:
        assert w in proc.stderr, proc.stderr
