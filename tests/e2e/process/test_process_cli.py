"""``hybridcal serve`` and ``hybridcal token create`` refusing to start: one line, non-zero, no traceback.

The refusals are run together (each costs ~2 s of imports) by a module fixture; the tests then
read their outcomes.
"""

from __future__ import annotations

import socket
import subprocess
from concurrent.futures import ThreadPoolExecutor

import pytest

from calib_core.vision.camera import default_stereo_camera

from .process_support import HOST, free_port, run_cli


@pytest.fixture(scope="module")
def refusals(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, int]]:
    data = tmp_path_factory.mktemp("cli-data")
    stereo = data / "stereo.yaml"
    default_stereo_camera().save(stereo)
    no_port = str(data / "no-such-tty")  # a robot port that does not exist
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind((HOST, 0))
    taken.listen()
    busy = taken.getsockname()[1]
    serve = ["serve", "--data-dir", str(data)]
    jobs = {
        "port": ([*serve, "--sim", "--port", str(busy), "--viewer-port", str(free_port())], busy),
        "viewer_port": ([*serve, "--sim", "--port", str(free_port()), "--viewer-port", str(busy)], busy),
        "no_sim": ([*serve, "--port", str(free_port()), "--viewer-port", str(free_port())], 0),
        # Without --sim, one device missing at a time (the ports are free: the devices are judged).
        "no_robot": ([*serve, "--camera", "device:0", "--stereo", str(stereo)], 0),
        "no_camera": ([*serve, "--robot-serial", no_port], 0),
        "no_stereo": ([*serve, "--robot-serial", no_port, "--camera", "device:0"], 0),
        "robot_port": ([*serve, "--robot-serial", no_port, "--camera", "device:0", "--stereo", str(stereo)], 0),
        "sim_and_robot": ([*serve, "--sim", "--robot-serial", no_port], 0),
        "role": (["token", "create", "--role", "nonsense", "--data-dir", str(data)], 0),
    }
    try:
        with ThreadPoolExecutor(len(jobs)) as pool:
            futures = {k: pool.submit(run_cli, args, timeout=60) for k, (args, _) in jobs.items()}
            return {k: (f.result(), jobs[k][1]) for k, f in futures.items()}
    finally:
        taken.close()


def _one_clear_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert proc.stdout == ""
    return lines[0]


@pytest.mark.parametrize("flag", ["port", "viewer_port"])
def test_serve_refuses_a_port_in_use(refusals, flag):
    proc, port = refusals[flag]
    line = _one_clear_line(proc)
    assert str(port) in line and "in use" in line, line


def test_serve_without_sim_refuses_with_one_line(refusals):
    line = _one_clear_line(refusals["no_sim"][0])
    assert "--sim" in line, line
    assert "no robot: give --robot-serial PORT" in line and "no camera: give --camera SOURCE" in line, line


@pytest.mark.parametrize(
    ("case", "says", "not_said"),
    [
        ("no_robot", "no robot: give --robot-serial PORT", "no camera"),
        ("no_camera", "no camera: give --camera SOURCE", "no robot"),
        ("no_stereo", "no stereo calibration for the camera: give --stereo FILE", "no robot"),
        ("robot_port", "cannot open the robot's serial port", "no camera"),
    ],
)
def test_serve_without_sim_names_the_one_missing_device(refusals, case, says, not_said):
    line = _one_clear_line(refusals[case][0])
    assert says in line and not_said not in line, line
    if case == "robot_port":
        assert "no-such-tty" in line, line


def test_serve_refuses_sim_with_a_real_device(refusals):
    """Which robot moves is never a guess: --sim beside a real robot's port is refused."""
    line = _one_clear_line(refusals["sim_and_robot"][0])
    assert "--sim" in line and "--robot-serial" in line, line


def test_token_create_refuses_an_unknown_role(refusals):
    line = _one_clear_line(refusals["role"][0])
    assert "nonsense" in line and "surgeon" in line, line
