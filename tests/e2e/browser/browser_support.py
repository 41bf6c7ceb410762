"""Helpers of the browser tests: Debian's chromium driven by Playwright against the real service.

- ``chromium_path()``, ``browser_required()``: which chromium, and whether its absence fails
  (``HYBRIDCAL_REQUIRE_BROWSER=1``, set by ``.ci/run``) or skips the browser tests.
- ``launch(playwright)``: chromium headless with SwiftShader WebGL (the flags the issue requires).
- ``LiveService``: one ``hybridcal serve --sim`` process with a token for every role.
- ``shot(page_or_locator, name)``: a screenshot into ``build/test-artifacts/browser/``
  (``screenshot_page``: a full page of the dashboard with its scroller unrolled).
- ``canvas_stats(png)``, ``hide_overlays(page)``: whether a canvas shows a drawn scene.
"""

from __future__ import annotations

import os
import re
import time
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import httpx
import numpy as np

from app.auth import ROLES

from ..process.process_support import Server, create_token

REPO = Path(__file__).resolve().parents[3]
ARTIFACTS = REPO / "build" / "test-artifacts" / "browser"
DEFAULT_CHROMIUM = "/usr/bin/chromium"  # Debian's package `chromium` (the Makefile installs it)
VIEWPORT = {"width": 1400, "height": 900}

#: Chromium's command line (after Playwright's own switches). New headless mode (Playwright's
#: ``--headless`` is the same mode since Chromium 132; the later switch wins anyway), no sandbox
#: (root in containers), WebGL through ANGLE on SwiftShader (no GPU, no display), and nothing that
#: phones home or updates itself during a test.
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def chromium_path() -> str:
    """The chromium to drive: ``$HYBRIDCAL_CHROMIUM`` if set (``/nonexistent`` hides it), else Debian's."""
    return os.environ.get("HYBRIDCAL_CHROMIUM") or DEFAULT_CHROMIUM


def browser_required() -> bool:
    """Whether a missing or broken chromium fails the browser tests instead of skipping them (CI)."""
    return os.environ.get("HYBRIDCAL_REQUIRE_BROWSER", "").strip().lower() in ("1", "true", "yes", "on")


def chromium_problem() -> str | None:
    """Why the browser tests cannot run here (None if they can, as far as a look at the disk tells)."""
    path = chromium_path()
    if not os.access(path, os.X_OK):
        return (
            f"no chromium at {path} (install Debian's: `apt-get install -y chromium`, which `make test` "
            "does when it may; or point HYBRIDCAL_CHROMIUM at one)"
        )
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as exc:
        return f"the Python package playwright is not installed ({exc}): `pip install -e '.[dev]'`"
    return None


def launch(playwright):
    """Chromium headless (new mode) with software WebGL; raises Playwright's error if it cannot start."""
    return playwright.chromium.launch(executable_path=chromium_path(), headless=True, args=CHROMIUM_ARGS)


def launch_failure(exc: Exception) -> str:
    """Playwright's launch error in one line: its first line, how chromium exited, its last stderr lines."""
    lines = str(exc).splitlines()
    exited = [ln.split("<process did exit: ")[1].rstrip(">") for ln in lines if "<process did exit: " in ln]
    stderr = list(dict.fromkeys(ln.split("[err] ", 1)[1] for ln in lines if "[err] " in ln))[-3:]
    parts = [lines[0] if lines else type(exc).__name__, *(f"chromium exited ({e})" for e in exited[:1]), *stderr]
    return "; ".join(parts)


