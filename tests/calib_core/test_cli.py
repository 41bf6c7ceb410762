"""The ``hybridcal`` console script (contract §5), run for real as a subprocess.

Each run costs ~1 s of interpreter start-up and imports, so the runs of a group are started
together (a few at a time) by module-scoped fixtures and the tests then inspect their outcomes.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from calib_core.formats import default_robot

_SCRIPT = Path(sys.executable).with_name("hybridcal")
HYBRIDCAL = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "calib_core.cli"]
ENV = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
WORKERS = (os.cpu_count() or 2) + 1


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*HYBRIDCAL, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120, check=False
    )


def _run_all(jobs: dict[str, tuple[list[str], Path]]) -> dict[str, subprocess.CompletedProcess]:
    with ThreadPoolExecutor(max_workers=WORKERS) as pool:
        futures = {name: pool.submit(_run, args, cwd) for name, (args, cwd) in jobs.items()}
        return {name: f.result() for name, f in futures.items()}


def _pose_error_mm(T: np.ndarray, T_true: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(T)[:3, 3] - np.asarray(T_true)[:3, 3]))


# ----------------------------------------------------------------------------- simulate + calibrate


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    proc = _run(["simulate", "-o", "X.json", "--poses", "30", "--seed", "3"], d)
    return d, proc


@pytest.fixture(scope="module")
def good_runs(sim):
    d, proc = sim
    assert proc.returncode == 0, proc.stderr
    jobs = {
        "file": (["calibrate", "X.json", "-o", "R.json"], d),
        "paper": (["calibrate", "X.json", "-o", "P.json", "--method", "paper"], d),
        "stdout": (["calibrate", "X.json"], d),
        "report": (["calibrate", "X.json", "-o", "R2.json", "--report", "report.txt"], d),
    }
    return d, _run_all(jobs)


def test_simulate_writes_measurements_and_truth(sim, measurements_validator):
    d, proc = sim
    assert proc.returncode == 0, proc.stderr
    meas = json.loads((d / "X.json").read_text())
    truth = json.loads((d / "X.truth.json").read_text())
    measurements_validator.validate(meas)
    assert len(meas["poses"]) == 30
    assert np.asarray(truth["T_a"]).shape == (4, 4) and np.asarray(truth["T_b"]).shape == (4, 4)
    assert proc.stdout == ""  # the files are the output; stdout stays clean


def test_simulate_seed_is_reproducible_and_matters(sim, tmp_path):
    d, _ = sim
    runs = _run_all(
        {
            "same": (["simulate", "-o", "A.json", "--poses", "30", "--seed", "3"], tmp_path),
            "other": (["simulate", "-o", "B.json", "--poses", "30", "--seed", "4"], tmp_path),
        }
    )
    assert all(p.returncode == 0 for p in runs.values())
    ref = json.loads((d / "X.json").read_text())
    assert json.loads((tmp_path / "A.json").read_text()) == ref
    assert json.loads((tmp_path / "B.json").read_text())["poses"] != ref["poses"]


@pytest.mark.parametrize(("run", "out", "method"), [("file", "R.json", "points-ml"), ("paper", "P.json", "paper")])
def test_calibrate_writes_a_valid_result_near_the_truth(good_runs, result_validator, run, out, method):
    d, runs = good_runs
    proc = runs[run]
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""  # with -o the result goes to the file only
    result = json.loads((d / out).read_text())
    result_validator.validate(result)
    assert result["method"] == method
    truth = json.loads((d / "X.truth.json").read_text())
    # From 0.1/0.3 mm corner noise points-ml finds T_a's translation to ~0.02 mm, so 0.5 mm is a
    # loose bound; the seed's unweighted method only to ~0.5 mm RMS, so it gets 1.5 mm (~3σ).
    # Both are two orders of magnitude below the nominal's ~150 mm error.
    assert _pose_error_mm(result["T_a"], truth["T_a"]) < (0.5 if method == "points-ml" else 1.5)
    assert "Eq. (11)" in proc.stderr  # the report goes to stderr


def test_calibrate_without_output_prints_result_to_stdout(good_runs, result_validator):
    d, runs = good_runs
    proc = runs["stdout"]
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)  # stdout is exactly one JSON document
    result_validator.validate(result)
    truth = json.loads((d / "X.truth.json").read_text())
    assert _pose_error_mm(result["T_a"], truth["T_a"]) < 0.5
    assert "Eq. (11)" in proc.stderr and "hybrid-calibration-result/1" not in proc.stderr


def test_calibrate_report_option_writes_the_report(good_runs, result_validator):
    d, runs = good_runs
    proc = runs["report"]
    assert proc.returncode == 0, proc.stderr
    result_validator.validate(json.loads((d / "R2.json").read_text()))
    report = (d / "report.txt").read_text()
    assert "Eq. (11)" in report and "Eq. (12)" in report
    assert proc.stderr == ""  # the report went to the file instead


# ----------------------------------------------------------------------------- bad input


@dataclass
class Case:
    """One failing invocation: how to build its input, and what its single stderr line must say."""

    name: str
    build: object  # (dir, valid measurement dict, truth dict, name) -> argv, writing the input file
    words: tuple[str, ...] = ()
    code: int = 2  # cli docstring: 2 bad input, 3 undetermined parameters
    sentinel: bool = False  # pre-write the -o file and check that it survives unchanged
    extra_args: list[str] = field(default_factory=list)
    output: bool = True  # pass -o R.json


def _write(d: Path, name: str, obj) -> str:
    (d / name).write_text(obj if isinstance(obj, str) else json.dumps(obj), encoding="utf-8")
    return name


def _edited(edit):
    """A case builder from an edit of a deep copy of the valid measurement dict."""

    def build(d: Path, base: dict, truth: dict, name: str) -> list[str]:
        m = copy.deepcopy(base)
        edit(m)
        return ["calibrate", _write(d, f"{name}.json", m)]

    return build


def _text(make_text):
    def build(d: Path, base: dict, truth: dict, name: str) -> list[str]:
        return ["calibrate", _write(d, f"{name}.json", make_text(json.dumps(base)))]

    return build


def _literal(literal: str):
    """The valid file's text with its first joint value replaced by a JSON literal (NaN, ...)."""

    def build(d: Path, base: dict, truth: dict, name: str) -> list[str]:
        text = json.dumps(base)
        needle = json.dumps(base["poses"][0]["q_serial"][0])
        assert needle in text
        return ["calibrate", _write(d, f"{name}.json", text.replace(needle, literal, 1))]

    return build


