"""``hybridcal register`` (contract §9). The good runs are real subprocesses (started together, as
tests/calib_core/test_cli.py does: each costs a few seconds of start-up and imports on a busy
machine); the refusals call ``calib_core.cli.main`` in-process (the same code after ``argv``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from calib_core.anatomy.paired import transform_points
from calib_core.cli import main

ROOT = Path(__file__).resolve().parents[3]
CMD = [sys.executable, "-m", "calib_core.cli", "register"]
ENV = {
    **os.environ,
    "PYTHONPATH": str(ROOT),
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "PYTHONWARNINGS": "ignore",
}


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=120, check=False)


def _points(d: Path, name: str, points, **extra) -> str:
    (d / name).write_text(json.dumps({"points": np.asarray(points).tolist(), **extra}))
    return name


BASE = ["--model-fiducials", "model.json", "--measured-fiducials", "cam.json"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, patient):
    d = tmp_path_factory.mktemp("register")
    rng = np.random.default_rng(31)
    X, T0 = patient.fiducials_model, patient.T_camera_model
    Y0 = patient.fiducials_camera
    C = patient.stereo_covariances(Y0, 0.08, 4.0)
    Y = patient.noisy(Y0, C, rng)
    names = [f"screw {i + 1}" for i in range(len(X))]
    _points(d, "model.json", X, names=names)
    _points(d, "cam.json", Y)
    _points(d, "cam_cov.json", Y, covariances=C.tolist())
    _points(d, "targets.json", list(patient.targets_model.values()), names=list(patient.targets_model))
    S = transform_points(T0, patient.surface_points_model(200, rng)) + rng.normal(scale=0.15, size=(200, 3))
    _points(d, "surface.json", S)
    patient.mesh.export(d / "bone.stl")
    _points(d, "two.json", X[:2])
    _points(d, "cam5.json", Y[:5])
    _points(d, "line.json", [[0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0], [40, 0, 0], [50, 0, 0]])
    (d / "nan.json").write_text('{"points": [[0, 0, NaN], [1, 2, 3], [4, 5, 6]]}')
    (d / "broken.stl").write_bytes(b"solid broken\nfacet normal 0 0\n")
    jobs = {
        "paired": [*BASE, "--targets", "targets.json", "--fle-mm", "0.25", "-o", "paired.json"],
        "weighted": ["--model-fiducials", "model.json", "--measured-fiducials", "cam_cov.json"],
        "surface": [*BASE, "--mesh", "bone.stl", "--surface-points", "surface.json", "--targets", "targets.json"]
        + ["-o", "surface_out.json"],
    }
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {k: pool.submit(_run, v, d) for k, v in jobs.items()}
        return d, {k: f.result() for k, f in futures.items()}


def test_paired_result_file(runs, patient):
    d, r = runs
    assert r["paired"].returncode == 0, r["paired"].stderr
    out = json.loads((d / "paired.json").read_text())
    assert out["format"] == "hybrid-registration-result/1" and out["method"] == "paired"
    for key in ("T_camera_model", "fre_mm", "residuals_mm", "fle_mm", "predicted_tre_mm", "n_fiducials"):
        assert key in out
    assert "surface" not in out
    assert out["n_fiducials"] == 6 and len(out["residuals_mm"]) == 6 and out["fle_mm"] == 0.25
    assert set(out["predicted_tre_mm"]) == set(patient.targets_model)
    assert out["fiducial_names"][0] == "screw 1"
    T = np.asarray(out["T_camera_model"])
    assert np.linalg.norm(T[:3, 3] - patient.T_camera_model[:3, 3]) < 2.0
    assert "far outside the fiducials" in r["paired"].stderr  # the far target's warning, on stderr too


def test_weighted_with_covariances_to_stdout(runs):
    _, r = runs
    assert r["weighted"].returncode == 0, r["weighted"].stderr
    out = json.loads(r["weighted"].stdout)
    assert out["weighted"] is True and out["fle_source"] == "covariance" and out["predicted_tre_mm"] == {}


def test_surface_result(runs, patient):
    d, r = runs
    assert r["surface"].returncode == 0, r["surface"].stderr
    out = json.loads((d / "surface_out.json").read_text())
    assert out["method"] == "paired+surface"
    assert out["surface"]["n_points"] == 200 and out["surface"]["max_mm"] >= out["surface"]["rms_mm"] > 0
    T = np.asarray(out["T_camera_model"])
    far = patient.targets_model["far"]
    assert np.linalg.norm(transform_points(T, far[None]) - transform_points(patient.T_camera_model, far[None])) < 1.0


def test_fle_from_fre_in_process(runs, capsys, monkeypatch):
    d, _ = runs
    monkeypatch.chdir(d)
    assert main(["register", *BASE]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fle_source"] == "fre" and out["fle_mm"] > out["fre_mm"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--model-fiducials", "two.json", "--measured-fiducials", "two.json"], "at least 3"),
        (["--model-fiducials", "model.json", "--measured-fiducials", "cam5.json"], "pair by index"),
        (["--model-fiducials", "line.json", "--measured-fiducials", "line.json"], "collinear"),
        (["--model-fiducials", "nan.json", "--measured-fiducials", "nan.json"], "not a finite number"),
        ([*BASE, "--mesh", "broken.stl", "--surface-points", "surface.json"], "broken.stl"),
        ([*BASE, "--mesh", "absent.stl", "--surface-points", "surface.json"], "no such file"),
        ([*BASE, "--mesh", "bone.stl"], "go together"),
        ([*BASE, "--fle-mm", "-1"], "positive"),
    ],
)
def test_refused_with_one_line_and_no_file(runs, capsys, monkeypatch, args, message):
    d, _ = runs
    monkeypatch.chdir(d)
    assert main(["register", *args, "-o", "refused.json"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hybridcal: error:") and message in lines[0], lines
    assert not (d / "refused.json").exists() and not list(d.glob(".refused*"))
