"""The operating-room dashboard in a real browser on the real service (``--sim``).

The guided calibration runs to the end through the page alone (sign in, check the camera, capture,
solve, review, activate), then the inspection selects a pose in the 3D scene, the e-stop changes
the banner, and reset brings it back. Screenshots of each stage go to build/test-artifacts/browser/.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from calib_core.se3 import log_se3
from calib_core.simulate import SimulationConfig

from .browser_support import scroll_under_banner, shot

CAPTURES = 10  # enough for a determined, converged solve; each capture is ~3 s of simulated motion
TRUTH = SimulationConfig()


def _sign_in(page, live_service, role: str, expect) -> None:
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens[role])
    page.click("#signin")
    expect(page.locator("#who")).to_contain_text(f"Signed in as {role}")


# Every text the capture's progress line shows, kept by the page (the states pass in a second).
WATCH_CAPTURE_STATE = """() => {
  const el = document.querySelector('#capture-state');
  window.__captureStates = [];
  new MutationObserver(() => window.__captureStates.push(el.textContent))
    .observe(el, {childList: true, characterData: true, subtree: true});
}"""


def _diagnose(live_service) -> str:
    """Tracking health and the supervisor's last entries (with the pose age each saw), for a failure."""
    with live_service.api("observer") as api:
        total = api.get("/audit").json()["total"]
        tail = api.get("/audit", params={"offset": max(total - 8, 0)}).json()["entries"]
        tracking = api.get("/tracking").json()
    return f"tracking {tracking}; last audit: " + "; ".join(
        f"{e['event']} {e['from']}->{e['to']} (pose age {e['guards'].get('pose_age_s')})" for e in tail
    )


def _capture_all(page, expect, live_service) -> None:
    """One press of Calibrating, then Capture all to the target. A late tracked pose holds the
    motion inside calibrating and the capture goes on by itself: the run needs no second press,
    whatever the machine's load (the browser here runs at normal priority, beside the robot)."""
    with live_service.api("observer") as api:
        before = api.get("/audit", params={"limit": 1}).json()["total"]  # the package's service: earlier tests' entries
    page.locator(".mode-req[data-target='calibrating']").click()
    expect(page.locator("#banner")).to_have_class("calibrating")
    page.locator("#capture-all").click()
    page.wait_for_function(
        """n => document.querySelector('#capture-count').textContent.startsWith(n + ' of')
               || document.querySelector('#banner').className !== 'calibrating'""",
        arg=CAPTURES,
        polling=250,  # not Playwright's default 'raf': that makes the page draw 60 frames a second
        timeout=CAPTURES * 30_000,
    )
    assert page.locator("#capture-count").text_content().startswith(f"{CAPTURES} of"), _diagnose(live_service)
    with live_service.api("observer") as api:
        entries = api.get("/audit", params={"offset": before, "limit": 1000}).json()["entries"]
    changes = [(e["event"], e["from"], e["to"]) for e in entries if e["from"] != e["to"]]
    assert changes == [("request_calibrating", "standby", "calibrating")], f"{changes}; {_diagnose(live_service)}"


def _real_errors(errors: list[str]) -> list[str]:
    """Console errors but the browser's own line for a refused request (a 409 the page shows)."""
    return [e for e in errors if not re.search(r"Failed to load resource: .* status of 409", e)]