def _fixed_arm(m: dict, truth: dict) -> None:
    """The serial arm never moves; corners recomputed from the truth for the new joint values."""
    robot = default_robot()
    T_a, T_b = np.asarray(truth["T_a"]), np.asarray(truth["T_b"])
    q0 = m["poses"][0]["q_serial"]
    for p in m["poses"]:
        p["q_serial"] = list(q0)
        T = robot.forward(np.array(q0), np.array(p["q_parallel"]), T_a, T_b)
        p["points_camera"] = robot.pattern_in_camera(T).tolist()


def _fixed_triglide_ambiguous(m: dict) -> None:
    """Every pose ambiguous, no nominal, and the triglide at one place (each pose's corners moved
    by the platform's change of position, in its own fitted frame): reversing every pose is then
    absorbed by a half turn of T_b, so the orders cannot be decided."""
    from calib_core.formats import parse_robot
    from calib_core.registration import umeyama

    robot = parse_robot(m["robot"])
    q0 = m["poses"][0]["q_parallel"]
    P_new = robot.parallel.platform_position(np.asarray(q0))
    for pose in m["poses"]:
        P_old = robot.parallel.platform_position(np.asarray(pose["q_parallel"]))
        Y = np.asarray(pose["points_camera"])
        R = umeyama(robot.pattern, Y)[:3, :3]
        pose["points_camera"] = (Y + R @ (P_new - P_old)).tolist()
        pose["q_parallel"] = q0
        pose["half_turn_ambiguous"] = True
    m.pop("nominal", None)


