"""The motion tab in a real browser on the real service (``--sim``, stepped clock): a task planned
from a path file and run to its end in ``active`` through the page, with the tracking error the
service measured shown and plotted; teleoperation in ``tele_surgical`` through the page's
hold-to-move pad and the keyboard, the commanded position moving while the deadman is held and
held when it is released.

The service here runs on the simulator's stepped clock (``HYBRIDCAL_CLOCK=stepped``): robot,
camera, tracking and supervisor advance together, so a busy machine slows the simulation instead
of making the tracked pose stale and holding the task. It is this module's own (the package's
service runs on real time for the other tests) and the calibration in force is put there over
REST (simulated poses, solve, activate), as the guided calibration test does through the page.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator

import numpy as np
import pytest

from calib_core.formats import default_robot, default_robot_description
from calib_core.simulate import SimulationConfig, simulate

from .browser_support import LiveService, shot, start_service, wait_tracking_settled

RUN_TIMEOUT_MS = 60_000  # a task of a few mm at a few mm/s, with its placing and approach


@pytest.fixture(scope="module")
def stepped_service(browser, tmp_path_factory) -> Iterator[LiveService]:
    """``serve --sim`` on the stepped clock, with a calibration in force (technician over REST)."""
    data_dir = tmp_path_factory.mktemp("motion-service")
    env = {"HYBRIDCAL_CLOCK": "stepped", "HYBRIDCAL_STEPPED_SPEEDUP": "4"}
    svc = start_service(data_dir, log=data_dir / "server.log", env=env)
    try:
        data = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=12, seed=8))
        with svc.api("technician") as api:
            sid = api.post("/calibrations").json()["id"]
            for pose in data.measurements["poses"]:
                assert api.post(f"/calibrations/{sid}/poses", json=pose).status_code == 201
            assert api.post(f"/calibrations/{sid}/solve").status_code == 200
            r = api.post(f"/calibrations/{sid}/activate")
            assert r.status_code == 200, r.text
        wait_tracking_settled(svc)
        yield svc
    finally:
        svc.server.kill_group()


def _sign_in(page, svc: LiveService, role: str, expect) -> None:
    page.goto(f"{svc.url}/")
    page.fill("#token", svc.tokens[role])
    page.click("#signin")
    expect(page.locator("#who")).to_contain_text(f"Signed in as {role}")
    expect(page.locator("#live")).to_have_text("live")  # the event stream is connected


def _real_errors(errors: list[str]) -> list[str]:
    """Console errors but the browser's own line for a refusal the page shows (409, 422)."""
    return [e for e in errors if not re.search(r"Failed to load resource: .* status of (404|409|422)", e)]


def _file(name: str, text: str) -> dict:
    return {"name": name, "mimeType": "text/plain", "buffer": text.encode()}


def _standby(svc: LiveService) -> None:
    with svc.api("admin") as api:
        m = api.get("/mode").json()["mode"]
        if m == "tele_surgical":
            api.post("/mode/release")
        elif m == "fault":
            api.post("/mode/reset")
        elif m != "standby":
            api.post("/mode", json={"target": "standby"})
        api.post("/alarms/acknowledge")


def test_path_files_are_read_or_refused_with_their_reason(stepped_service, page, expect, console_errors):
    _sign_in(page, stepped_service, "surgeon", expect)
    page.click(".tab[data-tab='motion']")
    expect(page.locator("#task-plan")).to_be_disabled()  # no path yet
    with stepped_service.api("surgeon") as api:
        targets = api.get("/sim/patient").json()["targets"]
    expect(page.locator("#task-target option")).to_have_text(list(targets))  # for a line on the model
    page.set_input_files("#task-file", _file("line.csv", "x,y,z\n0,0,300\n3,4,300\n# a comment\n3,4,310\n"))
    expect(page.locator("#task-path-info")).to_contain_text("line.csv: 3 points, 15.0 mm, camera frame")
    expect(page.locator("#task-plan")).to_be_enabled()
    page.set_input_files(
        "#task-file", _file("p.json", json.dumps({"frame": "model", "points": [[0, 0, 0], [0, 0, 5]]}))
    )
    expect(page.locator("#task-path-info")).to_contain_text("p.json: 2 points, 5.0 mm, model frame")
    page.set_input_files("#task-file", _file("bad.csv", "1,2,3\n4,5\n"))
    expect(page.locator("#notice")).to_contain_text("bad.csv: line 2 is not three numbers")
    expect(page.locator("#task-path-info")).to_have_text("no path loaded")
    page.set_input_files("#task-file", _file("one.json", '{"frame": "camera", "points": [[0, 0, 0]]}'))
    expect(page.locator("#notice")).to_contain_text("one.json: a path needs 2 to 5000 points, got 1")
    # A drilling line on the model: from 10 mm out along the direction to the target (model frame).
    name, target = next(iter(targets.items()))
    page.select_option("#task-target", name)
    page.fill("#task-dir", "0, 0, 2")
    page.fill("#task-length", "10")
    page.click("#task-from-model")
    entry = ", ".join(f"{v:.1f}" for v in (target[0], target[1], target[2] + 10))
    expect(page.locator("#task-path-info")).to_contain_text(
        f"line to {name}: 2 points, 10.0 mm, model frame (from {entry}"
    )
    assert not _real_errors(console_errors), console_errors
