"""Registration of the patient's anatomy through the service (contract §9, docs/registration.md "Service").

The simulated patient (``calib_core.anatomy.phantom.Patient``, the runtime's ``Hardware.patient``)
gives the plan (``GET /sim/patient``, its STL) and the truth (``GET /sim/truth``); the measured
fiducials are its fiducials with its stereo-like noise. Bone models, registrations, their
decisions (audited), model-frame regions placed by the registration in force, and restarts.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from app.db import RegistrationRow, open_database
from app.events import EventHub
from app.services.bone_models import BoneModelService
from app.services.regions import RegionService
from app.services.registrations import RESTORED, RegistrationService
from app.settings import Settings
from app.supervisor import Supervisor
from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.phantom import default_T_camera_model

from .service_support import running_service

pytestmark = pytest.mark.usefixtures("restore")

LATERAL_MM, DEPTH_RATIO = 0.1, 3.0  # the noise of the measured points (σ across / along the line of sight)


# --------------------------------------------------------------------------------- helpers
def _patient(service):
    return service.app.state.runtime.hardware.patient


def _noisy(service, model_points, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Model points measured in the camera frame with the patient's noise: (points, covariances)."""
    patient = _patient(service)
    cam = transform_points(patient.T_camera_model, np.asarray(model_points, float))
    C = patient.stereo_covariances(cam, LATERAL_MM, DEPTH_RATIO)
    return patient.noisy(cam, C, np.random.default_rng(seed)), C


def _model_id(service) -> int:
    if "model_id" not in service.state:
        stl = service.get("/sim/patient.stl")
        assert stl.status_code == 200 and stl.headers["content-type"] == "model/stl"
        r = service.post("/models", role="surgeon", params={"filename": "femur.stl"}, content=stl.content)
        assert r.status_code == 201, r.text
        service.state["model_id"] = r.json()["id"]
    return service.state["model_id"]


def _body(service, seed: int = 1, **extra) -> dict:
    plan = service.get("/sim/patient").json()
    Y, C = _noisy(service, plan["fiducials_model"], seed)
    chk, _ = _noisy(service, plan["check_points_model"], seed + 100)
    return {
        "model_fiducials": plan["fiducials_model"],
        "measured_fiducials": Y.tolist(),
        "fiducial_names": plan["fiducial_names"],
        "measured_covariances": C.tolist(),
        "targets": plan["targets"],
        "check_points": {"model": plan["check_points_model"], "measured": chk.tolist()},
        **extra,
    }


def _register(service, body: dict, role: str = "surgeon") -> dict:
    r = service.post("/registrations", role=role, json=body)
    assert r.status_code == 201, r.text
    return r.json()


def _count(service) -> int:
    return len(service.get("/registrations").json())


def _audit_since(service, total: int) -> list[dict]:
    return service.get("/audit", params={"offset": total, "limit": 1000}).json()["entries"]


def _withdraw_all(service) -> None:
    """No registration in force (the module's tests start from none)."""
    r = service.get("/registration")
    if r.status_code == 200:
        assert service.post(f"/registrations/{r.json()['id']}/reject").status_code == 200


