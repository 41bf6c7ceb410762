"""Fixtures of the vision front end's tests: the simulator's stereo rig and one simulated data set."""

from __future__ import annotations

import json

import pytest

from calib_core.vision.camera import StereoCamera, default_stereo_camera

from .vision_support import run_cli


@pytest.fixture(scope="session")
def stereo() -> StereoCamera:
    """The simulator's rig: 1280×960, f 1800 px, 200 mm baseline, 0.5° toe-in, mild distortion."""
    return default_stereo_camera()


@pytest.fixture(scope="session")
def simulated(tmp_path_factory) -> dict:
    """``hybridcal simulate -o M.json --poses 20 --seed 5 --images imgs`` (the real CLI), run once.

    Shared by the end-to-end test, the CLI tests (good pairs with known truth) and the folder
    replay of the tracker.
    """
    d = tmp_path_factory.mktemp("simulated")
    proc = run_cli(["simulate", "-o", "M.json", "--poses", "20", "--seed", "5", "--images", "imgs"], cwd=d)
    assert proc.returncode == 0, proc.stderr
    return {
        "dir": d,
        "measurements": d / "M.json",
        "truth": json.loads((d / "M.truth.json").read_text()),
        "images": d / "imgs",
        "stereo": d / "imgs" / "stereo.yaml",
    }
