"""The dashboard at ``/`` in a real browser: an observer signs in and the banner shows the mode."""

from __future__ import annotations


def test_observer_signs_in_and_sees_the_mode(live_service, page, expect):
    with live_service.api("observer") as api:
        mode = api.get("/mode").json()["mode"]  # "standby" on a fresh service
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens["observer"])
    page.click("#signin")
    expect(page.locator("#banner #mode")).to_have_text(mode.replace("_", " "), ignore_case=True)