def _mirrored(m: dict) -> None:
    rows, cols = m["robot"]["pattern"]["rows"], m["robot"]["pattern"]["cols"]
    perm = np.arange(rows * cols).reshape(rows, cols)[:, ::-1].ravel()
    for pose in m["poses"]:
        pose["points_camera"] = np.asarray(pose["points_camera"])[perm].tolist()


def _fixed_arm_file(d: Path, base: dict, truth: dict, name: str) -> list[str]:
    m = copy.deepcopy(base)
    _fixed_arm(m, truth)
    return ["calibrate", _write(d, f"{name}.json", m)]


def _pose_3x4(m: dict) -> None:
    del m["poses"][3]["points_camera"]
    m["poses"][3]["T_camera_platform"] = np.eye(4)[:3].tolist()


def _set(path: list, value):
    def edit(m):
        obj = m
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = value

    return edit


def _delete(path: list):
    def edit(m):
        obj = m
        for k in path[:-1]:
            obj = obj[k]
        del obj[path[-1]]

    return edit


def _raw_bytes(data: bytes):
    def build(d: Path, base: dict, truth: dict, name: str) -> list[str]:
        (d / f"{name}.json").write_bytes(data)
        return ["calibrate", f"{name}.json"]

    return build


def _directory(d: Path, base: dict, truth: dict, name: str) -> list[str]:
    (d / f"{name}.json").mkdir()
    return ["calibrate", f"{name}.json"]


def _valid(d: Path, base: dict, truth: dict, name: str) -> list[str]:
    return ["calibrate", _write(d, f"{name}.json", base)]


