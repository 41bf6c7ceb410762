"""Fixtures of the browser tests: the real service and Debian's chromium through Playwright.

- ``live_service`` (package): one ``hybridcal serve --sim`` on free loopback ports with a temporary
  data dir; ``.url`` (dashboard and API), ``.viewer_url(role)`` (the viser client through
  ``/viewer/``, with a fresh ticket), ``.tokens[role]``,
  ``.api(role)`` (an httpx client on ``/api/v1``).
- ``browser`` (package): chromium, launched once for the tests of this folder.
- ``page`` (function): a new context and page (1400 x 900) per test; screenshotted (full page) into
  ``build/test-artifacts/browser/<test-name>.png`` at the end, pass or fail.
- ``console_errors`` (function): the page's console errors and uncaught exceptions, as strings.
- ``expect`` (package): Playwright's ``expect`` (imported only once chromium and Playwright are
  known to be there, so that a machine without them skips instead of failing to collect).

Without chromium (or Playwright) the tests are skipped with the reason; with
``HYBRIDCAL_REQUIRE_BROWSER=1`` (``.ci/run``) they fail instead. ``HYBRIDCAL_CHROMIUM`` picks another
chromium (``/nonexistent`` hides it).

Everything is package-scoped (this folder is a package for that) and ends with the folder's last
test: the simulated service uses half a core, and Playwright's sync API marks its asyncio loop as
the thread's running loop for as long as it lives, which would break ``asyncio.run`` in later tests.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from .browser_support import (
    VIEWPORT,
    LiveService,
    artifact_path,
    browser_required,
    chromium_path,
    chromium_problem,
    launch,
    launch_failure,
    register_page,
    screenshot_page,
    start_service,
)

_HERE = Path(__file__).parent
#: Playwright's default timeout for one page action (30 s): the viser client's first frames on
#: SwiftShader keep the page busy for 5-30 s on a loaded 2-core machine, and a click or a
#: screenshot waits for it.
PAGE_TIMEOUT_MS = 60_000
EXPECT_TIMEOUT_MS = 20_000


def pytest_collection_modifyitems(config, items):
    for item in items:  # this hook sees the whole session's items
        if item.path.is_relative_to(_HERE):
            item.add_marker(pytest.mark.browser)


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item, call):
    report = yield
    if item.path.is_relative_to(_HERE):
        setattr(item, f"_report_{report.when}", report)  # the page fixture's teardown reads the outcome
    return report


def _unavailable(reason: str, details: str = ""):
    if browser_required():
        message = f"HYBRIDCAL_REQUIRE_BROWSER is set, but the browser tests cannot run: {reason}"
        pytest.fail(f"{message}\n{details}".rstrip(), pytrace=False)
    pytest.skip(f"browser tests skipped: {reason}")


@pytest.fixture(scope="package")
def browser() -> Iterator:
    """Chromium (headless, SwiftShader WebGL) under Playwright's sync API, for this folder's tests."""
    problem = chromium_problem()
    if problem:
        _unavailable(problem)
    from playwright.sync_api import Error, sync_playwright

    with sync_playwright() as p:
        try:
            b = launch(p)
        except Error as exc:
            failure = exc  # reported outside the handler, without "during handling ... another exception"
        else:
            failure = None
        if failure is not None:
            _unavailable(f"{chromium_path()} did not start under Playwright: {launch_failure(failure)}", str(failure))
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="package")
def live_service(browser, tmp_path_factory) -> Iterator[LiveService]:
    """The real service (``--sim``) with a token per role. Requests ``browser`` so that a machine
    without chromium skips before a server is started. A perfect simulated arm: the guided
    calibration's walk compares the identified ``T_a`` with the simulator's truth, which a built
    arm's errors bend (as ``tests/app/api/test_guided.py``)."""
    data_dir = tmp_path_factory.mktemp("browser-service")
    svc = start_service(data_dir, log=data_dir / "server.log", env={"HYBRIDCAL_SIM_ARM_ERRORS": "0"})
    try:
        yield svc
    finally:
        svc.server.kill_group()


@pytest.fixture
def _page_and_console(browser, request) -> Iterator[tuple]:
    context = browser.new_context(viewport=VIEWPORT)
    context.set_default_timeout(PAGE_TIMEOUT_MS)
    page = context.new_page()
    register_page(page, request.node.name)
    errors: list[str] = []
    page.on("console", lambda msg: errors.append(f"console.error: {msg.text}") if msg.type == "error" else None)
    page.on("pageerror", lambda exc: errors.append(f"uncaught: {exc}"))
    try:
        yield page, errors
    finally:
        path = artifact_path(page)
        try:
            screenshot_page(page, path)  # the full page
            saved = f"screenshot: {path}"
        except Exception as exc:  # a crashed or closed page: report it, keep the test's own outcome
            saved = f"no screenshot ({type(exc).__name__}: {exc})"
        failed = any(getattr(getattr(request.node, f"_report_{w}", None), "failed", False) for w in ("setup", "call"))
        if failed:
            console = "\n".join(errors) or "(no console errors)"
            request.node.add_report_section("teardown", "browser", f"{saved}\n{console}")
        context.close()


@pytest.fixture
def page(_page_and_console):
    """A new page (own context, 1400 x 900), screenshotted into build/test-artifacts/browser/ at the end."""
    return _page_and_console[0]


@pytest.fixture
def console_errors(_page_and_console) -> list[str]:
    """The page's console errors (``console.error: ...``) and uncaught exceptions (``uncaught: ...``)."""
    return _page_and_console[1]


@pytest.fixture(scope="package")
def expect(browser):
    """``playwright.sync_api.expect``: assertions that retry until they hold, here for up to
    ``EXPECT_TIMEOUT_MS`` (Playwright's 5 s default is too short for a shared 2-core machine
    where the page, the service and the other worker compete; a wrong state still fails, later)."""
    from playwright.sync_api import expect

    expect.set_options(timeout=EXPECT_TIMEOUT_MS)
    return expect