def test_guided_calibration_review_activate_and_estop(live_service, page, expect, console_errors):
    _sign_in(page, live_service, "admin", expect)
    expect(page.locator("#banner")).to_have_class("standby")

    # 1. The camera sees the board: the thumbnail is drawn and both detections are "ok".
    expect(page.locator("#board-status")).to_have_text(re.compile("seen in both images"), timeout=20_000)
    assert page.evaluate("document.querySelector('#preview').naturalWidth") == 2 * 480 + 4
    expect(page.locator("#stepper li[data-step='1']")).to_have_class(re.compile("done"))
    shot(page, "1-camera-check")

    # 2. Capture: a new session, calibrating, capture all to the target.
    page.click("#new-session")
    expect(page.locator("#session-info")).to_contain_text("0 poses")
    page.fill("#target", str(CAPTURES))
    page.evaluate(WATCH_CAPTURE_STATE)
    _capture_all(page, expect, live_service)
    states = page.evaluate("window.__captureStates")
    assert any("moving to the suggested pose" in t for t in states), states  # progress, from the events
    assert any("measuring the stereo pair" in t for t in states), states
    expect(page.locator("#next-pose")).to_contain_text("serial  q = [")
    expect(page.locator("#pose-table tbody tr")).to_have_count(CAPTURES)
    expect(page.locator("#obs-text")).to_contain_text("condition number")
    # Every pose got a residual (a quick estimate from 6 poses on) in the procedure's table.
    rms = page.locator("#pose-table tbody tr td:nth-child(3)").all_text_contents()
    assert all(0 < float(v) < 1.0 for v in rms), rms
    shot(page, "2-captured")

    # 3. Solve: the convergence plot fills, iteration by iteration.
    page.click("#solve")
    expect(page.locator("#solve-status")).to_contain_text("converged", timeout=30_000)
    points = page.locator("#convergence-plot circle.point")
    assert points.count() >= 2
    costs = [float(c) for c in points.evaluate_all("cs => cs.map(c => c.dataset.y)")]
    assert costs == sorted(costs, reverse=True) and costs[0] > costs[-1]

    # 4. Review: Table 1 with one sigma, Fig. 6 bars before/after for every pose, the checks pass.
    rows = page.locator("#param-table tbody tr")
    expect(rows).to_have_count(6)  # nominal, identified, ± sigma for each of T_a, T_b
    identified = [float(v) for v in rows.nth(1).locator("td").all_text_contents()[1:]]
    truth_xi_a = log_se3(TRUTH.T_a)
    assert abs(identified[2] - truth_xi_a[2]) < 0.2, (identified, truth_xi_a)  # v_z of T_a, mm
    sigmas = [float(v.replace("±", "")) for v in rows.nth(2).locator("td").all_text_contents()[1:]]
    assert all(s >= 0 for s in sigmas) and max(sigmas[:3]) < 0.2
    expect(page.locator("#position-plot rect.bar")).to_have_count(2 * CAPTURES)
    expect(page.locator("#orientation-plot rect.bar")).to_have_count(2 * CAPTURES)
    before = page.locator("#position-plot rect.bar").evaluate_all("rs => rs.map(r => +r.dataset.value)")
    assert np.median(before[0::2]) > 10 * np.median(before[1::2])  # the errors shrink, as in Fig. 6
    verdicts = page.locator("#checks tbody tr td:last-child").all_text_contents()
    assert verdicts[:2] == ["PASS", "PASS"], verdicts  # the blocking checks
    shot(page, "3-review")
    scroll_under_banner(page, "#step-2")
    shot(page, "readme-capture", full_page=False)  # the README's pictures (docs/img/)
    scroll_under_banner(page, "#step-4")
    shot(page, "readme-review", full_page=False)

    with live_service.api("observer") as api:  # exactly the target: the run stops at N
        sid = page.locator("#session-select").input_value()
        assert api.get(f"/calibrations/{sid}").json()["pose_count"] == CAPTURES
        assert api.get(f"/calibrations/{sid}/result").json()["poses"] == CAPTURES

    # 5. Activate.
    page.click("#activate")
    expect(page.locator("#in-force")).to_contain_text("In force: result")
    for k in range(1, 6):
        expect(page.locator(f"#stepper li[data-step='{k}']")).to_have_class(re.compile("done"))

    # Inspection: select a pose, the 3D scene shows it.
    page.click(".tab[data-tab='inspection']")
    expect(page.locator("#inspect-stats")).to_contain_text("corner residual RMS")
    expect(page.locator("#tool-error")).to_contain_text("95 % bound")
    page.locator("#inspect-poses tbody tr").nth(2).click()
    expect(page.locator("#inspect-poses tbody tr.selected")).to_have_count(1)
    with live_service.api("observer") as api:
        assert api.get("/viewer").json()["selection"].startswith("pose 2 (result ")
    shot(page, "4-inspection")
    shot(page, "readme-inspection", full_page=False)

    # The e-stop: the banner turns to fault with the reason, at once; reset returns to standby.
    page.click("#estop")
    expect(page.locator("#banner")).to_have_class("fault", timeout=2_000)
    expect(page.locator("#mode")).to_have_text("Fault")
    expect(page.locator("#why")).to_contain_text("e-stop")
    shot(page, "5-estop")
    page.click("#reset")
    expect(page.locator("#banner")).to_have_class("standby")
    assert not _real_errors(console_errors), console_errors


