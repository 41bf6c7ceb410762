"""The vision commands of the real console script: ``measure``, ``remeasure``, ``stereo-calibrate``
and the chain ``simulate --images`` → ``remeasure`` → ``calibrate`` (contract §4, §5).

Bad input must exit non-zero with exactly one line on stderr, no traceback, and leave no file at
``-o`` (contract §5). The bad-input runs are independent subprocesses, started side by side.
"""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np
import pytest

from calib_core import se3
from calib_core.formats import default_robot

from .vision_support import N_CORNERS, assert_one_line_error, run_cli

BOARD = ["--rows", "6", "--cols", "9", "--square", "10"]


# ------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def chain(simulated):
    """remeasure the simulated set from its images with its stereo.yaml, then calibrate."""
    d = simulated["dir"]
    remeasure = run_cli(["remeasure", "M.json", "--stereo", "imgs/stereo.yaml", "-o", "R.json"], cwd=d)
    calibrate = run_cli(["calibrate", "R.json", "-o", "C.json", "-q"], cwd=d) if remeasure.returncode == 0 else None
    return d, remeasure, calibrate


def test_remeasure_measures_every_simulated_pose(chain, simulated, measurements_validator):
    d, remeasure, _ = chain
    assert remeasure.returncode == 0, remeasure.stderr
    assert "measured 20 of 20 poses" in remeasure.stderr
    data = json.loads((d / "R.json").read_text())
    measurements_validator.validate(data)
    truth = np.array(simulated["truth"]["T_camera_platform"])
    robot = default_robot()
    old = json.loads(simulated["measurements"].read_text())
    for k, (pose, T) in enumerate(zip(data["poses"], truth, strict=True)):
        pts = np.array(pose["points_camera"])
        assert pts.shape == (N_CORNERS, 3) and np.array(pose["points_covariance"]).shape == (N_CORNERS, 3, 3)
        # the image-based points, not the simulated ones (those carry 0.1/0.3 mm ray noise)
        assert not np.allclose(pts, old["poses"][k]["points_camera"])
        # in pattern order and accurate: poses are 1.0–1.8 m deep, depth σ ≤ 0.4 mm per corner
        assert np.linalg.norm(pts - robot.pattern_in_camera(T), axis=1).max() < 2.0, k
        assert pose["q_serial"] == old["poses"][k]["q_serial"] and pose["images"] == old["poses"][k]["images"]


def test_calibration_from_the_images_recovers_the_truth(chain, simulated):
    """T_a, T_b within 0.05 mm and 1e-4 rad of the truth; noise source 'covariances'.

    20 poses × 54 corners with ~0.1–0.4 mm depth noise each: the solver's own std is ≈ 0.002 mm
    and 2e-6–2e-5 rad per coordinate (measured errors: T_a 0.0015 mm / 2.3e-6 rad, T_b 0.004 mm /
    3.5e-5 rad, all within 2.5 std). The bounds leave room for the detector's bias, which the
    std does not know about; each twist coordinate must also lie within 4 of its std.
    """
    d, _, calibrate = chain
    assert calibrate is not None and calibrate.returncode == 0, calibrate and calibrate.stderr
    result = json.loads((d / "C.json").read_text())
    truth = simulated["truth"]
    assert result["noise"]["source"] == "covariances"
    assert result["converged"] is True and result["poses"] == 20
    for key in ("T_a", "T_b"):
        T, T0 = np.array(result[key]), np.array(truth[key])
        dt = np.linalg.norm(T[:3, 3] - T0[:3, 3])
        dr = np.linalg.norm(se3.log_se3(np.linalg.inv(T0) @ T)[3:])
        assert dt < 0.05 and dr < 1e-4, (key, dt, dr)
    for key in ("xi_a", "xi_b"):
        z = (np.array(result[key]) - np.array(truth[key])) / np.array(result["std"][key])
        assert np.abs(z).max() < 4.0, (key, np.round(z, 2))


