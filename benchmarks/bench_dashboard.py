"""The dashboard in a real browser: how long a whole calibration takes a newcomer's clicks, and how
fast the banner shows an e-stop.

Run by hand: ``python benchmarks/bench_dashboard.py [--captures 30] [--presses 20] [--quick] [--out DIR]``;
results in ``benchmarks/results/dashboard.md`` and ``.json`` (``--quick``: 10 captures and 5 presses,
a smoke check, written to a new temporary folder unless ``--out`` is given). The real
``hybridcal serve --sim`` and Debian's Chromium (headless, SwiftShader) through Playwright, on the
same machine, the browser at normal priority (as a newcomer runs it: nothing reniced).

1. *Procedure*: sign in → new session → calibrating → capture all (N poses) → solve → activate,
   through the page's buttons only; the wall time of each stage, the presses of Calibrating it
   took (a stale tracked pose holds the motion inside calibrating and the capture goes on by
   itself: one press), and the holds on the way (from the audit). The issue's bar: one press and
   a whole calibration in under two minutes.
2. *E-stop → banner*: the time from the button's click (in the page) until the banner shows
   ``fault``; and from another tool's ``POST /mode/estop`` until the banner shows it (the event
   stream's path: supervisor → audit → WebSocket → page). Medians and 95th percentiles.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path[:0] = [str(common.ROOT), str(common.ROOT / "tests" / "e2e" / "process")]

from tests.e2e.browser.browser_support import VIEWPORT, launch, start_service  # noqa: E402

MAX_PRESSES = 10
QUICK = {"captures": 10, "presses": 5}  # 10 captures: what the browser tests solve (a determined, converged solve)

CLICK_TO_BANNER = """async () => {
  const banner = document.querySelector('#banner');
  const seen = new Promise(r => new MutationObserver((_, o) => {
    if (banner.className === 'fault') { o.disconnect(); r(performance.now()); }
  }).observe(banner, {attributes: true}));
  const t0 = performance.now();
  document.querySelector('#estop').click();
  return (await seen) - t0;
}"""

WATCH_FOR_FAULT = """() => {
  const banner = document.querySelector('#banner');
  window.__faultAt = null;
  new MutationObserver((_, o) => {
    if (banner.className === 'fault') { o.disconnect(); window.__faultAt = performance.timeOrigin + performance.now(); }
  }).observe(banner, {attributes: true});
}"""


def quantiles(xs: list[float]) -> dict:
    """n, median, 95th percentile (the nearest sample, not interpolated) and max of ``xs`` (ms)."""
    return common.summary(xs, ("n", "median", "p95", "max"), unit="", method="nearest")


def procedure(page, svc, captures: int) -> dict:
    stages: dict[str, float] = {}
    t = time.perf_counter()

    def stage(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        stages[name] = now - t
        t = now

    page.goto(f"{svc.url}/")
    page.fill("#token", svc.tokens["admin"])
    page.click("#signin")
    page.wait_for_selector("#board-status:has-text('seen in both images')", timeout=30_000)
    stage("sign in, camera check")
    page.click("#new-session")
    page.wait_for_selector("#session-info:has-text('0 poses')")
    page.fill("#target", str(captures))
    with svc.api("observer") as api:
        audit_from = api.get("/audit", params={"limit": 1}).json()["total"]
    presses = 0
    while True:
        if page.locator("#banner").get_attribute("class") != "calibrating":
            if presses >= MAX_PRESSES:
                raise RuntimeError(f"{presses} presses of Calibrating: the procedure keeps dropping out of it")
            page.locator(".mode-req[data-target='calibrating']").click(timeout=30_000)
            page.wait_for_selector("#banner.calibrating")
            presses += 1
        page.locator("#capture-all").click(timeout=10_000)
        page.wait_for_function(
            """n => document.querySelector('#capture-count').textContent.startsWith(n + ' of')
                   || document.querySelector('#banner').className !== 'calibrating'""",
            arg=captures,
            polling=250,
            timeout=captures * 30_000,
        )
        if page.locator("#capture-count").text_content().startswith(f"{captures} of"):
            break
        page.wait_for_selector("#capture-stop:disabled", timeout=30_000)
    with svc.api("observer") as api:
        entries = api.get("/audit", params={"offset": audit_from, "limit": 1000}).json()["entries"]
    holds = sum(e["event"] == "tracking_stale" and e["from"] == e["to"] == "calibrating" for e in entries)
    stage(f"capture {captures} poses")
    page.click("#solve")
    page.wait_for_selector("#param-table td.sigma", timeout=60_000)
    page.wait_for_selector("#activate:enabled", timeout=30_000)
    stage("solve, review")
    page.click("#activate")
    page.wait_for_selector("#in-force:has-text('In force: result')")
    stage("activate")
    return {"stages_s": stages, "total_s": sum(stages.values()), "presses": presses, "holds": holds}


def estop_latency(page, svc, presses: int) -> dict:
    import httpx

    admin = httpx.Client(
        base_url=f"{svc.url}/api/v1", headers={"Authorization": f"Bearer {svc.tokens['admin']}"}, timeout=10
    )

    def back_to_standby() -> None:
        assert admin.post("/mode/reset").status_code == 200
        page.wait_for_selector("#banner.standby", timeout=10_000)

    if page.locator("#banner").get_attribute("class") != "standby":
        admin.post("/mode", json={"target": "standby"})
        page.wait_for_selector("#banner.standby", timeout=10_000)
    click, remote = [], []
    for _ in range(presses):
        click.append(page.evaluate(CLICK_TO_BANNER))
        back_to_standby()
        page.evaluate(WATCH_FOR_FAULT)
        t0 = time.time() * 1000
        assert admin.post("/mode/estop", json={"reason": "benchmark"}).status_code == 200
        page.wait_for_function("window.__faultAt !== null", polling=5, timeout=10_000)
        remote.append(page.evaluate("window.__faultAt") - t0)
        back_to_standby()
    return {"click_to_banner_ms": quantiles(click), "api_to_banner_ms": quantiles(remote)}


def render_markdown(res: dict, *, captures: int, presses: int, generated: str) -> str:
    """The report: the procedure's stages against the 2-minute bar, and the e-stop's paths to the banner."""
    m, src, proc, lat = res["machine"], res["source"], res["procedure"], res["estop"]
    stages = [[k, f"{v:.1f}"] for k, v in proc["stages_s"].items()]
    stages.append(["**total**", f"**{proc['total_s']:.1f}** ({common.verdict(proc['total_s'] < 120)})"])
    paths = [
        [name, q["n"], f"{q['median']:.1f}", f"{q['p95']:.1f}", f"{q['max']:.1f}"]
        for name, q in (
            ("click on the page's e-stop → banner shows fault", lat["click_to_banner_ms"]),
            ("`POST /mode/estop` from another tool → banner (event stream)", lat["api_to_banner_ms"]),
        )
    ]
    md = [
        "# Dashboard benchmark: a whole calibration through the page, and the e-stop on the banner",
        "",
        f"Generated by `python benchmarks/bench_dashboard.py --captures {captures} --presses "
        f"{presses}` on {generated} in {res['seconds']:.0f} s.",
        "",
        f"- Machine: nproc = {m['nproc']} ({m['processor']}, {m['platform']}), shared; CPython {m['python']}.",
        f"- Code: commit {src['git_commit']}, frontend/ modified: {src['frontend_modified']}.",
        "- The real service (`--sim`, real time: the tracking process at 30 Hz) and Debian's Chromium"
        " headless (SwiftShader) on the same 2 cores, the browser at normal priority.",
        "",
        f"## 1. Procedure ({captures} captures), targets: one press of Calibrating, under 2 minutes",
        "",
        common.md_table(["stage", "seconds"], stages),
        "",
        f"Presses of Calibrating: **{proc.get('presses', '–')}** ({common.verdict(proc.get('presses') == 1)}). "
        f"Stale-tracking holds inside calibrating (the capture went on by itself): {proc['holds']}.",
        "",
        "## 2. E-stop on the banner",
        "",
        common.md_table(["path", "n", "median (ms)", "p95 (ms)", "max (ms)"], paths),
    ]
    return "\n".join(md) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--captures", type=int, default=None, help="poses of the procedure (default 30, 10 with --quick)")
    ap.add_argument("--presses", type=int, default=None, help="e-stops per path (default 20, 5 with --quick)")
    ap.add_argument("--quick", action="store_true", help="a smoke check, written to a temporary folder")
    ap.add_argument("--out", type=Path, default=None, help="directory for dashboard.md/.json (default results/)")
    args = ap.parse_args()
    captures = args.captures or (QUICK["captures"] if args.quick else 30)
    presses = args.presses or (QUICK["presses"] if args.quick else 20)
    from playwright.sync_api import sync_playwright

    started = time.time()
    with tempfile.TemporaryDirectory() as tmp:
        svc = start_service(Path(tmp), log=Path(tmp) / "server.log")
        try:
            with sync_playwright() as p:
                browser = launch(p)
                page = browser.new_page(viewport=VIEWPORT)
                proc = procedure(page, svc, captures)
                lat = estop_latency(page, svc, presses)
                browser.close()
        finally:
            svc.server.kill_group()
    res = {
        "machine": common.machine_info(),
        "source": common.source_info("frontend"),
        "procedure": proc,
        "estop": lat,
        "seconds": time.time() - started,
    }
    text = render_markdown(res, captures=captures, presses=presses, generated=common.utc_stamp())
    print(text)
    # A quick run's numbers are no results: a new temporary folder, never benchmarks/results/ unless asked.
    out = args.out or (Path(tempfile.mkdtemp(prefix="bench-dashboard-")) if args.quick else common.RESULTS_DIR)
    common.write_results(out, "dashboard", text, res)


if __name__ == "__main__":
    main()