# ------------------------------------------------------------------------------------- service
@dataclass
class LiveService:
    """A running ``hybridcal serve --sim`` on loopback: API and dashboard at ``url``, the viser
    client through the service at ``viewer_url(role)`` (``/viewer/`` with a fresh ticket), and
    ``tokens[role]`` for every role of ``app.auth.ROLES``."""

    server: Server
    tokens: dict[str, str]
    data_dir: Path

    @property
    def url(self) -> str:
        """The dashboard and REST API, e.g. ``http://127.0.0.1:41234`` (no trailing slash)."""
        return self.server.url

    def viewer_url(self, role: str = "observer") -> str:
        """The 3D viewer as the dashboard's iframes load it: through the service, with a single-use
        ticket of ``role``, e.g. ``http://127.0.0.1:41234/viewer/?ticket=hct_…``."""
        with self.api(role) as api:
            r = api.post("/tickets", json={"purpose": "viewer"})
            r.raise_for_status()
        return f"{self.url}/viewer/?ticket={r.json()['ticket']}"

    def api(self, role: str = "observer") -> httpx.Client:
        """An HTTP client on the REST API (``/api/v1``) with ``role``'s token (close it, or use ``with``)."""
        return httpx.Client(
            base_url=f"{self.url}/api/v1", headers={"Authorization": f"Bearer {self.tokens[role]}"}, timeout=10.0
        )


def start_service(data_dir: Path, log: Path, env: dict[str, str] | None = None) -> LiveService:
    """Start the server (``env``: added to its environment, e.g. ``{"HYBRIDCAL_CLOCK": "stepped"}``)
    and, while it boots, create one token per role with ``hybridcal token create`` (concurrently: the
    CLI's migrations take a file lock); return once API and viewer answer."""
    server = Server(data_dir, log=log, env=env).start()
    try:
        with ThreadPoolExecutor(len(ROLES)) as pool:
            tokens = dict(zip(ROLES, pool.map(lambda role: create_token(data_dir, role), ROLES), strict=True))
        server.wait_ready()
        svc = LiveService(server, tokens, data_dir)
        with svc.api("observer") as api:  # the viewer through the service's proxy (viser: loopback only)
            wait_http(f"{svc.url}/viewer/", timeout=30.0, what="the viewer", headers=api.headers)
        wait_tracking_settled(svc)
    except BaseException:
        server.kill_group()
        raise
    return svc


def wait_tracking_settled(svc: LiveService, *, timeout: float = 60.0) -> dict:
    """Until the tracking's pose-age budget is measured (its first second of frames) and the
    pose is fresh: the robot's start-up is over before a technician starts a procedure."""
    deadline = time.monotonic() + timeout
    with svc.api("observer") as api:
        while True:
            t = api.get("/tracking").json()
            if t.get("pose_age_budget") is not None and api.get("/tool").json()["tracking_fresh"]:
                return t
            if time.monotonic() > deadline:
                raise RuntimeError(f"tracking did not settle within {timeout:.0f} s: {t}")
            time.sleep(0.25)


def wait_http(url: str, *, timeout: float, what: str, headers=None) -> None:
    deadline = time.monotonic() + timeout
    with httpx.Client(timeout=2.0, headers=headers) as c:
        while True:
            try:
                if c.get(url).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{what} at {url} did not answer within {timeout:.0f} s")
            time.sleep(0.1)


# --------------------------------------------------------------------------------- screenshots
_test_names: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # page -> file-name stem of its test


