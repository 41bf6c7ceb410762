"""The README's pictures of the registration step: the step beside the 3D scene, and the 3D scene
with the accepted registration shown (the bone placed at T_camera_model, residuals, TRE spheres).

Run by hand: ``python benchmarks/screenshots_registration.py [--out docs/img]``. The real
``hybridcal serve --sim`` and Debian's Chromium (headless, SwiftShader) through Playwright walk the
step as the browser test does (:func:`tests.e2e.browser.test_registration.walk_registration`),
then load the 3D scene and save ``dashboard-registration.png`` and ``viewer-registration.png``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path[:0] = [str(common.ROOT), str(common.ROOT / "tests" / "e2e" / "process")]

from tests.e2e.browser.browser_support import (  # noqa: E402
    VIEWPORT,
    canvas_stats,
    hide_overlays,
    launch,
    scroll_under_banner,
    start_service,
)
from tests.e2e.browser.test_registration import walk_registration  # noqa: E402

THREE_CANVAS = "canvas[data-engine^='three.js']"
DRAWN_TIMEOUT_S = 90.0


def wait_drawn(page, canvas, timeout_s: float = DRAWN_TIMEOUT_S) -> None:
    """Until the canvas shows a drawn scene, then a few more frames (the registration's mesh)."""
    deadline = time.monotonic() + timeout_s
    while True:
        style = hide_overlays(page)
        try:
            stats = canvas_stats(canvas.screenshot())
        finally:
            style.evaluate("e => e.remove()")
        if stats.is_drawn:
            break
        if time.monotonic() > deadline:
            raise RuntimeError(f"the 3D scene was not drawn within {timeout_s:.0f} s: {stats}")
        time.sleep(1.0)
    page.wait_for_timeout(4000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=common.ROOT / "docs" / "img")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from playwright.sync_api import expect, sync_playwright

    data_dir = Path(tempfile.mkdtemp(prefix="hybridcal-screens-"))
    svc = start_service(data_dir, log=data_dir / "server.log")
    try:
        with sync_playwright() as p:
            browser = launch(p)
            context = browser.new_context(viewport=VIEWPORT)
            context.set_default_timeout(120_000)
            page = context.new_page()
            walked = walk_registration(page, svc, expect)
            print(f"registration {walked.refit_id} accepted ({walked.checks} check points)")
            # The step beside the 3D scene.
            page.click("#show-scene")
            frame = page.frame_locator("#viewer-registration")
            canvas = frame.locator(THREE_CANVAS)
            canvas.wait_for(state="visible", timeout=120_000)
            scroll_under_banner(page, "#reg-step-4")
            page.wait_for_timeout(8000)  # the scene's first frames on SwiftShader
            page.screenshot(path=args.out / "dashboard-registration.png")
            # The 3D scene alone, in its own page: new browsers open on the registered bone.
            viewer = context.new_page()
            viewer.goto(svc.viewer_url)
            canvas = viewer.locator(THREE_CANVAS)
            canvas.wait_for(state="visible", timeout=120_000)
            wait_drawn(viewer, canvas)
            viewer.screenshot(path=args.out / "viewer-registration.png")
            browser.close()
    finally:
        svc.server.kill_group()
    for name in ("dashboard-registration.png", "viewer-registration.png"):
        print(args.out / name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
