"""Flange poses over REST (contract §8): ``POST /calibrations/{id}/poses`` takes ``T_base_flange``
instead of joint values, a session of them solves, and what cannot be (a mixed session, a pose
that is not a rigid transform, joints for a robot known only by its pattern, planning and
activation without kinematics) is a 4xx that stores nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib_core.simulate import FlangeSimulationConfig, simulate_flange

from .service_support import API, simulated_poses

pytestmark = pytest.mark.usefixtures("restore")

DATA = simulate_flange(FlangeSimulationConfig(n_poses=14, seed=3))
POSES = DATA.measurements["poses"]
ROBOT = DATA.measurements["robot"]  # pattern only


def _flange_session(service, poses=POSES) -> str:
    r = service.post("/calibrations", role="technician", json={"robot": ROBOT})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    for p in poses:
        r = service.post(f"/calibrations/{sid}/poses", role="technician", json=p)
        assert r.status_code == 201, r.text
    return sid


def _count(service, sid) -> int:
    return service.get(f"/calibrations/{sid}").json()["pose_count"]


def test_a_session_of_flange_poses_solves_near_the_truth(service, result_validator, measurements_validator):
    sid = _flange_session(service)
    brief = service.get(f"/calibrations/{sid}/poses", params={"full": False}).json()
    assert brief[0]["T_base_flange"] == POSES[0]["T_base_flange"] and "q_serial" not in brief[0]
    meas = service.get(f"/calibrations/{sid}/measurements").json()
    measurements_validator.validate(meas)
    r = service.post(f"/calibrations/{sid}/solve", role="technician")
    assert r.status_code == 200, r.text
    result = r.json()
    result_validator.validate(result)
    assert result["noise"]["model"] == "ray+robot" and result["noise"]["robot_translation_mm"] > 0
    for got, truth in ((result["T_a"], DATA.T_a), (result["T_b"], DATA.T_b)):
        assert np.linalg.norm(np.asarray(got)[:3, 3] - truth[:3, 3]) < 2.0  # σ ~0.3 mm at 14 poses
    r = service.post(f"/calibrations/{sid}/solve", role="technician", json={"robot_noise": "off"})
    assert r.status_code == 200 and r.json()["noise"]["model"] == "ray"  # the camera-only model, on request
    # Inspection works from the flange poses; planning and activation need joint kinematics.
    assert service.get(f"/calibrations/{sid}/poses/3/corners").status_code == 200
    obs = service.get(f"/calibrations/{sid}/observability").json()
    assert obs["poses"] == len(POSES) and obs["condition_number"] >= 1
    r = service.get(f"/calibrations/{sid}/next-pose")
    assert r.status_code == 409 and "flange poses" in r.json()["detail"]
    r = service.post(f"/calibrations/{sid}/activate", role="technician")
    assert r.status_code == 409 and "flange poses" in r.json()["detail"]


def test_a_session_cannot_mix_joint_and_flange_poses(service):
    sid = _flange_session(service, POSES[:2])
    # A robot known only by its pattern takes no joint values at all (422) ...
    joint = simulated_poses(3)[0]
    r = service.post(f"/calibrations/{sid}/poses", role="technician", json=joint)
    assert r.status_code == 422 and "'T_base_flange' instead" in r.json()["detail"]
    assert _count(service, sid) == 2
    # ... and a session of joint poses of the shipped robot takes no flange pose (409).
    sid_j = service.new_session(simulated_poses(3))
    r = service.post(f"/calibrations/{sid_j}/poses", role="technician", json=POSES[0])
    assert r.status_code == 409 and "joint poses" in r.json()["detail"]
    assert _count(service, sid_j) == 3
    # The other way round in the shipped robot's session: flange poses first, then joints.
    sid_f = service.new_session()
    assert service.post(f"/calibrations/{sid_f}/poses", role="technician", json=POSES[0]).status_code == 201
    r = service.post(f"/calibrations/{sid_f}/poses", role="technician", json=joint)
    assert r.status_code == 409 and "flange poses" in r.json()["detail"]
    assert _count(service, sid_f) == 1


@pytest.mark.parametrize(
    ("change", "status", "words"),
    [
        (lambda p: p | {"q_serial": [0.0] * 5, "q_parallel": [1.0, 2.0, 3.0]}, 422, "not both"),
        (lambda p: {k: v for k, v in p.items() if k != "T_base_flange"}, 422, "q_serial is missing"),
        (lambda p: p | {"T_base_flange": (np.diag([1.01, 1, 1, 1]) @ p["T_base_flange"]).tolist()}, 422, "not a rigid"),
        (lambda p: p | {"T_base_flange": p["T_base_flange"][:3]}, 422, "T_base_flange"),
    ],
)
def test_a_bad_flange_pose_is_a_422_and_stores_nothing(service, change, status, words):
    sid = _flange_session(service, [])
    r = service.post(f"/calibrations/{sid}/poses", role="technician", json=change(dict(POSES[0])))
    assert r.status_code == status, r.text
    assert words in json.dumps(r.json()["detail"])
    assert _count(service, sid) == 0


def test_a_nan_in_a_flange_pose_is_a_422(service):
    sid = _flange_session(service, [])
    text = json.dumps(POSES[0])
    start = text.index('"T_base_flange": [[') + len('"T_base_flange": [[')
    body = text[:start] + "NaN" + text[text.index(",", start) :]  # NaN replaces the first entry
    r = service.client.post(
        f"{API}/calibrations/{sid}/poses",
        headers=service.auth("technician") | {"Content-Type": "application/json"},
        content=body,
    )
    assert r.status_code == 422, r.text
    assert _count(service, sid) == 0


def test_a_pattern_only_robot_session_with_too_few_poses_does_not_solve(service):
    sid = _flange_session(service, POSES[:2])
    r = service.post(f"/calibrations/{sid}/solve", role="technician")
    assert r.status_code == 422 and "at least 3" in r.json()["detail"]