# ----------------------------------------------------------------------------------- models
def test_a_bone_model_uploads_as_a_file_and_a_bad_file_stores_nothing(service):
    mid = _model_id(service)
    patient = _patient(service)
    model = service.get(f"/models/{mid}").json()
    assert model["name"] == "femur.stl" and model["operator"] == service.actor("surgeon")
    assert model["n_faces"] == len(patient.mesh.faces)
    mesh = service.get(f"/models/{mid}/mesh").json()
    V = np.array(mesh["vertices"])
    assert V.shape == (model["n_vertices"], 3) and np.array(mesh["faces"]).shape == (model["n_faces"], 3)
    # STL holds float32: the vertices are the phantom's to float32 rounding, the bounds the stored ones.
    lo, hi = np.array(model["bounds_mm"])
    np.testing.assert_allclose([lo, hi], [patient.mesh.vertices.min(0), patient.mesh.vertices.max(0)], atol=1e-4)
    np.testing.assert_array_equal([V.min(0), V.max(0)], [lo, hi])

    before = service.get("/models").json()
    bad = {
        "junk.stl": b"solid nothing\nthis is not an stl\n",
        "empty.stl": b"",
        "bone.xyz": b"1 2 3\n",
        "nan.obj": b"v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    }
    for name, data in bad.items():
        r = service.post("/models", role="surgeon", params={"filename": name}, content=data)
        assert r.status_code == 422, (name, r.text)
        assert isinstance(r.json()["detail"], str) and name in r.json()["detail"], r.json()
    assert service.get("/models").json() == before
    assert service.get("/models/999999").status_code == 404
    assert service.post("/models", role="technician", params={"filename": "a.stl"}, content=b"x").status_code == 403


# ---------------------------------------------------------------------------- registrations
def test_a_registration_of_the_simulated_patient_finds_the_truth(service):
    mid = _model_id(service)
    patient = _patient(service)
    rng = np.random.default_rng(5)
    S_model = patient.surface_points_model(30, rng)
    S, _ = _noisy(service, S_model, 7)
    body = _body(service, model_id=mid, surface_points=S.tolist())
    reg = _register(service, body)
    assert reg["state"] == "proposed" and reg["operator"] == service.actor("surgeon") and reg["model_id"] == mid
    assert reg["format"] == "hybrid-registration-result/1" and reg["method"] == "paired+surface"
    truth = np.array(service.get("/sim/truth", role="admin").json()["T_camera_model"])
    np.testing.assert_allclose(truth, patient.T_camera_model)
    T = np.array(reg["T_camera_model"])
    for name, t in reg["targets"].items():  # the error at each target, against 4× the predicted TRE
        err = np.linalg.norm(transform_points(T, [t["point_model"]]) - transform_points(truth, [t["point_model"]]))
        assert err < 4 * t["rms_mm"], f"{name}: {err:.3f} mm, predicted RMS {t['rms_mm']:.3f} mm"
    # Check points: their error is |T·model − measured|, of the order of the noise.
    pred = transform_points(T, body["check_points"]["model"])
    errs = np.linalg.norm(pred - np.array(body["check_points"]["measured"]), axis=1)
    np.testing.assert_allclose([c["error_mm"] for c in reg["check_points"]], errs, atol=1e-9)
    assert reg["check_rms_mm"] == pytest.approx(float(np.sqrt(np.mean(errs**2))))
    assert 0 < reg["check_rms_mm"] < 2.0
    # Surface points: one distance each; the fiducials all there for the scene.
    assert len(reg["surface_distances_mm"]) == 30 and max(reg["surface_distances_mm"]) < 3.0
    assert np.array(reg["fiducials"]["model"]).shape == (6, 3) and reg["fiducials"]["names"][0] == "F1"
    assert reg["excluded"] == [] and reg["excluded_residuals_mm"] == {}
    stored = service.get(f"/registrations/{reg['id']}").json()
    assert stored == reg
    summary = [s for s in service.get("/registrations").json() if s["id"] == reg["id"]]
    assert summary[0]["fre_mm"] == reg["fre_mm"] and summary[0]["n_fiducials"] == 6


def _guard_cases(service) -> dict:
    body = _body(service)
    X = body["model_fiducials"]
    line = [[0.0, 0.0, 10.0 * k] for k in range(4)]
    return {
        "two fiducials": (
            {
                **body,
                "model_fiducials": X[:2],
                "measured_fiducials": body["measured_fiducials"][:2],
                "measured_covariances": None,
                "fiducial_names": None,
            },
            "at least 3",
        ),
        "unequal counts": ({**body, "measured_fiducials": body["measured_fiducials"][:5]}, "pair by index"),
        "collinear": ({"model_fiducials": line, "measured_fiducials": line}, "line"),
        "two left after exclusion": ({**body, "excluded": [0, 1, 2, 3]}, "at least 3"),
        "exclusion out of range": ({**body, "excluded": [6]}, "does not exist"),
        "surface points without a mesh": ({**body, "surface_points": X}, "both the mesh and the surface points"),
        "names for other fiducials": ({**body, "fiducial_names": ["a", "b"]}, "names"),
        "check points unequal": ({**body, "check_points": {"model": X[:2], "measured": X[:3]}}, "check points"),
        "a shared error for other fiducials": (
            {**body, "common_error": {"rotations": [np.eye(3).tolist()] * 2, "covariance_mm2": np.eye(3).tolist()}},
            "one per fiducial",
        ),
    }


def test_a_shared_pointer_error_raises_the_predicted_tre_and_follows_the_exclusions(service):
    body = _body(service, seed=5)
    n = len(body["model_fiducials"])
    common = {"rotations": [np.eye(3).tolist()] * n, "covariance_mm2": (0.15**2 * np.eye(3)).tolist()}
    plain = _register(service, body)
    shared = _register(service, {**body, "common_error": common})
    assert shared["T_camera_model"] == plain["T_camera_model"]  # the fit is the same: only its prediction
    for name, tre in plain["predicted_tre_mm"].items():
        # A common translation of 0.15 mm per axis does not average out: at least √(3·0.15²) ≈ 0.26 mm.
        assert shared["predicted_tre_mm"][name] > max(tre, 0.25), (name, tre, shared["predicted_tre_mm"])
    excluded = _register(service, {**body, "common_error": common, "excluded": [1]})
    assert excluded["n_fiducials"] == n - 1


def test_each_refusal_is_422_with_its_reason_and_stores_nothing(service):
    n = _count(service)
    for what, (body, reason) in _guard_cases(service).items():
        body = {k: v for k, v in body.items() if v is not None}
        r = service.post("/registrations", role="surgeon", json=body)
        assert r.status_code == 422, (what, r.text)
        detail = r.json()["detail"]
        assert isinstance(detail, str) and reason in detail, (what, detail)
    r = service.post("/registrations", role="surgeon", json={**_body(service), "model_id": 999999})
    assert r.status_code == 404
    r = service.post("/registrations", role="surgeon", json={**_body(service), "unknown": 1})
    assert r.status_code == 422  # extra fields are forbidden
    assert _count(service) == n


def test_an_excluded_fiducial_is_left_out_of_the_fit_and_its_residual_reported(service):
    body = _body(service, seed=3)
    moved = np.array(body["measured_fiducials"])
    moved[2] += [4.0, -3.0, 0.0]  # a slipped pointer: 5 mm off
    body["measured_fiducials"] = moved.tolist()
    everything = _register(service, body)
    without = _register(service, {**body, "excluded": [2]})
    assert without["excluded"] == [2] and without["fitted_indices"] == [0, 1, 3, 4, 5]
    assert len(without["residuals_mm"]) == 5 and without["n_fiducials"] == 5
    assert without["fre_mm"] < everything["fre_mm"] / 3
    assert without["excluded_residuals_mm"]["2"] == pytest.approx(5.0, abs=0.5)
    T = np.array(without["T_camera_model"])
    assert without["excluded_residuals_mm"]["2"] == pytest.approx(
        float(np.linalg.norm(transform_points(T, [body["model_fiducials"][2]])[0] - moved[2]))
    )
    assert without["fiducials"]["measured"] == body["measured_fiducials"]  # all of them, for the scene


def test_accept_reject_supersede_audit_and_roles(service):
    _withdraw_all(service)
    a, b = _register(service, _body(service, seed=11)), _register(service, _body(service, seed=12))
    for role in ("technician", "observer"):
        assert service.post(f"/registrations/{a['id']}/accept", role=role).status_code == 403
        assert service.post(f"/registrations/{a['id']}/reject", role=role).status_code == 403
        assert service.post("/registrations", role=role, json=_body(service)).status_code == 403
    assert service.get("/registration").json()["detail"] == "no registration is in force"
    total = service.get("/audit").json()["total"]

    r = service.post(f"/registrations/{a['id']}/accept", role="surgeon")
    assert (
        r.status_code == 200 and r.json()["state"] == "accepted" and r.json()["decided_by"] == service.actor("surgeon")
    )
    assert service.get("/registration").json()["id"] == a["id"]
    sup = service.app.state.runtime.supervisor
    assert sup.registration.id == str(a["id"])
    np.testing.assert_array_equal(sup.registration.T_camera_model, a["T_camera_model"])
    r = service.post(f"/registrations/{b['id']}/accept", role="admin")
    assert r.status_code == 200
    assert service.get(f"/registrations/{a['id']}").json()["state"] == "superseded"
    assert service.get("/registration").json()["id"] == b["id"]
    assert service.post(f"/registrations/{a['id']}/accept").status_code == 409  # superseded

    r = service.post(f"/registrations/{b['id']}/reject", role="surgeon")
    assert r.status_code == 200 and r.json()["state"] == "rejected"
    assert service.get("/registration").status_code == 404 and sup.registration is None
    assert service.post(f"/registrations/{b['id']}/reject").status_code == 409
    assert service.post(f"/registrations/{b['id']}/accept").status_code == 409
    assert service.post("/registrations/999999/accept").status_code == 404

    events = [(e["event"], e["actor"], e["accepted"]) for e in _audit_since(service, total)]
    assert [e for e in events if e[0].startswith("registration_")] == [
        ("registration_accepted", service.actor("surgeon"), True),
        ("registration_accepted", service.actor("admin"), True),
        ("registration_withdrawn", service.actor("surgeon"), True),
    ]
    assert service.get("/audit").json()["verification"]["ok"] is True
    # The chain holds what was accepted: its numbers and the digest of the answer as stored.
    first = next(e for e in _audit_since(service, total) if e["event"] == "registration_accepted")
    stored = service.app.state.registrations.db
    with stored.session() as s:
        answer = s.get(RegistrationRow, a["id"]).answer
    digest = hashlib.sha256(json.dumps(answer, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    assert f"FRE {a['fre_mm']:.3f} mm" in first["reason"] and f"sha256 {digest}" in first["reason"], first


@pytest.fixture(scope="module")
def calibrated(service):
    """A calibration in force (``active`` needs one)."""
    return service.calibrate()


def _allowed(service) -> list[str]:
    return service.get("/mode").json()["allowed"]


def test_a_model_frame_region_is_placed_by_the_registration_in_force(calibrated):
    service = calibrated
    _withdraw_all(service)
    reg = _register(service, _body(service, seed=21))
    T = np.array(reg["T_camera_model"])
    tool = np.array(service.get("/tool").json()["position_mm"])
    # A sphere 60 mm from the tool once placed; in the model frame it is somewhere else entirely.
    centre_camera = tool + [0.0, 0.0, 80.0]
    centre_model = transform_points(np.linalg.inv(T), [centre_camera])[0]
    region = {
        "name": "nerve",
        "kind": "sphere",
        "frame": "model",
        "params": {"centre": centre_model.tolist(), "radius": 20.0},
    }
    r = service.post("/regions", role="surgeon", json=region)
    assert r.status_code == 201 and r.json()["frame"] == "model" and r.json()["placed"] is False

    # Without a registration it cannot be placed: the clearance is unknown, active refused.
    tool_status = service.wait_for(
        lambda: (t := service.get("/tool").json())["risk"] == "unknown" and t, what="unknown"
    )
    assert tool_status["distance_mm"] is None and tool_status["nearest_region"] == "nerve"
    # GET /mode's "allowed" may be a tick old (a region is not an event); the request is judged afresh.
    service.wait_for(lambda: "active" not in _allowed(service), what="active no longer allowed")
    r = service.post("/mode", role="surgeon", json={"target": "active"})
    assert r.status_code == 409 and "clear_of_regions" in r.json()["detail"]

    # Accepted: placed where T puts it, the supervisor's distance is to the placed sphere.
    assert service.post(f"/registrations/{reg['id']}/accept").status_code == 200
    listed = service.get("/regions").json()
    assert [x["placed"] for x in listed if x["frame"] == "model"] == [True]
    placed = service.app.state.runtime.supervisor.regions[-1]
    np.testing.assert_allclose(placed.centre, centre_camera, atol=1e-9)
    d = service.wait_for(lambda: service.get("/tool").json()["distance_mm"], what="a distance")
    assert d == pytest.approx(60.0, abs=0.5)
    service.wait_for(lambda: "active" in _allowed(service), what="active allowed")
    assert service.post("/mode", role="surgeon", json={"target": "active"}).json()["mode"] == "active"

    # Withdrawn while active: standby with the alarm, and active refused again.
    assert service.post(f"/registrations/{reg['id']}/reject").status_code == 200
    m = service.get("/mode").json()
    assert m["mode"] == "standby" and "registration_withdrawn" in [a["name"] for a in m["alarms"]]
    assert service.post("/alarms/acknowledge").status_code == 200
    service.wait_for(lambda: "active" not in _allowed(service), what="active no longer allowed")
    r = service.post("/mode", role="surgeon", json={"target": "active"})
    assert r.status_code == 409 and "clear_of_regions" in r.json()["detail"]
    assert [x["placed"] for x in service.get("/regions").json() if x["frame"] == "model"] == [False]


def test_sim_truth_is_for_admins_and_the_patient_for_everyone(service):
    for role in ("observer", "technician", "surgeon"):
        assert service.get("/sim/truth", role=role).status_code == 403
        assert service.get("/sim/patient", role=role).status_code == 200
    truth = service.get("/sim/truth", role="admin").json()
    rt = service.app.state.runtime
    np.testing.assert_allclose(truth["T_a"], rt.hardware.robot.T_a)
    T = rt.hardware.robot.true_platform_pose()
    tip = T[:3, :3] @ np.asarray(rt.supervisor.config.tool_offset_mm) + T[:3, 3]
    np.testing.assert_allclose(truth["tool_tip_camera_mm"], tip, atol=1e-6)  # the robot stands still
    tracked = service.get("/tool").json()["position_mm"]
    assert np.linalg.norm(np.array(tracked) - tip) < 2.0  # the tracked tool is near the true one


def test_the_registration_in_force_survives_a_restart(tmp_path):
    """Stored first, then in force: a service started over the database (its lifespan's
    ``restore``) has it in force again, audited as the system's, and places the model-frame region."""
    settings = Settings(data_dir=tmp_path, sim=True)
    T_true = default_T_camera_model()
    X = np.array([[0, 0, 0], [60, 0, 0], [0, 45, 0], [10, 20, 50], [-30, 10, 25]], float)
    body = {"model_fiducials": X.tolist(), "measured_fiducials": transform_points(T_true, X).tolist(), "fle_mm": 0.2}
    db = open_database(settings.url)  # the service before the restart, without its devices
    before = Supervisor()
    regs = RegistrationService(
        db, robot_id=settings.robot_id, models=BoneModelService(db, robot_id=settings.robot_id), supervisor=before
    )
    rid = regs.create(body, "surgeon:a")["id"]
    regs.accept(rid, "surgeon:a")
    sphere = {"centre": [5.0, 6.0, 7.0], "radius": 3.0}
    RegionService(db, robot_id=settings.robot_id, supervisor=before, hub=EventHub()).create(
        name="artery", kind="sphere", params=sphere, actor="surgeon:a", frame="model"
    )
    db.close()

    # Small body limits, to see the models' own (64 MiB by default) apply on /models only.
    with running_service(tmp_path, max_upload_bytes=1024, max_model_bytes=4096) as svc:
        junk = {"params": {"filename": "j.stl"}, "role": "surgeon"}
        assert svc.post("/models", content=b"x" * 3000, **junk).status_code == 422  # over 1024: read
        assert svc.post("/models", content=b"x" * 5000, **junk).status_code == 413
        assert svc.post("/registrations", json={**body, "pad": "x" * 2000}).status_code == 413
        assert svc.get("/registration").json()["id"] == rid
        sup = svc.app.state.runtime.supervisor
        assert sup.registration.id == str(rid)
        np.testing.assert_allclose(sup.registration.T_camera_model, T_true, atol=1e-6)
        assert [r["placed"] for r in svc.get("/regions").json()] == [True]
        np.testing.assert_allclose(sup.regions[-1].centre, transform_points(T_true, [sphere["centre"]])[0], atol=1e-6)
        restored = [e for e in svc.get("/audit").json()["entries"] if e["event"] == "registration_accepted"]
        assert [e["actor"] for e in restored] == [RESTORED]
