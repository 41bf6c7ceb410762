"""A whole guided calibration over REST on the simulator, then the modes of an operation.

Captures (each moves the simulated robot to the D-optimal next pose, grabs a rendered stereo
pair, measures it with the real front end and stores it), a tracking loss in the middle of one
(the motion holds inside ``calibrating`` and goes on by itself), solve, compare with the
simulator's truth, activate, standby → active, e-stop, reset, takeover, release; the audit chain
verifies and holds those events in that order. On stepped time (``service_support``): tracking
cannot go stale because the machine is busy, so there is no hold but the one the test makes.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from calib_core.formats import default_robot
from calib_core.simulate import SimulationConfig

from .service_support import running_service

CAPTURES = 12  # enough for a determined, converged solve near the truth (the benchmark runs 30)
HELD_CAPTURE = 3  # the capture during which the camera goes dark for a moment
TRUTH = SimulationConfig()
ROBOT = default_robot()
UNKNOWN = "00000000-0000-0000-0000-000000000000"


def _diagnose(svc) -> str:
    mode = svc.get("/mode").json()
    tail = svc.get("/audit", params={"offset": max(svc.get("/audit").json()["total"] - 6, 0)}).json()["entries"]
    tracking = svc.get("/tracking").json()
    return f"mode {mode['mode']} ({mode['reason']}); tracking {tracking}; last audit: " + "; ".join(
        f"{e['event']} {e['from']}->{e['to']} {e['reason']} (pose age {e['guards'].get('pose_age_s')})" for e in tail
    )


def _capture_with_a_tracking_loss(svc, sid: str) -> dict:
    """A capture during which the camera delivers nothing for a while: the supervisor holds the
    motion (the robot stands), the mode stays calibrating, and once frames come again (and stay
    fresh for a few) the capture goes on and stores its pose."""
    rt = svc.app.state.runtime
    camera = rt.hardware.camera
    answer: dict = {}
    t = threading.Thread(target=lambda: answer.update(r=svc.post(f"/calibrations/{sid}/capture", role="technician")))
    t.start()
    svc.wait_for(lambda: svc.get("/robot").json()["moving"], what="the capture's motion")
    camera.alive = False
    try:
        held = svc.wait_for(lambda: (m := svc.get("/mode").json())["held"] and m, what="the hold")
        assert held["mode"] == "calibrating" and "stale" in held["hold_reason"], held
        q_held, t_held = svc.get("/robot").json()["q_serial"], rt.clock()
        svc.wait_for(lambda: rt.clock() > t_held + 0.5, what="half a second of the hold")
        robot = svc.get("/robot").json()
        assert robot["moving"] is False and robot["q_serial"] == q_held  # it stands while held
    finally:
        camera.alive = True
    t.join(120)
    r = answer["r"]
    assert r.status_code == 201, f"{r.status_code} {r.text}; {_diagnose(svc)}"
    assert svc.get("/mode").json()["held"] is False
    return r.json()


@pytest.fixture
def perfect_arm_service(tmp_path):
    """A new service whose simulated arm is the nominal one (``sim_arm_errors=0``): the solve is
    compared with the simulator's ``T_a``, ``T_b``, which a built arm's errors would bend (the
    identified ``T_a``, ``T_b`` then absorb part of them; docs/motion.md, "The simulator")."""
    with running_service(tmp_path, sim_arm_errors=0.0) as svc:
        yield svc


@pytest.mark.slow
def test_guided_calibration_and_operation(perfect_arm_service, result_validator):
    svc = perfect_arm_service
    r = svc.post("/calibrations", role="technician")
    assert r.status_code == 201
    sid = r.json()["id"]

    r = svc.post("/mode", role="surgeon", json={"target": "calibrating"})
    assert r.status_code == 200 and r.json()["mode"] == "calibrating", r.text

    # Refusals that must not move the robot.
    q0 = svc.get("/robot").json()["q_serial"]
    r = svc.post(f"/calibrations/{UNKNOWN}/capture", role="technician")
    assert r.status_code == 404
    r = svc.post(f"/calibrations/{sid}/capture", role="technician", json={"q_serial": q0})
    assert r.status_code == 422 and "both q_serial and q_parallel" in r.json()["detail"]
    outside = list(q0)
    outside[0] = float(ROBOT.serial.limits[0, 1]) + 0.2
    p0 = svc.get("/robot").json()["q_parallel"]
    r = svc.post(f"/calibrations/{sid}/capture", role="technician", json={"q_serial": outside, "q_parallel": p0})
    assert r.status_code == 422 and "outside the limits" in r.json()["detail"] and "q_serial[0]" in r.json()["detail"]
    assert svc.get("/robot").json()["moving"] is False and svc.get("/robot").json()["q_serial"] == q0

    for i in range(CAPTURES):
        if i == HELD_CAPTURE:
            pose = _capture_with_a_tracking_loss(svc, sid)
        else:
            r = svc.post(f"/calibrations/{sid}/capture", role="technician")
            assert r.status_code == 201, f"capture {i}: {r.status_code} {r.text}; {_diagnose(svc)}"
            pose = r.json()
        assert pose["index"] == i and pose["source"] == "capture"
        assert len(pose["points_camera"]) == len(ROBOT.pattern)
        for side in ("left", "right"):
            assert (svc.settings.data_dir / pose["images"][side]).is_file()
    assert svc.get(f"/calibrations/{sid}").json()["pose_count"] == CAPTURES

    r = svc.post(f"/calibrations/{sid}/solve", role="technician")
    assert r.status_code == 200, r.text
    result = r.json()
    assert not list(result_validator.iter_errors(result))
    assert result["converged"] is True
    for name, truth in (("T_a", TRUTH.T_a), ("T_b", TRUTH.T_b)):
        got = np.array(result[name])
        dt = np.linalg.norm(got[:3, 3] - truth[:3, 3])
        assert dt < 0.1, f"{name}: {dt:.4f} mm from the simulator's truth"
        dR = np.arccos(np.clip((np.trace(got[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1))
        assert dR < 1e-3, f"{name}: {dR:.2e} rad from the simulator's truth"

    r = svc.post(f"/calibrations/{sid}/activate", role="technician")
    assert r.status_code == 200, r.text

    steps = [
        ("surgeon", "/mode", {"target": "standby"}, "standby"),
        ("surgeon", "/mode", {"target": "active"}, "active"),
        ("observer", "/mode/estop", None, "fault"),
        ("technician", "/mode/reset", None, "standby"),
        ("surgeon", "/mode/takeover", None, "tele_surgical"),
        ("surgeon", "/mode/release", None, "standby"),
    ]
    for role, path, body, mode in steps:
        r = svc.post(path, role=role, json=body)
        assert r.status_code == 200, f"{role} {path} {body}: {r.status_code} {r.text}; {_diagnose(svc)}"
        assert r.json()["mode"] == mode

    audit = svc.get("/audit", params={"limit": 1000}).json()
    assert audit["verification"]["ok"] is True and audit["verification"]["entries"] == audit["total"]
    expected = [
        ("request_calibrating", "standby", "calibrating", "surgeon"),
        ("calibration_activated", "calibrating", "calibrating", "technician"),
        ("request_standby", "calibrating", "standby", "surgeon"),
        ("request_active", "standby", "active", "surgeon"),
        ("estop", "active", "fault", "observer"),
        ("reset", "fault", "standby", "technician"),
        ("takeover", "standby", "tele_surgical", "surgeon"),
        ("handles_released", "tele_surgical", "standby", "surgeon"),
    ]
    accepted = [(e["event"], e["from"], e["to"], e["actor"]) for e in audit["entries"] if e["accepted"]]
    it = iter(accepted)
    for ev, a, b, role in expected:
        want = (ev, a, b, svc.actor(role))
        assert any(x == want for x in it), f"{want} missing (in order) from the audit: {accepted}"
    # No mode change happened that the steps did not ask for: the tracking loss held the motion
    # inside calibrating (one stale and one fresh edge there) and the one press of calibrating did.
    changes = [(e["event"], e["from"], e["to"]) for e in audit["entries"] if e["from"] != e["to"]]
    wanted = [(ev, a, b) for ev, a, b, _ in expected if a != b]
    assert changes == wanted, changes
    in_calibrating = [(e["event"], e["accepted"]) for e in audit["entries"] if e["from"] == e["to"] == "calibrating"]
    assert in_calibrating.count(("tracking_stale", True)) == 1 and in_calibrating.count(("tracking_fresh", True)) == 1