def safe_name(name: str) -> str:
    """A test's name as a file name: ``test_x[a/b]`` -> ``test_x-a-b``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")


def register_page(page, test_name: str) -> None:
    _test_names[page] = safe_name(test_name)


def artifact_path(page, name: str | None = None) -> Path:
    """``build/test-artifacts/browser/<test-name>.png``, or ``<test-name>--<name>.png``."""
    stem = _test_names.get(page, "unknown-test")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS / (f"{stem}--{safe_name(name)}.png" if name else f"{stem}.png")


def shot(target, name: str, *, full_page: bool = True) -> bytes:
    """A screenshot of a page (the full page, or what the viewport shows) or of one element (a
    Locator), saved as ``build/test-artifacts/browser/<test-name>--<name>.png``; returns the PNG."""
    page = getattr(target, "page", target)  # a Locator knows its page; a Page is its own
    path = artifact_path(page, name)
    if target is page:
        return screenshot_page(page, path, full_page=full_page)
    return target.screenshot(path=path)


#: The dashboard scrolls inside ``<main>``, below the banner (frontend/app.css), and Playwright's
#: full-page screenshot sees only the document's scroll: this style unrolls ``<main>`` into the
#: document for the screenshot (removed afterwards).
UNROLL_MAIN_CSS = (
    "html, body { height: auto !important; overflow: visible !important; } main { overflow: visible !important; }"
)

#: Where ``<main>`` is scrolled to, if it is the dashboard's scroller and its content overflows; else null.
_MAIN_SCROLL = """() => {
  const m = document.querySelector('body > main');
  return m && document.querySelector('#top') && m.scrollHeight > m.clientHeight ? m.scrollTop : null;
}"""


def screenshot_page(page, path: Path, *, full_page: bool = True) -> bytes:
    """``page.screenshot``; for a full page of the dashboard, with ``<main>`` unrolled (and scrolled
    back where it was afterwards). Any other page (the viewer's) is taken as it is."""
    scrolled = page.evaluate(_MAIN_SCROLL) if full_page else None
    if scrolled is None:
        return page.screenshot(path=path, full_page=full_page)
    style = page.add_style_tag(content=UNROLL_MAIN_CSS)
    try:
        return page.screenshot(path=path, full_page=True)
    finally:
        style.evaluate("e => e.remove()")
        page.evaluate("y => { document.querySelector('body > main').scrollTop = y; }", scrolled)


def scroll_under_banner(page, selector: str) -> None:
    """Scroll the dashboard (its ``<main>``) so that ``selector`` starts right under the banner
    (for a viewport shot)."""
    page.evaluate(
        "s => { const m = document.querySelector('body > main');"
        " m.scrollTop += document.querySelector(s).getBoundingClientRect().top - m.getBoundingClientRect().top - 8; }",
        selector,
    )


# ------------------------------------------------------------------------ is the canvas drawn?
#: Hides every element but canvases (``visibility`` is inherited, and a canvas may turn it back on),
#: so that a screenshot of the 3D canvas shows what WebGL drew, not the panels laid over it.
HIDE_OVERLAYS_CSS = "* { visibility: hidden !important; } canvas { visibility: visible !important; }"


def hide_overlays(page):
    """Inject ``HIDE_OVERLAYS_CSS``; returns the style element (``.evaluate("e => e.remove()")`` undoes it)."""
    return page.add_style_tag(content=HIDE_OVERLAYS_CSS)


@dataclass(frozen=True)
class CanvasStats:
    """What a screenshot of a canvas shows: a uniform (blank) one has std 0, 1 colour, 0 drawn."""

    std: float  # standard deviation of the grey levels, 0-255
    colours: int  # distinct RGB colours
    drawn: float  # fraction of pixels more than 16 grey levels from the most common colour
    shape: tuple[int, ...] = field(default=())

    # Thresholds: the viewer's first skeleton scene (two camera frusta and the arm's lines, small in
    # the default view) measured std 5.8, 566 colours, 0.12 % drawn; the fuller scene 27 / 1303 / 4.9 %;
    # a blank canvas, about:blank and viser's empty scene 0 / 1 / 0. A uniform canvas, or one with a
    # stray line or two, cannot reach all three.
    MIN_STD = 2.0
    MIN_COLOURS = 32
    MIN_DRAWN = 0.0005

    @property
    def is_drawn(self) -> bool:
        return self.std >= self.MIN_STD and self.colours >= self.MIN_COLOURS and self.drawn >= self.MIN_DRAWN


def canvas_stats(png: bytes) -> CanvasStats:
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)  # (H, W, 3) BGR, alpha dropped
    if img is None or img.size == 0:
        raise ValueError("the screenshot is not a decodable PNG")
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)
    packed = (img[..., 0].astype(np.uint32) << 16) | (img[..., 1].astype(np.uint32) << 8) | img[..., 2]
    values, counts = np.unique(packed, return_counts=True)
    b, g, r = (int(values[np.argmax(counts)]) >> s & 0xFF for s in (16, 8, 0))
    background = 0.114 * b + 0.587 * g + 0.299 * r
    return CanvasStats(
        std=float(grey.std()),
        colours=len(values),
        drawn=float(np.mean(np.abs(grey - background) > 16)),
        shape=img.shape,
    )
