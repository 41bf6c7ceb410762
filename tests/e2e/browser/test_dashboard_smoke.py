"""The dashboard at ``/`` in a real browser: an observer signs in and the banner shows the mode."""

from __future__ import annotations

import time


def test_observer_signs_in_and_sees_the_mode(live_service, page, expect):
    with live_service.api("observer") as api:
        mode = api.get("/mode").json()["mode"]  # "standby" on a fresh service
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens["observer"])
    page.click("#signin")
    expect(page.locator("#banner #mode")).to_have_text(mode.replace("_", " "), ignore_case=True)


VIEWER_WS_TIMEOUT_S = 90.0  # the viser page's start in the iframe: seconds on a loaded 2-core machine


def test_no_token_in_any_url_and_the_scene_tab_loads_the_viewer_through_the_service(live_service, page):
    """The event stream opens with a ticket (no token in a WebSocket URL, where proxies log it), and
    the 3D scene's iframe loads ``/viewer/?ticket=``: exchanged for the cookie (SameSite=Strict, in
    an iframe of the same origin), with which viser's page opens its WebSocket through the service
    and receives the scene (a refused one would be closed before any frame)."""
    sockets: list[str] = []
    scene_frames: list[int] = []

    def on_websocket(ws) -> None:
        sockets.append(ws.url)
        if ws.url.endswith("/viewer"):
            ws.on("framereceived", lambda payload: scene_frames.append(len(payload)))

    page.on("websocket", on_websocket)
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens["observer"])
    page.click("#signin")
    page.click(".tab[data-tab=scene]")
    page.wait_for_function("() => (document.querySelector('#viewer-full').src || '').includes('/viewer/?ticket=')")
    deadline = time.monotonic() + VIEWER_WS_TIMEOUT_S
    while not scene_frames and time.monotonic() < deadline:
        page.wait_for_timeout(200)  # lets Playwright deliver the page's events
    assert scene_frames, f"no scene through the viewer's WebSocket within {VIEWER_WS_TIMEOUT_S:.0f} s: {sockets}"
    inner = next(f for f in page.frames if "/viewer/" in f.url)
    # The ticket left the frame's URL (viser adds its WebSocket's, derived from the page's: /viewer).
    assert inner.url.startswith(f"{live_service.url}/viewer/") and "ticket" not in inner.url, inner.url
    ws_base = live_service.url.replace("http", "ws")
    assert f"{ws_base}/viewer" in sockets, sockets
    assert all("token=" not in u for u in sockets), sockets
    assert any(u.startswith(f"{ws_base}/api/v1/events?ticket=") for u in sockets), sockets