# --------------------------------------------------------------------------- measure, good
@pytest.fixture(scope="module")
def bad_inputs(simulated, tmp_path_factory):
    """Files for the bad-input runs, and every run (measure, remeasure, stereo-calibrate)."""
    d = tmp_path_factory.mktemp("bad_inputs")
    src = simulated["images"]
    shutil.copy(src / "pose_000_left.png", d / "L.png")
    shutil.copy(src / "pose_000_right.png", d / "R.png")
    shutil.copy(simulated["stereo"], d / "stereo.yaml")
    left = cv2.imread(str(d / "L.png"), cv2.IMREAD_GRAYSCALE)
    (d / "text.png").write_text("this is not an image\n")
    cv2.imwrite(str(d / "small.png"), cv2.resize(left, (640, 480)))
    cv2.imwrite(str(d / "blank.png"), np.full_like(left, 100))
    (d / "picture.yaml").write_bytes(cv2.imencode(".png", left[:50, :50])[1].tobytes())  # a PNG, named .yaml

    fs_text = (d / "stereo.yaml").read_text()
    # stereo file without 'T': drop the key and its matrix block
    lines = fs_text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("T:"))
    end = next((i for i in range(start + 1, len(lines)) if lines[i] and not lines[i].startswith(" ")), len(lines))
    (d / "no_T.yaml").write_text("\n".join(lines[:start] + lines[end:]) + "\n")
    fs = cv2.FileStorage(str(d / "stereo.yaml"), cv2.FILE_STORAGE_READ)
    values = {k: fs.getNode(k).mat() for k in ("M1", "D1", "M2", "D2", "R", "T")}
    fs.release()
    values["M1"] = values["M1"].copy()
    values["M1"][0, 0] = np.nan
    out = cv2.FileStorage(str(d / "nan.yaml"), cv2.FILE_STORAGE_WRITE)
    out.write("image_width", 1280)
    out.write("image_height", 960)
    for k, v in values.items():
        out.write(k, v)
    out.release()

    # measurement files for remeasure: 3 poses of the simulated set, images copied next to them
    meas = json.loads(simulated["measurements"].read_text())
    meas["poses"] = meas["poses"][:3]
    for pose in meas["poses"]:
        for side in ("left", "right"):
            name = pose["images"][side].split("/")[-1]
            shutil.copy(src / name, d / name)
            pose["images"][side] = name

    def variant(name, **images):
        m = json.loads(json.dumps(meas))
        for i, pose in enumerate(m["poses"]):
            pose["images"].update(images.get(f"pose{i}", {}))
            pose["images"].update(images.get("all", {}))
        (d / name).write_text(json.dumps(m))
        return name

    good_meas = variant("good.json")
    text_meas = variant("text.json", pose1={"left": "text.png"})
    small_meas = variant("small.json", pose0={"right": "small.png"})
    blank_meas = variant("blank.json", all={"left": "blank.png", "right": "blank.png"})

    # folders for stereo-calibrate
    for name, files in {
        "cal_text": {"a_left.png": "text.png", "a_right.png": "R.png"},
        "cal_small": {
            "a_left.png": "small.png",
            "a_right.png": "small.png",
            "b_left.png": "L.png",
            "b_right.png": "R.png",
        },
        "cal_blank": {"a_left.png": "blank.png", "a_right.png": "blank.png"},
    }.items():
        (d / name).mkdir()
        for target, source in files.items():
            shutil.copy(d / source, d / name / target)

    def measure(stereo="stereo.yaml", left="L.png", right="R.png", board=BOARD):
        return ["measure", "--stereo", stereo, "--left", left, "--right", right, *board, "-o", "out.json"]

    def remeasure(meas_file, stereo="stereo.yaml"):
        return ["remeasure", meas_file, "--stereo", stereo, "-o", "out.json"]

    def stereo_calibrate(folder):
        return ["stereo-calibrate", folder, *BOARD, "-o", "out.yaml"]

    cases = {
        "measure: text file as --left": measure(left="text.png"),
        "measure: image of another size": measure(left="small.png"),
        "measure: no board (blank pair)": measure(left="blank.png", right="blank.png"),
        "measure: stereo file without T": measure(stereo="no_T.yaml"),
        "measure: stereo file with NaN": measure(stereo="nan.yaml"),
        "measure: stereo file is a PNG": measure(stereo="picture.yaml"),
        "measure: symmetric board": measure(board=["--rows", "6", "--cols", "8", "--square", "10"]),
        "measure: unknown printed face": [*measure(), "--printed-face", "z"],
        "remeasure: unknown printed face": [*remeasure(good_meas), "--printed-face", "front"],
        "stereo-calibrate: json folder missing": [*stereo_calibrate("cal_blank"), "--json", "nowhere/r.json"],
        "remeasure: text file as an image": remeasure(text_meas),
        "remeasure: image of another size": remeasure(small_meas),
        "remeasure: no board (blank pairs)": remeasure(blank_meas),
        "remeasure: stereo file without T": remeasure(good_meas, stereo="no_T.yaml"),
        "remeasure: stereo file with NaN": remeasure(good_meas, stereo="nan.yaml"),
        "stereo-calibrate: text file as an image": stereo_calibrate("cal_text"),
        "stereo-calibrate: images of different sizes": stereo_calibrate("cal_small"),
        "stereo-calibrate: no board (blank pair)": stereo_calibrate("cal_blank"),
        "stereo-calibrate: missing folder": stereo_calibrate("nowhere"),
    }
    runs = {}
    # Every case writes 'out.*': each runs in its own working folder linking to the shared inputs.
    for i, name in enumerate(cases):
        w = d / f"run{i:02d}"
        w.mkdir()
        for f in d.iterdir():
            if f.name.startswith("run"):
                continue
            (w / f.name).symlink_to(f, target_is_directory=f.is_dir())
        runs[name] = w
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {name: pool.submit(run_cli, args, runs[name]) for name, args in cases.items()}
        futures["measure: good pair"] = pool.submit(run_cli, measure(), d)
        (d / "no_refine").mkdir()
        for f in ("stereo.yaml", "L.png", "R.png"):
            (d / "no_refine" / f).symlink_to(d / f)
        futures["measure: --no-refine -o"] = pool.submit(run_cli, [*measure(), "--no-refine"], d / "no_refine")
        futures["measure: --no-refine, stdout"] = pool.submit(run_cli, measure()[:-2] + ["--no-refine"], d)
        procs = {name: f.result() for name, f in futures.items()}
    return d, runs, procs


