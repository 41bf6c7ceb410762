"""The README's picture of the motion tab: a task run to its end in ``active`` (its tracking error
and plot), then teleoperation in ``tele_surgical`` with the deadman held, pushing the tool towards
a forbidden region until the constraint acts.

Run by hand: ``python benchmarks/screenshots_motion.py [--out docs/img]``. The real
``hybridcal serve --sim`` on the stepped clock and Debian's Chromium (headless) through Playwright,
as ``tests/e2e/browser/test_motion.py`` drives them; saves ``dashboard-motion.png``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path[:0] = [str(common.ROOT), str(common.ROOT / "tests" / "e2e" / "process")]

from tests.e2e.browser.browser_support import UNROLL_MAIN_CSS, VIEWPORT, launch, start_service  # noqa: E402
from tests.e2e.browser.test_motion import STEPPED_ENV, put_calibration_in_force  # noqa: E402

TIMEOUT_MS = 120_000
CONSTRAINED_TIMEOUT_S = 30.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=common.ROOT / "docs" / "img")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import expect, sync_playwright

    data_dir = Path(tempfile.mkdtemp(prefix="hybridcal-screens-"))
    svc = start_service(data_dir, log=data_dir / "server.log", env=STEPPED_ENV)
    try:
        put_calibration_in_force(svc)
        with svc.api("admin") as api:
            tool = np.asarray(api.get("/tool").json()["position_mm"], dtype=float)
        with sync_playwright() as p:
            browser = launch(p)
            context = browser.new_context(viewport=VIEWPORT)
            context.set_default_timeout(TIMEOUT_MS)
            expect.set_options(timeout=TIMEOUT_MS)
            page = context.new_page()
            page.goto(f"{svc.url}/")
            page.fill("#token", svc.tokens["admin"])
            page.click("#signin")
            expect(page.locator("#live")).to_have_text("live")
            page.click(".tab[data-tab='motion']")
            # A task: an 8 mm line from the tool along the camera's z, closed loop at 3 mm/s.
            line = [tool + [0.0, 0.0, f] for f in np.linspace(0.0, 8.0, 9)]
            csv = "\n".join(",".join(f"{v:.3f}" for v in pt) for pt in line)
            page.set_input_files("#task-file", {"name": "line.csv", "mimeType": "text/csv", "buffer": csv.encode()})
            page.fill("#task-speed", "3")
            page.fill("#task-name", "drill line")
            page.click("#task-plan")
            expect(page.locator("#task-plan-status")).to_contain_text("planned:")
            page.locator(".mode-req[data-target='active']").click()
            expect(page.locator("#banner")).to_have_class("active")
            page.click("#task-start")
            expect(page.locator("#task-state")).to_contain_text("done")
            print("task:", page.locator("#task-error").text_content())
            # A forbidden region 17 mm beside the tool (after the task: active needs more clearance).
            with svc.api("admin") as api:
                centre = (np.asarray(api.get("/tool").json()["position_mm"]) + [22, 0, 0]).tolist()
                region = {"name": "nerve", "kind": "sphere", "params": {"centre": centre, "radius": 5}}
                assert api.post("/regions", json=region).status_code == 201
            # Teleoperation: hold the pad and push +x (W) towards the region until the constraint acts.
            page.click("#takeover")
            expect(page.locator("#banner")).to_have_class("tele_surgical")
            # The page unrolled first (both panels whole): the relayout stalls the page's timers, and the
            # watchdog would hold the robot (as it should) just before the picture.
            page.add_style_tag(content=UNROLL_MAIN_CSS)
            page.locator("#deadman").hover()
            page.mouse.down()
            page.keyboard.down("KeyW")
            deadline = time.monotonic() + CONSTRAINED_TIMEOUT_S
            while "by nerve" not in (page.locator("#teleop-constraint").text_content() or "") or (
                page.locator("#teleop-hold").text_content() != "—"
            ):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no constraint shown: {page.locator('#teleop-constraint').text_content()}")
                if page.locator("#teleop-hold").text_content() != "—":  # a late message held it: press again
                    page.mouse.up()
                    page.wait_for_timeout(100)
                    page.mouse.down()
                page.wait_for_timeout(100)
            page.screenshot(path=args.out / "dashboard-motion.png", full_page=True)
            page.keyboard.up("KeyW")
            page.mouse.up()
            print("teleop:", page.locator("#teleop-constraint").text_content())
            browser.close()
    finally:
        svc.server.kill_group()
    print(args.out / "dashboard-motion.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