CASES = [
    Case("missing_file", lambda d, b, t, n: ["calibrate", "nowhere.json"], ("nowhere.json",)),
    Case("directory", _directory, ("directory.json",)),
    Case("invalid_utf8", _raw_bytes(b'{"format": "\xff\xfe\xfa"}'), ("invalid_utf8.json",)),
    Case("not_json", _text(lambda t: t[: len(t) // 2]), ("JSON",)),
    Case("json_list", _text(lambda t: "[1, 2, 3]"), ("object",)),
    Case("wrong_format", _edited(_set(["format"], "hybrid-calibration-measurements/2")), ("format",)),
    Case("missing_q_parallel", _edited(_delete(["poses", 0, "q_parallel"])), ("poses[0].q_parallel",)),
    Case("missing_serial", _edited(_delete(["robot", "serial"])), ("robot.serial",)),
    Case("q_serial_4_values", _edited(_set(["poses", 1, "q_serial"], [0.1, 0.2, 0.3, 0.4])), ("poses[1].q_serial",)),
    Case(
        "points_2_columns",
        _edited(lambda m: m["poses"][2].update(points_camera=[p[:2] for p in m["poses"][2]["points_camera"]])),
        ("poses[2].points_camera",),
    ),
    Case("T_3x4", _edited(_pose_3x4), ("poses[3].T_camera_platform",)),
    Case("nan", _literal("NaN"), ("NaN",), sentinel=True),
    Case("infinity", _literal("-Infinity"), ("Infinity",)),
    Case("two_poses", _edited(lambda m: m.update(poses=m["poses"][:2])), ("poses", "3")),
    Case("joint_limit", _edited(_set(["poses", 4, "q_serial", 1], 3.0)), ("poses[4]", "shoulder"), sentinel=True),
    Case("stroke", _edited(_set(["poses", 5, "q_parallel", 2], 75.0)), ("poses[5].q_parallel", "stroke")),
    Case("triglide_unreachable", _edited(_set(["robot", "parallel", "limb_lengths"], [10, 10, 10])), ("assemble",)),
    Case("rank_deficient", _fixed_arm_file, ("never rotates",), code=3, sentinel=True),
    Case("unknown_method", _valid, ("--method",), extra_args=["--method", "newton"]),
    Case("robust_with_paper", _valid, ("points-ml",), extra_args=["--method", "paper", "--robust", "huber"]),
    Case("units_not_object", _edited(_set(["units"], "mm")), ("units",)),  # more such in test_formats
    # Contract §7: the printed face and the half-turn flag.
    Case("printed_face", _edited(_set(["robot", "pattern", "printed_face"], "z")), ("robot.pattern.printed_face",)),
    Case(
        "half_turn_not_bool", _edited(_set(["poses", 2, "half_turn_ambiguous"], 1)), ("poses[2].half_turn_ambiguous",)
    ),
    Case("half_turn_all_undecidable", _edited(_fixed_triglide_ambiguous), ("half turn",), code=3, sentinel=True),
    Case("mirrored_face", _edited(_mirrored), ("printed_face",), sentinel=True),
    Case("output_folder_missing", _valid, ("missing_folder",), extra_args=["-o", "missing_folder/R.json"]),
    # The result must not be written (nor printed) when the run fails afterwards on the report.
    Case("report_unwritable", _valid, ("report",), extra_args=["--report", "missing_folder/report.txt"]),
    Case(
        "report_unwritable_stdout",
        _valid,
        ("report",),
        extra_args=["--report", "missing_folder/report.txt"],
        output=False,
    ),
]
SENTINEL = '{"sentinel": "an earlier result"}\n'


def test_calibrate_resolves_ambiguous_poses(sim, tmp_path, result_validator):
    """A file whose poses are all flagged ambiguous, a random third of them reversed: exit 0, the
    same T_a, T_b as the original, and ``poses_reversed`` naming exactly the reversed ones."""
    d0, proc = sim
    assert proc.returncode == 0, proc.stderr
    base = json.loads((d0 / "X.json").read_text())
    rng = np.random.default_rng(9)
    flipped = sorted(int(i) for i in rng.choice(len(base["poses"]), size=10, replace=False))
    for i, pose in enumerate(base["poses"]):
        pose["half_turn_ambiguous"] = True
        if i in flipped:
            pose["points_camera"] = pose["points_camera"][::-1]
    (tmp_path / "A.json").write_text(json.dumps(base))
    runs = _run_all(
        {
            "a": (["calibrate", "A.json", "-o", "RA.json", "-q"], tmp_path),
            "ref": (["calibrate", str(d0 / "X.json"), "-o", "R0.json", "-q"], tmp_path),
        }
    )
    assert all(r.returncode == 0 for r in runs.values()), {k: r.stderr for k, r in runs.items()}
    got, ref = (json.loads((tmp_path / n).read_text()) for n in ("RA.json", "R0.json"))
    result_validator.validate(got)
    assert got["poses_reversed"] == flipped and ref["poses_reversed"] == []
    assert np.allclose(got["xi_a"], ref["xi_a"], atol=1e-6) and np.allclose(got["xi_b"], ref["xi_b"], atol=1e-6)


@pytest.fixture(scope="module")
def bad_runs(sim, tmp_path_factory):
    d0, proc = sim
    assert proc.returncode == 0, proc.stderr
    base = json.loads((d0 / "X.json").read_text())
    truth = json.loads((d0 / "X.truth.json").read_text())
    jobs, dirs = {}, {}
    for case in CASES:
        d = tmp_path_factory.mktemp(case.name)
        argv = case.build(d, base, truth, case.name)
        out = ["-o", "R.json"] if case.output and "-o" not in case.extra_args else []
        if case.sentinel:
            (d / "R.json").write_text(SENTINEL)
        jobs[case.name] = ([*argv, *out, *case.extra_args], d)
        dirs[case.name] = d
    runs = _run_all(jobs)
    return {name: (runs[name], dirs[name]) for name in runs}


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_fails_with_one_line(bad_runs, case):
    proc, d = bad_runs[case.name]
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert proc.returncode == case.code, (proc.returncode, proc.stderr)
    for word in case.words:
        assert word in lines[0], lines[0]
    assert proc.stdout == ""  # never a result on stdout
    if case.sentinel:
        assert (d / "R.json").read_text() == SENTINEL  # an earlier result survives a failed run
    else:
        assert not (d / "R.json").exists()
    leftovers = [p.name for p in d.iterdir() if p.name.startswith(".")]
    assert leftovers == []  # no temporary files either