@pytest.mark.parametrize("role", ["observer", "technician"])
def test_controls_follow_the_role(live_service, page, expect, role):
    _sign_in(page, live_service, role, expect)
    expect(page.locator("#estop")).to_be_enabled()  # any role may stop the robot
    for sel in (".mode-req[data-target='calibrating']", "#takeover"):
        expect(page.locator(sel)).to_be_disabled()
        expect(page.locator(sel)).to_have_attribute("title", re.compile("needs the role admin or surgeon"))
    new_session = page.locator("#new-session")
    if role == "observer":
        expect(new_session).to_be_disabled()
        expect(page.locator("#solve")).to_be_disabled()
    else:
        expect(new_session).to_be_enabled()
    # The registration step: models, fits and decisions are the surgeon's and the admin's; the
    # pointer also the technician's.
    page.click(".tab[data-tab='registration']")
    for sel in ("#sim-patient", "#model-file", "#reg-accept"):
        expect(page.locator(sel)).to_be_disabled()
        expect(page.locator(sel)).to_have_attribute("title", re.compile("needs the role admin or surgeon"))
    pivot = page.locator("#pivot")
    if role == "observer":
        expect(pivot).to_be_disabled()
    else:
        expect(pivot).to_be_enabled()


def test_a_wrong_token_is_refused_with_a_reason(live_service, page, expect):
    page.goto(f"{live_service.url}/")
    page.fill("#token", "hc_not-a-token")
    page.click("#signin")
    expect(page.locator("#signin-error")).to_contain_text("not valid")
    expect(page.locator("#app")).to_be_hidden()
    expect(page.locator("#estop")).to_be_disabled()


def test_an_estop_from_elsewhere_reaches_the_banner_through_the_event_stream(live_service, page, expect):
    _sign_in(page, live_service, "observer", expect)
    expect(page.locator("#live")).to_have_text("live")
    with live_service.api("technician") as api:
        assert api.post("/mode/estop", json={"reason": "stopped from another tool"}).status_code == 200
        expect(page.locator("#banner")).to_have_class("fault", timeout=3_000)
        expect(page.locator("#why")).to_contain_text("stopped from another tool")
        assert api.post("/mode/reset").status_code == 200
    expect(page.locator("#banner")).to_have_class("standby", timeout=3_000)


def test_takeover_shows_the_handles_and_release_hides_them(live_service, page, expect):
    _sign_in(page, live_service, "surgeon", expect)
    expect(page.locator("#handles")).to_be_hidden()
    page.click("#takeover")
    expect(page.locator("#banner")).to_have_class("tele_surgical")
    expect(page.locator("#handles")).to_be_visible()
    expect(page.locator("#handles")).to_have_text("SURGEON HAS TAKEN OVER")
    expect(page.locator("#release")).to_be_enabled()
    page.click("#release")
    expect(page.locator("#banner")).to_have_class("standby")
    expect(page.locator("#handles")).to_be_hidden()


def test_reopen_exclude_resolve_and_export(live_service, page, expect, measurements_validator):
    """A session made elsewhere (12 simulated poses over REST) is reopened in the page, a pose is
    excluded, the session re-solved without it, and the measurement file exported without it."""
    from calib_core.formats import default_robot, default_robot_description
    from calib_core.simulate import simulate

    data = simulate(default_robot(), default_robot_description(), SimulationConfig(n_poses=12, seed=8))
    with live_service.api("technician") as api:
        sid = api.post("/calibrations").json()["id"]
        for pose in data.measurements["poses"]:
            assert api.post(f"/calibrations/{sid}/poses", json=pose).status_code == 201
        first = api.post(f"/calibrations/{sid}/solve").json()
        newer = api.post("/calibrations").json()["id"]  # the page opens the newest: reopening is a choice
    _sign_in(page, live_service, "technician", expect)
    expect(page.locator("#session-select")).to_have_value(newer)
    page.select_option("#session-select", sid)
    expect(page.locator("#session-info")).to_contain_text("12 poses (0 excluded)")
    expect(page.locator("#solve-status")).to_contain_text(f"result {first['result_id']}")  # reopened with its result
    page.locator("#pose-table tbody tr[data-index='3'] input.exclude").check()
    expect(page.locator("#pose-table tbody tr[data-index='3']")).to_have_class(re.compile("excluded"))
    page.click("#solve")
    expect(page.locator("#solve-status")).to_contain_text("11 poses")
    expect(page.locator("#position-plot rect.bar")).to_have_count(2 * 11)
    with page.expect_download() as dl:
        page.click("#export-measurements")
    exported = json.loads(Path(dl.value.path()).read_text())
    assert not list(measurements_validator.iter_errors(exported))
    assert len(exported["poses"]) == 11
    kept = [p for i, p in enumerate(data.measurements["poses"]) if i != 3]
    assert [p["q_serial"] for p in exported["poses"]] == [p["q_serial"] for p in kept]
