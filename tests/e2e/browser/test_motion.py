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
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
from pyigtl import PointMessage

from app.motion.tasks import TRACE_SAMPLES
from calib_core.formats import default_robot, default_robot_description
from calib_core.simulate import SimulationConfig, simulate
from tests.app.igtl.igtl_support import RecordingClient
from tests.e2e.process.process_support import free_port

from .browser_support import LiveService, shot, start_service, wait_tracking_settled

RUN_TIMEOUT_MS = 60_000  # a task of a few mm at a few mm/s, with its placing and approach
PATH_STEP_MM = (0.0, 0.0, 6.0)  # the task's line from the tool (camera frame)
SPEED_MM_S = 3.0


#: Never faster than real time (speed-up 1): the teleop watchdog's 200 ms are then at least 200 real ms, and a
#: page whose timer is late on a loaded machine is not held for what 50 real ms would be at 4x.
STEPPED_ENV = {"HYBRIDCAL_CLOCK": "stepped", "HYBRIDCAL_STEPPED_SPEEDUP": "1"}


def put_calibration_in_force(svc: LiveService) -> None:
    """A calibration in force, as a technician over REST: 12 simulated poses, solve, activate."""
    data = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=12, seed=8))
    with svc.api("technician") as api:
        sid = api.post("/calibrations").json()["id"]
        for pose in data.measurements["poses"]:
            assert api.post(f"/calibrations/{sid}/poses", json=pose).status_code == 201
        assert api.post(f"/calibrations/{sid}/solve").status_code == 200
        r = api.post(f"/calibrations/{sid}/activate")
        assert r.status_code == 200, r.text
    wait_tracking_settled(svc)


@pytest.fixture(scope="module")
def stepped_service(browser, tmp_path_factory) -> Iterator[LiveService]:
    """``serve --sim`` on the stepped clock, with a calibration in force (technician over REST)."""
    data_dir = tmp_path_factory.mktemp("motion-service")
    igtl_port = free_port()  # the OpenIGTLink bridge too: a proposal from 3D Slicer shows in the motion tab
    svc = start_service(
        data_dir, log=data_dir / "server.log", env=STEPPED_ENV | {"HYBRIDCAL_IGTL_PORT": str(igtl_port)}
    )
    svc.igtl_port = igtl_port
    try:
        put_calibration_in_force(svc)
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
    # No registration is in force here: the model-frame task is refused (409) with the reason, in place.
    page.click("#task-plan")
    expect(page.locator("#task-plan-status")).to_contain_text("cannot be planned (HTTP 409)")
    expect(page.locator("#task-plan-status")).to_contain_text("registration")
    assert not _real_errors(console_errors), console_errors


#: A connected gamepad with its first button pressed, sticks at rest, as navigator.getGamepads() gives it.
FAKE_GAMEPAD = """() => {
  window.__pad = {id: 'test pad', connected: true, buttons: [{pressed: true}], axes: [0, 0, 0, 0]};
  navigator.getGamepads = () => [window.__pad];
}"""

#: The page's message count (the #teleop-sent line) and its clock, ms.
SENT_AND_NOW = "() => [parseInt(document.querySelector('#teleop-sent').textContent), performance.now()]"


MOVED_X = "x0 => parseFloat(document.querySelector('#teleop-commanded').textContent) > x0 + 1.0"


def _through_latches(page, expect, wait, *, press, release, what: str, attempts: int = 3) -> int:
    """``wait()`` (it raises when its condition does not come), pressing the deadman again where
    it timed out because the hold latched; the re-presses it took.

    A shared machine can stall the page or the service past the 200 ms watchdog: the hold then
    latches, as it must, and, like the surgeon, the test releases and presses again (at most
    ``attempts`` times, and only for the watchdog's reason). The latch itself is tested on
    stepped time in tests/app/motion/test_controller.py; here the page's driving is."""
    for attempt in range(attempts):
        try:
            wait()
            return attempt
        except (PlaywrightTimeoutError, AssertionError):
            hold = page.locator("#teleop-hold").text_content() or ""
            if "no teleop message" not in hold:
                raise
            release()
            expect(page.locator("#teleop-engaged")).to_contain_text("not engaged")
            press()
    raise AssertionError(f"{what} in {attempts} engagements")


def _until_moved(page, expect, x0: float, *, press, release) -> int:
    """Wait for the commanded x to pass ``x0`` + 1 mm, engaged; the re-engages it took."""

    def moved() -> None:
        expect(page.locator("#teleop-engaged")).to_contain_text("ENGAGED")
        page.wait_for_function(MOVED_X, arg=x0, polling=100, timeout=15_000)

    what = f"the commanded x never passed {x0 + 1.0:.2f} mm"
    return _through_latches(page, expect, moved, press=press, release=release, what=what)


