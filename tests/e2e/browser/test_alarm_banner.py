"""The alarms in the banner, flooded: 25 e-stop and reset cycles from another tool (REST, as a
technician) while the page is open.

However many alarm lines there are, the banner keeps its own space above the page and never lies
over a control: the alarm list shows a few lines and scrolls inside, and the capture and solve
buttons, scrolled into view at the top, middle or bottom of the page, are what the pointer hits at
their centre (the layout test holds whether the service coalesces alarms or lists every repeat).
The service coalesces the alarms of one kind: the second test checks the one line with its count.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from .browser_support import shot

ESTOPS = 25
#: The alarm list shows at most this many lines (frontend/app.css); more scroll inside it.
VISIBLE_ALARM_LINES = 3
#: How long the page may take to show the flood (it is usually there within a second).
CATCH_UP_MS = 30_000
#: The controls a flooded banner once lay over (the user's report: the Solve button).
CONTROLS = ("#capture-one", "#capture-all", "#solve")

#: Scrolls ``selector`` into view (``block``: where in the scroller) and says what the pointer hits
#: at its centre: ``covered`` is null when that is the element or inside it, else what lies there.
HIT_AT_CENTRE = """([selector, block]) => {
  const el = document.querySelector(selector);
  el.scrollIntoView({block, inline: 'nearest'});
  const r = el.getBoundingClientRect();
  const x = r.left + r.width / 2, y = r.top + r.height / 2;
  const inView = y >= 0 && y < window.innerHeight && x >= 0 && x < window.innerWidth;
  const hit = document.elementFromPoint(x, y);
  const name = (e) => e && e.tagName.toLowerCase() + (e.id ? '#' + e.id : '') + (e.className ? '.' + e.className : '');
  return {
    inView, y: Math.round(y),
    covered: hit && (hit === el || el.contains(hit)) ? null : name(hit),
    bannerBottom: document.querySelector('#top').getBoundingClientRect().bottom,
    top: r.top,
  };
}"""

ALARM_LIST_GEOMETRY = """() => {
  const list = document.querySelector('#alarm-list');
  const line = parseFloat(getComputedStyle(list).lineHeight);
  return {height: list.getBoundingClientRect().height, scrollHeight: list.scrollHeight, line,
          lines: list.children.length, banner: document.querySelector('#top').getBoundingClientRect().height};
}"""


def _sign_in(page, live_service, role: str, expect) -> None:
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens[role])
    page.click("#signin")
    expect(page.locator("#who")).to_contain_text(f"Signed in as {role}")
    expect(page.locator("#live")).to_have_text("live", timeout=CATCH_UP_MS)  # the event stream is connected


@pytest.fixture
def technician(live_service) -> Iterator:
    """The technician's API client, with no unacknowledged alarm before and after the test (an
    unacknowledged e-stop alarm would keep the later tests out of calibrating)."""
    with live_service.api("technician") as api:
        assert api.post("/alarms/acknowledge").status_code == 200
        try:
            yield api
        finally:
            api.post("/mode/reset")  # if the test stopped in fault; refused (409) otherwise
            api.post("/alarms/acknowledge")


def _flood(api) -> list[dict]:
    """``ESTOPS`` e-stop and reset cycles; returns the unacknowledged alarms ``GET /mode`` then lists."""
    for k in range(1, ESTOPS + 1):
        stop = api.post("/mode/estop", json={"reason": f"alarm flood {k} of {ESTOPS}"})
        assert stop.status_code == 200, stop.text
        reset = api.post("/mode/reset")
        assert reset.status_code == 200, reset.text
    alarms = [a for a in api.get("/mode").json()["alarms"] if not a.get("acknowledged")]
    assert sum(a.get("count", 1) for a in alarms if a["name"] == "estop") >= ESTOPS, alarms
    return alarms


def test_a_flood_of_alarms_never_covers_the_controls(live_service, page, expect, technician):
    _sign_in(page, live_service, "technician", expect)
    alarms = _flood(technician)  # while the page is open: the banner follows the mode events

    lines = page.locator("#alarm-list li")
    # 25 today, 1 once the service coalesces them. The page catches up through its event stream and
    # GET /mode; on the loaded 2-core test machine the low-priority browser may take a while.
    expect(lines).to_have_count(len(alarms), timeout=CATCH_UP_MS)
    latest = f"alarm flood {ESTOPS} of {ESTOPS}"  # on the first line, in view
    expect(lines.first).to_contain_text(latest, timeout=CATCH_UP_MS)
    shot(page, "flooded", full_page=False)

    geometry = page.evaluate(ALARM_LIST_GEOMETRY)
    assert geometry["height"] <= VISIBLE_ALARM_LINES * geometry["line"] + 1, geometry
    if geometry["lines"] > VISIBLE_ALARM_LINES:  # the rest are still there, scrolled to, and said so
        assert geometry["scrollHeight"] >= geometry["lines"] * geometry["line"] - 1, geometry
        hidden = geometry["lines"] - VISIBLE_ALARM_LINES
        expect(page.locator("#alarm-more")).to_have_text(f"{geometry['lines']} alarms · scroll for {hidden} more")
    else:
        expect(page.locator("#alarm-more")).to_be_hidden()

    for selector in CONTROLS:
        for block in ("start", "center", "end"):
            hit = page.evaluate(HIT_AT_CENTRE, [selector, block])
            where = f"{selector} scrolled to the {block}: {hit}"
            assert hit["inView"], where
            assert hit["covered"] is None, where
            assert hit["top"] >= hit["bannerBottom"] - 1, where  # below the banner (to a pixel), not under it
    page.evaluate("() => document.querySelector('#solve').scrollIntoView({block: 'start'})")
    shot(page, "solve-under-the-flooded-banner", full_page=False)


def test_repeated_alarms_show_as_one_line_with_their_count(live_service, page, expect, technician):
    """The service coalesces the alarms of one kind (``count`` and ``first_time`` in ``GET /mode``);
    the page shows them as one line with the count and the first and last time."""
    alarms = _flood(technician)
    (counted,) = [a for a in alarms if a["name"] == "estop"]  # one alarm for the kind ...
    assert counted["count"] == ESTOPS, counted  # ... counting the e-stops since the acknowledgement
    _sign_in(page, live_service, "technician", expect)
    estop = page.locator("#alarm-list li", has_text="estop")
    expect(estop).to_have_count(1, timeout=CATCH_UP_MS)
    expect(estop).to_contain_text(f"×{ESTOPS}")
    expect(estop).to_contain_text(f"alarm flood {ESTOPS} of {ESTOPS}")  # the latest reason
    expect(estop).to_contain_text("first ")
    expect(estop).to_contain_text(" · last ")
    shot(page, "coalesced", full_page=False)
