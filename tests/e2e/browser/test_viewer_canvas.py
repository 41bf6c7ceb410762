"""The 3D viewer in a real browser: the viser client served through the service (``/viewer/?ticket=``,
as the dashboard's iframes load it; page and WebSocket proxied to the loopback viser server) gets a
WebGL context and draws the scene the service sends it (not a blank canvas).

The pixels are judged on a screenshot of the canvas with every other element hidden (viser lays its
control panel and notifications over the canvas, and their text alone would look "drawn"). The
check is calibrated against a viser client whose server sends no scene: that one must fail it.
"""

from __future__ import annotations

import re
import time

import pytest

from ..process.process_support import HOST
from .browser_support import CanvasStats, artifact_path, canvas_stats, hide_overlays, shot

THREE_CANVAS = "canvas[data-engine^='three.js']"  # three.js marks the canvas of its WebGLRenderer
# Load the client, connect, receive the scene, first frames on SwiftShader (shader compilation, the
# environment map): ~4 s on an idle 2-core machine, up to ~25 s when the machine is busy.
SCENE_TIMEOUT_S = 60.0
WEBGL_TROUBLE = re.compile(r"webgl|context (lost|creation)|creating .*context|shader|gl_|swiftshader", re.I)

_WEBGL_STATE = """canvas => {
    const gl = canvas.getContext('webgl2') || canvas.getContext('webgl');  // the renderer's own context
    if (!gl) return null;
    const info = gl.getExtension('WEBGL_debug_renderer_info');
    return {
        version: gl.getParameter(gl.VERSION),
        renderer: info ? gl.getParameter(info.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER),
        lost: gl.isContextLost(),
        width: gl.drawingBufferWidth,
        height: gl.drawingBufferHeight,
    };
}"""

_FADED_IN = "canvas => getComputedStyle(canvas).opacity === '1'"
_TWO_FRAMES = "() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))"


def _open_viewer(page, url: str):
    page.goto(url)
    canvas = page.locator(THREE_CANVAS)
    canvas.wait_for(state="visible")
    return canvas


def _canvas_pixels(page, canvas) -> tuple[bytes, CanvasStats]:
    """A screenshot of the canvas alone (the overlays hidden for the shot) and its statistics."""
    style = hide_overlays(page)
    try:
        png = canvas.screenshot()
    finally:
        style.evaluate("e => e.remove()")
    return png, canvas_stats(png)


def _wait_drawn(page, canvas, timeout: float) -> tuple[bytes, CanvasStats]:
    """Until the canvas shows a drawn scene, or ``timeout``: the last screenshot and its statistics."""
    deadline = time.monotonic() + timeout
    while True:
        png, stats = _canvas_pixels(page, canvas)
        if stats.is_drawn or time.monotonic() > deadline:
            return png, stats
        time.sleep(0.5)


def test_viewer_draws_the_scene(live_service, page, console_errors):
    canvas = _open_viewer(page, live_service.viewer_url())
    assert "ticket=" not in page.url, page.url  # exchanged for the cookie, gone from the page's URL
    gl = canvas.evaluate(_WEBGL_STATE)
    assert gl is not None, "the viewer's canvas has no WebGL context"
    assert not gl["lost"] and gl["width"] > 0 and gl["height"] > 0, gl

    png, stats = _wait_drawn(page, canvas, SCENE_TIMEOUT_S)
    shot(canvas, "canvas")  # as a user sees it, with the panels
    artifact_path(page, "canvas-judged").write_bytes(png)  # the pixels judged: the canvas alone
    assert stats.is_drawn, f"the viewer's canvas looks blank after {SCENE_TIMEOUT_S:.0f} s: {stats} ({gl['renderer']})"

    trouble = [e for e in console_errors if WEBGL_TROUBLE.search(e) or e.startswith("uncaught:")]
    assert not trouble, f"the viewer reported WebGL trouble or crashed: {trouble}"


@pytest.fixture
def empty_viser():
    """A viser server with nothing in its scene (in this process, on a free loopback port)."""
    import viser

    server = viser.ViserServer(host=HOST, port=0, verbose=False)
    try:
        yield f"http://{HOST}:{server.get_port()}/"
    finally:
        server.stop()


def test_the_check_fails_on_an_empty_scene(empty_viser, page):
    """The same client and the same check, but no scene from the server: not drawn."""
    canvas = _open_viewer(page, empty_viser)
    # viser fades its canvas in (opacity 0.05 -> 1) once connected and the server's environment map
    # is loaded: from then on a served scene would be drawn. Then two more frames, and a second.
    page.wait_for_function(_FADED_IN, arg=canvas.element_handle(), timeout=SCENE_TIMEOUT_S * 1000)
    page.evaluate(_TWO_FRAMES)
    page.wait_for_timeout(1000)
    _, stats = _canvas_pixels(page, canvas)
    assert not stats.is_drawn, f"the drawn-canvas check passes on an empty scene: {stats}"
