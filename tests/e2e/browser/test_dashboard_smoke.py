"""The dashboard at ``/`` in a real browser: an observer signs in and the banner shows the mode."""

from __future__ import annotations


def test_observer_signs_in_and_sees_the_mode(live_service, page, expect):
    with live_service.api("observer") as api:
        mode = api.get("/mode").json()["mode"]  # "standby" on a fresh service
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens["observer"])
    page.click("#signin")
    expect(page.locator("#banner #mode")).to_have_text(mode.replace("_", " "), ignore_case=True)


THREE_CANVAS = "canvas[data-engine^='three.js']"
_FADED_IN = "canvas => getComputedStyle(canvas).opacity === '1'"  # viser: connected, its scene arriving


def test_no_token_in_any_url_and_the_scene_tab_loads_the_viewer_through_the_service(live_service, page):
    """The event stream opens with a ticket (no token in a WebSocket URL, where proxies log it), and
    the 3D scene's iframe loads ``/viewer/?ticket=``: exchanged for the cookie (the frame ends at
    ``/viewer/``), with which viser's page opens its WebSocket through the service."""
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens["observer"])
    page.click("#signin")
    page.click(".tab[data-tab=scene]")
    page.wait_for_function("() => (document.querySelector('#viewer-full').src || '').includes('/viewer/?ticket=')")
    page.frame_locator("#viewer-full").locator(THREE_CANVAS).wait_for(state="visible", timeout=60_000)
    inner = next(f for f in page.frames if "/viewer/" in f.url)
    canvas = inner.locator(THREE_CANVAS).element_handle()
    inner.wait_for_function(_FADED_IN, arg=canvas, timeout=60_000)  # its WebSocket is through: the scene comes
    # The ticket left the frame's URL (viser adds its WebSocket's, derived from the page's: /viewer).
    assert inner.url.startswith(f"{live_service.url}/viewer/") and "ticket" not in inner.url, inner.url
    assert sockets and all("token=" not in u for u in sockets), sockets
    assert any(u.startswith(live_service.url.replace("http", "ws") + "/api/v1/events?ticket=") for u in sockets), (
        sockets
    )
