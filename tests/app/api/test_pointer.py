"""The tracked pointer through the API (``/pointer``, ``/sim/pointer``) on the in-process simulator.

The simulated pointer's board is rendered and measured by the real ChArUco front end: the tests
compare the digitised tip with the simulation's truth (``app.state.pointer.simulated``).
"""

from __future__ import annotations

import numpy as np
import pytest

from app.auth import PERMISSIONS, ROLES

from .service_support import Service

IN_VIEW = [25.0, -15.0, 805.0]  # near where the simulated patient lies (~800 mm from the camera)


def _sim(svc: Service):
    return svc.app.state.pointer.simulated


def test_before_a_pivot_the_pointer_is_seen_but_refuses_to_digitise(service):
    svc = service
    r = svc.get("/pointer")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["tracked"] is True and body["calibrated"] is False and body["tip_offset_mm"] is None
    assert body["tool"]["kind"] == "charuco" and body["tool"]["dictionary"] == "DICT_4X4_50"
    r = svc.post("/pointer/digitise", role="surgeon", json={"frames": 2})
    assert r.status_code == 409 and r.json()["code"] == "pointer_not_calibrated", r.text


def test_pivot_then_touch_and_digitise_close_to_the_truth(service):
    svc = service
    r = svc.post("/pointer/pivot", role="technician", json={"poses": 12})
    assert r.status_code == 200, r.text
    cal = r.json()
    assert cal["n_poses"] == 12 and len(cal["residuals_mm"]) == 12
    assert cal["operator"] == svc.actor("technician")
    true_offset = _sim(svc).tip_offset_mm
    # The nominal offset is off by ~1.8 mm (the simulated pointer's bent tip): the pivot finds the real one.
    assert np.linalg.norm(np.asarray(cal["tip_offset_mm"]) - true_offset) < 0.5, (cal, true_offset)
    assert 0 < cal["rms_mm"] < 0.5
    assert svc.get("/pointer").json()["calibrated"] is True

    errors = []
    for point in ([0.0, 10.0, 790.0], [-40.0, -30.0, 820.0]):
        r = svc.post("/sim/pointer", role="surgeon", json={"touch_camera_mm": point})
        assert r.status_code == 200 and r.json()["in_view"] is True, r.text
        assert np.allclose(r.json()["tip_camera_mm"], point)
        r = svc.post("/pointer/digitise", role="surgeon", json={"frames": 3})
        assert r.status_code == 200, r.text
        d = r.json()
        assert d["n_frames"] == 3 and 0 < d["tool_rms_mm"] < 0.5
        cov = np.asarray(d["covariance_mm2"])
        assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)
        # The parts a registration keeps apart add up to it: the camera's, and the shared tip offset's.
        R, S = np.asarray(d["R_camera_pointer"]), np.asarray(d["tip_offset_covariance_mm2"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
        assert np.allclose(np.asarray(d["measurement_covariance_mm2"]) + R @ S @ R.T, cov, rtol=1e-9, atol=1e-12)
        angle = np.degrees(np.arccos(np.clip((np.trace(R.T @ _sim(svc).T_camera_pointer[:3, :3]) - 1) / 2, -1, 1)))
        assert angle < 1.0  # the pointer's orientation, as it touched
        errors.append(np.linalg.norm(np.asarray(d["point_camera_mm"]) - point))
    assert max(errors) < 1.0, errors  # FLE is ~0.2 mm (benchmarks/results/pointer.md)

    # The tip reported with the state is where the pointer is.
    state = svc.get("/pointer").json()
    assert state["tracked"] and np.linalg.norm(np.asarray(state["tip_camera_mm"]) - _sim(svc).tip_camera_mm) < 1.0
    T = np.asarray(state["T_camera_pointer"])
    assert np.allclose(T[:3, :3] @ cal["tip_offset_mm"] + T[:3, 3], state["tip_camera_mm"])


def test_a_pointer_out_of_view_is_not_visible(service):
    svc = service
    assert svc.post("/pointer/pivot", json={"poses": 6}).status_code == 200
    r = svc.post("/sim/pointer", json={"touch_camera_mm": [900.0, 0.0, 800.0]})  # far right of both images
    assert r.status_code == 200 and r.json()["in_view"] is False
    r = svc.post("/pointer/digitise", json={"frames": 2})
    assert r.status_code == 409 and r.json()["code"] == "pointer_not_visible", r.text
    assert svc.get("/pointer").json()["tracked"] is False
    # A pivot needs the board too; the calibration in force is kept.
    r = svc.post("/pointer/pivot", json={"poses": 4})
    assert r.status_code == 409 and r.json()["code"] == "pointer_not_visible", r.text
    assert svc.get("/pointer").json()["calibrated"] is True


def test_bad_input_and_the_simulated_patient(service):
    for body in ({}, {"touch_camera_mm": [1, 2]}, {"touch_camera_mm": [0, 0, 800], "touch_model_mm": [0, 0, 0]},
                 {"touch_camera_mm": [0, "x", 800]}, {"touch_camera_mm": [0, 0, 0]},
                 {"touch_camera_mm": [1e300, 0, 800]}):  # fmt: skip
        r = service.post("/sim/pointer", json=body)
        assert r.status_code == 422, (body, r.text)
    for path, body in (("/pointer/pivot", {"poses": 3}), ("/pointer/digitise", {"frames": 0}),
                       ("/pointer/digitise", {"frames": 2, "extra": 1})):  # fmt: skip
        assert service.post(path, json=body).status_code == 422, (path, body)
    patient = getattr(service.app.state.runtime.hardware, "patient", None)
    r = service.post("/sim/pointer", json={"touch_model_mm": [0.0, 0.0, 60.0]})
    if patient is None:
        assert r.status_code == 404 and r.json()["detail"] == "no simulated patient", r.text
    else:
        want = patient.T_camera_model[:3, :3] @ [0.0, 0.0, 60.0] + patient.T_camera_model[:3, 3]
        assert r.status_code == 200 and np.allclose(r.json()["tip_camera_mm"], want), r.text


@pytest.mark.parametrize("role", ROLES)
def test_roles(service, role):
    assert service.get("/pointer", role=role).status_code == 200
    r = service.post("/sim/pointer", role=role, json={"touch_camera_mm": IN_VIEW})
    assert r.status_code == (200 if role in PERMISSIONS["pointer"] else 403), r.text
    assert PERMISSIONS["pointer"] == {"surgeon", "technician", "admin"}