def _engage(page, expect, *, press, release) -> int:
    """Press the deadman until the page says ENGAGED; the re-presses it took."""
    press()
    engaged = lambda: expect(page.locator("#teleop-engaged")).to_contain_text("ENGAGED", timeout=10_000)  # noqa: E731
    return _through_latches(page, expect, engaged, press=press, release=release, what="the deadman never engaged")


def _tool(svc: LiveService) -> np.ndarray:
    with svc.api("observer") as api:
        return np.asarray(api.get("/tool").json()["position_mm"], dtype=float)


def _numbers(text: str) -> list[float]:
    return [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", text)]


def test_a_task_planned_and_run_through_the_page_reaches_done_with_its_tracking_error(
    stepped_service, page, expect, console_errors
):
    svc = stepped_service
    _standby(svc)
    _sign_in(page, svc, "surgeon", expect)
    page.click(".tab[data-tab='motion']")
    # Refusals are shown with the service's reason: out of reach (422).
    far = _tool(svc) + [3000.0, 0.0, 0.0]
    page.set_input_files(
        "#task-file", _file("far.json", json.dumps({"frame": "camera", "points": [far.tolist(), (far + 5).tolist()]}))
    )
    page.click("#task-plan")
    expect(page.locator("#task-plan-status")).to_contain_text("cannot be planned (HTTP 422)")

    # A short line from where the tool is (camera frame), as a CSV file.
    start = _tool(svc)
    line = [start + f * np.array(PATH_STEP_MM) for f in np.linspace(0.0, 1.0, 5)]
    csv = "x,y,z\n" + "\n".join(",".join(f"{v:.3f}" for v in p) for p in line)
    page.set_input_files("#task-file", _file("line.csv", csv))
    page.fill("#task-speed", str(SPEED_MM_S))
    page.fill("#task-name", "browser line")
    page.click("#task-plan")
    expect(page.locator("#task-plan-status")).to_contain_text("planned:", timeout=RUN_TIMEOUT_MS)
    tid = int(re.search(r"Task (\d+) planned", page.locator("#task-plan-status").text_content()).group(1))
    # Start outside active is refused with the reason (409), shown.
    page.click("#task-start")
    expect(page.locator("#task-run-status")).to_contain_text("start refused")
    page.locator(".mode-req[data-target='active']").click()
    expect(page.locator("#banner")).to_have_class("active")
    page.click("#task-start")
    expect(page.locator("#task-state")).to_contain_text("done", timeout=RUN_TIMEOUT_MS)
    expect(page.locator("#task-progress")).to_have_text("100 %")
    with svc.api("surgeon") as api:
        task = api.get(f"/tasks/{tid}").json()
    e = task["tracking_error_mm"]
    assert task["state"] == "done" and e["samples"] > 0, task
    # The page's numbers are the service's, and the plot holds the samples.
    expect(page.locator("#task-error")).to_have_text(f"{e['rms']:.3f} · {e['max']:.3f} mm ({e['samples']} samples)")
    # Once it is over the plot is the whole trace (GET /tasks/{id}/trace), not only the ~10 Hz events.
    expect(page.locator("#task-error-plot")).to_have_attribute("data-samples", str(min(e["samples"], TRACE_SAMPLES)))
    plotted = int(page.locator("#task-error-plot").get_attribute("data-samples"))
    expect(page.locator("#task-error-plot path.series")).to_have_count(1)
    shot(page, "done")
    print(
        f"task {tid}: tracking error RMS {e['rms']:.3f} mm, max {e['max']:.3f} mm, "
        f"{e['samples']} samples; plotted {plotted}"
    )
    _standby(svc)
    assert not _real_errors(console_errors), console_errors


def test_teleoperation_moves_while_the_deadman_is_held_and_holds_when_released(
    stepped_service, page, expect, console_errors
):
    svc = stepped_service
    _standby(svc)
    _sign_in(page, svc, "surgeon", expect)
    page.click(".tab[data-tab='motion']")
    pad = page.locator("#deadman")
    # Outside tele-surgical the page sends nothing and says why.
    pad.hover()
    page.mouse.down()
    expect(page.locator("#teleop-refused")).to_contain_text("not in tele-surgical mode")
    page.mouse.up()

    page.click("#takeover")
    expect(page.locator("#banner")).to_have_class("tele_surgical")
    # The scale changes only while clutched: refused (409) with the reason, then taken.
    page.fill("#teleop-scale", "0.5")
    page.click("#teleop-set-scale")
    expect(page.locator("#teleop-refused")).to_contain_text("HTTP 409")
    page.click("#clutch")
    expect(page.locator("#teleop-engaged")).to_contain_text("clutch in")
    page.click("#teleop-set-scale")
    expect(page.locator("#teleop-engaged")).to_contain_text("scale 0.5")
    page.click("#clutch")
    expect(page.locator("#teleop-engaged")).to_contain_text("clutch out")

    # Hold the pad, press W (+x): the commanded tool position moves along x.
    pad.hover()
    _engage(page, expect, press=page.mouse.down, release=page.mouse.up)
    x0 = _numbers(page.locator("#teleop-commanded").text_content())[0]
    n0, t0 = page.evaluate(SENT_AND_NOW)
    page.keyboard.down("KeyW")

    def press_w() -> None:
        pad.hover()
        page.mouse.down()
        page.keyboard.down("KeyW")

    def release_w() -> None:
        page.keyboard.up("KeyW")
        page.mouse.up()

    _until_moved(page, expect, x0, press=press_w, release=release_w)
    n1, t1 = page.evaluate(SENT_AND_NOW)
    rate = (n1 - n0) / ((t1 - t0) / 1000)  # messages a second while held (measured, not judged: a shared machine)
    page.keyboard.up("KeyW")
    page.mouse.up()
    # Released: held, not engaged; the commanded position stays.
    expect(page.locator("#teleop-engaged")).to_contain_text("not engaged")
    expect(page.locator("#teleop-hold")).not_to_have_text("—")
    with svc.api("surgeon") as api:
        held = api.get("/teleop").json()
        assert not held["engaged"] and held["hold_reason"], held
        page.wait_for_timeout(500)
        later = api.get("/teleop").json()
    np.testing.assert_allclose(later["commanded_mm"], held["commanded_mm"], atol=1e-6)
    assert held["commanded_mm"][0] > x0 + 1.0
    # Every message went over the WebSocket, the release last: the service's seq is the page's count.
    sent = page.locator("#teleop-sent").text_content()
    assert "(WebSocket)" in sent and held["seq"] == int(sent.split()[0]), (sent, held)
    shot(page, "held")
    # Holding the pad when the window loses focus releases the deadman: held, and it stays held.
    pad.hover()
    page.mouse.down()
    expect(page.locator("#teleop-engaged")).to_contain_text("ENGAGED")
    page.evaluate("() => window.dispatchEvent(new Event('blur'))")
    expect(page.locator("#teleop-engaged")).to_contain_text("not engaged · deadman released")
    page.mouse.up()
    # A gamepad (the Gamepad API, here a pad the page is handed: there is no device on this machine):
    # button 0 is the deadman, the left stick's x moves +x; its release holds.
    page.evaluate(FAKE_GAMEPAD)
    expect(page.locator("#teleop-gamepad")).to_contain_text("gamepad: test pad")
    expect(page.locator("#teleop-engaged")).to_contain_text("ENGAGED")
    gx0 = _numbers(page.locator("#teleop-commanded").text_content())[0]
    page.evaluate("() => { window.__pad.axes[0] = 1.0; }")
    _until_moved(
        page,
        expect,
        gx0,
        press=lambda: page.evaluate("() => { window.__pad.buttons[0].pressed = true; }"),
        release=lambda: page.evaluate("() => { window.__pad.buttons[0].pressed = false; }"),
    )
    page.evaluate("() => { window.__pad.buttons[0].pressed = false; window.__pad.axes[0] = 0; }")
    expect(page.locator("#teleop-engaged")).to_contain_text("not engaged · deadman released")
    x1 = held["commanded_mm"][0]
    print(f"teleop: commanded x {x0:.2f} -> {x1:.2f} mm; while held {rate:.0f} Hz ({n1 - n0} messages); {sent}")
    _standby(svc)
    assert not _real_errors(console_errors), console_errors


def test_a_point_list_from_3d_slicer_shows_as_a_proposal_the_surgeon_starts(stepped_service, page, expect):
    """A POINT list over OpenIGTLink (as Slicer's markups send it) is planned, not run: the motion
    tab shows it as proposed from 3D Slicer, for the surgeon to check and start."""
    svc = stepped_service
    _standby(svc)
    _sign_in(page, svc, "surgeon", expect)
    page.click(".tab[data-tab='motion']")
    with svc.api("observer") as api:
        tool = np.array(api.get("/tool").json()["position_mm"])
    client = RecordingClient("127.0.0.1", svc.igtl_port)
    try:
        path = np.array([tool + [0.0, 2.0, 0.0], tool + [4.0, 2.0, 0.0]])
        client.send_message(PointMessage(positions=path, device_name="SlicerPath"), wait=False)
        expect(page.locator("#task-origin")).to_contain_text("proposed from 3D Slicer: check the path, then Start")
        expect(page.locator("#task-id")).to_contain_text("3D Slicer: SlicerPath")
        expect(page.locator("#task-state")).to_contain_text("planned")
    finally:
        client.stop()
        with svc.api("surgeon") as api:
            for t in api.get("/tasks").json()["tasks"]:
                if t["state"] == "planned":
                    api.post(f"/tasks/{t['id']}/abort")
