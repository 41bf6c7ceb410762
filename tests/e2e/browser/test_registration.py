"""The registration step in a real browser on the real service (``--sim``): the whole step through
the page alone — the simulated patient loaded (its mesh uploaded as a user would), the pointer
pivot-calibrated, every fiducial and check point digitised (the simulated pointer is put on each
planned point, then measured from rendered stereo images), registered, the worst fiducial excluded
and re-fitted, accepted. The numbers the page shows are the API's, the accepted pose is within a
few predicted TRE of the simulator's truth at every target, and the 3D scene shows it.

The 3D scene is not loaded beside the step here (its WebGL start-up on SwiftShader holds the page
for 10-30 s on a busy machine); ``benchmarks/screenshots_registration.py`` walks the same step
(:func:`walk_registration`) with it for the README's pictures.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from .browser_support import shot

#: How far (in predicted RMS TRE) the accepted pose may put a target from where the truth puts
#: it. The prediction covers the digitised points' noise (the camera's covariances); the pivot
#: calibration's own error moves every digitised point alike and is not in it, hence "a few".
TRE_FACTOR = 4.0
STEP_TIMEOUT_MS = 120_000  # a pivot or a digitise renders and measures stereo pairs: slow on a busy machine


def sign_in(page, live_service, role: str, expect) -> None:
    page.goto(f"{live_service.url}/")
    page.fill("#token", live_service.tokens[role])
    page.click("#signin")
    expect(page.locator("#who")).to_contain_text(f"Signed in as {role}")


def real_errors(errors: list[str]) -> list[str]:
    """Console errors but the browser's own line for an answer the page handles: 404 (no
    registration in force yet), 409 (the simulated pointer's board out of view, placed again) and
    422 (the broken mesh the test uploads, refused with its reason)."""
    return [e for e in errors if not re.search(r"Failed to load resource: .* status of (404|409|422)", e)]


def _mm(text: str) -> float:
    return float(re.match(r"\s*([0-9.]+)", text).group(1))


def _registration_id(page) -> int:
    return int(re.search(r"Registration (\d+)", page.locator("#register-status").text_content()).group(1))


@dataclass(frozen=True)
class Walked:
    plan: dict  # GET /sim/patient
    first_id: int  # the first fit
    refit_id: int  # the re-fit without the worst fiducial, accepted
    worst: int  # the fiducial excluded
    checks: int  # check points digitised


def walk_registration(page, live_service, expect, *, signed_in: bool = False) -> Walked:
    """The registration step through the page as admin (signed in first unless ``signed_in``, with
    the tab open): simulated patient, pivot, fiducials and check points digitised, register,
    exclude the worst fiducial, re-fit, accept."""
    if not signed_in:
        sign_in(page, live_service, "admin", expect)
        page.click(".tab[data-tab='registration']")
    with live_service.api("admin") as api:
        plan = api.get("/sim/patient").json()
    n = len(plan["fiducials_model"])

    # 1-2. The simulated patient: its mesh stored as a model, its plan in the tables.
    page.click("#sim-patient")
    expect(page.locator("#model-info")).to_contain_text("patient.stl", timeout=STEP_TIMEOUT_MS)
    expect(page.locator("#fiducial-table tbody tr")).to_have_count(n)
    expect(page.locator("#plan-info")).to_contain_text(f"{n} fiducials")

    # 3. Pivot calibration, then every fiducial and the check points digitised.
    page.click("#pivot")
    expect(page.locator("#pointer-status")).to_contain_text("calibrated (pivot RMS", timeout=STEP_TIMEOUT_MS)
    page.click("#digitise-all")
    expect(page.locator("#fiducial-table tbody tr.digitised")).to_have_count(n, timeout=STEP_TIMEOUT_MS)
    # The simulated pointer's board may stay out of view at a check point near the image's edge
    # (the page then names it and goes on): those digitised are the ones checked.
    page.click("#digitise-checks")
    expect(page.locator("#register")).to_be_enabled(timeout=STEP_TIMEOUT_MS)  # the run is over
    checks = int(re.match(r"(\d+) of", page.locator("#checks-info").text_content()).group(1))

    # 4. Register; exclude the worst fiducial and re-fit: a new registration, its residual still shown.
    page.click("#register")
    expect(page.locator("#register-status")).to_contain_text("proposed", timeout=STEP_TIMEOUT_MS)
    first_id = _registration_id(page)
    residuals = [_mm(t) for t in page.locator("#residual-table td.residual").all_text_contents()]
    assert len(residuals) == n
    worst = int(np.argmax(residuals))
    page.locator(f"#residual-table tbody tr[data-index='{worst}'] input.exclude").check()
    page.click("#refit")
    expect(page.locator("#register-status")).not_to_contain_text(f"Registration {first_id} ", timeout=STEP_TIMEOUT_MS)
    expect(page.locator(f"#residual-table tbody tr[data-index='{worst}']")).to_have_class(re.compile("excluded"))
    refit_id = _registration_id(page)

    # 5. Accept: in force.
    page.click("#reg-accept")
    expect(page.locator("#reg-in-force")).to_contain_text(f"In force: registration {refit_id}", timeout=30_000)
    return Walked(plan, first_id, refit_id, worst, checks)


def _file(name: str, data: bytes, mime: str = "application/octet-stream") -> dict:
    return {"name": name, "mimeType": mime, "buffer": data}


def test_register_the_simulated_patient_exclude_refit_accept(live_service, page, expect, console_errors):
    # Files first, as a user without the simulator would load them: a point file fills the plan;
    # a malformed one and an unreadable mesh are refused with their reason in the page.
    sign_in(page, live_service, "admin", expect)
    page.click(".tab[data-tab='registration']")
    good = b'{"points": [[0, 0, 0], [40, 0, 0], [0, 40, 0], [0, 0, 40]], "names": ["a", "b", "c", "d"]}'
    page.set_input_files("#fiducials-file", _file("fiducials.json", good, "application/json"))
    expect(page.locator("#plan-info")).to_contain_text("4 fiducials")
    expect(page.locator("#fiducial-table tbody tr td:first-child")).to_have_text(["a", "b", "c", "d"])
    bad = b'{"points": [[0, 0, 0], [1, 2]]}'
    page.set_input_files("#targets-file", _file("targets.json", bad, "application/json"))
    expect(page.locator("#notice")).to_contain_text("targets.json: points[1] must be three finite numbers")
    page.set_input_files("#model-file", _file("broken.stl", b"solid nothing here"))
    expect(page.locator("#notice")).to_contain_text("model:")
    expect(page.locator("#model-info")).to_have_text("no model loaded")

    w = walk_registration(page, live_service, expect, signed_in=True)
    assert w.refit_id != w.first_id
    assert w.checks >= min(len(w.plan["check_points_model"]), 2), page.locator("#notice").text_content()
    expect(page.locator("#reg-stepper li.done")).to_have_count(5)
    shot(page, "accepted")

    with live_service.api("admin") as api:
        reg = api.get("/registration").json()
        truth = api.get("/sim/truth").json()
        viewer = api.get("/viewer").json()
        first = api.get(f"/registrations/{w.first_id}").json()
    assert reg["id"] == w.refit_id and reg["state"] == "accepted" and reg["excluded"] == [w.worst]
    assert first["state"] == "proposed" and first["excluded"] == []
    # The page's numbers are the API's.
    expect(page.locator("#reg-fre")).to_have_text(f"{reg['fre_mm']:.3f} mm")
    names = page.locator("#tre-table tbody td:first-child").all_text_contents()
    values = [_mm(t) for t in page.locator("#tre-table td.tre").all_text_contents()]
    assert dict(zip(names, values, strict=True)) == {k: round(v, 3) for k, v in reg["predicted_tre_mm"].items()}
    shown = [_mm(t) for t in page.locator("#residual-table td.residual").all_text_contents()]
    np.testing.assert_array_equal([r for i, r in enumerate(shown) if i != w.worst], np.round(reg["residuals_mm"], 3))
    assert shown[w.worst] == round(reg["excluded_residuals_mm"][str(w.worst)], 3)
    checks = [_mm(t) for t in page.locator("#check-table td.check").all_text_contents()]
    assert len(checks) == len(reg["check_points"]) == w.checks
    assert checks == [round(c["error_mm"], 3) for c in reg["check_points"]]
    if w.checks:
        expect(page.locator("#reg-check-rms")).to_have_text(f"{reg['check_rms_mm']:.3f} mm")
    # The accepted pose against the simulator's truth, at each target.
    T, T_true = np.asarray(reg["T_camera_model"]), np.asarray(truth["T_camera_model"])
    for name, p in w.plan["targets"].items():
        p = np.append(p, 1.0)
        err = float(np.linalg.norm((T @ p - T_true @ p)[:3]))
        assert err < TRE_FACTOR * reg["predicted_tre_mm"][name], (name, err, reg["predicted_tre_mm"])
    # The 3D scene shows the registration in force.
    assert viewer["registration"] == f"registration {w.refit_id} (accepted)"
    assert not real_errors(console_errors), console_errors