BAD_CASES = [
    "measure: text file as --left",
    "measure: image of another size",
    "measure: no board (blank pair)",
    "measure: stereo file without T",
    "measure: stereo file with NaN",
    "measure: stereo file is a PNG",
    "measure: symmetric board",
    "measure: unknown printed face",
    "remeasure: unknown printed face",
    "stereo-calibrate: json folder missing",
    "remeasure: text file as an image",
    "remeasure: image of another size",
    "remeasure: no board (blank pairs)",
    "remeasure: stereo file without T",
    "remeasure: stereo file with NaN",
    "stereo-calibrate: text file as an image",
    "stereo-calibrate: images of different sizes",
    "stereo-calibrate: no board (blank pair)",
    "stereo-calibrate: missing folder",
]

EXPECTED_FRAGMENT = {
    "measure: text file as --left": "not an image",
    "measure: image of another size": "640×480",
    "measure: no board (blank pair)": "no chessboard",
    "measure: stereo file without T": "missing key 'T'",
    "measure: stereo file with NaN": "non-finite",
    "measure: stereo file is a PNG": "picture.yaml",
    "measure: symmetric board": "half turn",
    "measure: unknown printed face": "--printed-face",
    "remeasure: unknown printed face": "--printed-face",
    "stereo-calibrate: json folder missing": "nowhere",
    "remeasure: text file as an image": "not an image",
    "remeasure: image of another size": "640×480",
    "remeasure: no board (blank pairs)": "",
    "remeasure: stereo file without T": "missing key 'T'",
    "remeasure: stereo file with NaN": "non-finite",
    "stereo-calibrate: text file as an image": "not an image",
    "stereo-calibrate: images of different sizes": "640×480",
    "stereo-calibrate: no board (blank pair)": "at least 5",
    "stereo-calibrate: missing folder": "not a folder",
}


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_exits_with_one_line_and_no_output(bad_inputs, case):
    _, runs, procs = bad_inputs
    line = assert_one_line_error(procs[case], case)
    assert EXPECTED_FRAGMENT[case] in line, line
    leftovers = [p.name for p in runs[case].iterdir() if p.name.startswith("out")]
    assert not leftovers, f"{case}: output written: {leftovers}"


def test_measure_a_good_pair(bad_inputs, simulated, stereo):
    """measure on pose 0's pair: JSON with points_camera (54×3), T_camera_pattern (4×4) and
    points_covariance (54×3×3), in pattern order: every corner within 1 mm of the true corner
    of the same index (1.25 m deep: depth σ ≈ 0.15 mm; a wrong order is off by ≥ 10 mm)."""
    d, _, procs = bad_inputs
    proc = procs["measure: good pair"]
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    out = json.loads((d / "out.json").read_text())
    assert out["half_turn_ambiguous"] is False  # contract §7: the colours decided
    pts = np.array(out["points_camera"])
    T = np.array(out["T_camera_pattern"])
    cov = np.array(out["points_covariance"])
    assert pts.shape == (N_CORNERS, 3) and T.shape == (4, 4) and cov.shape == (N_CORNERS, 3, 3)
    T_true = np.array(simulated["truth"]["T_camera_platform"][0])
    X = default_robot().pattern_in_camera(T_true)
    assert np.linalg.norm(pts - X, axis=1).max() < 1.0
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.1
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])


def _strict_json(text: str):
    """JSON as RFC 8259 defines it: NaN and Infinity are not JSON (jq, JSON.parse refuse them)."""

    def refuse(constant):
        raise ValueError(f"{constant} is not valid JSON")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("where", ["-o", "stdout"])
def test_measure_without_refinement_writes_valid_json(bad_inputs, where):
    """``measure --no-refine``: exit 0 and valid JSON, to a file or to stdout. (There is no
    reprojection RMS without the refinement; it must not be written as NaN.)"""
    d, _, procs = bad_inputs
    proc = procs["measure: --no-refine -o" if where == "-o" else "measure: --no-refine, stdout"]
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    text = (d / "no_refine" / "out.json").read_text() if where == "-o" else proc.stdout
    out = _strict_json(text)
    assert np.array(out["points_camera"]).shape == (N_CORNERS, 3)
    assert np.array(out["T_camera_pattern"]).shape == (4, 4)
