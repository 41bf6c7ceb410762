"""The service configured with a ChArUco board (contract §7): the simulator renders it, tracking,
the camera check and captures measure it by corner ids, REST poses carry ``ids``; bad boards and
bad ids are 4xx and store nothing."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from calib_core.formats import default_robot_description

from .service_support import Service, running_service, simulated_poses

# Big enough for the simulator's 1.1–1.8 m (≈ 3 px per marker bit): 6 × 8 squares of 24 mm, 35 corners.
CHARUCO = {"type": "charuco", "dictionary": "DICT_4X4_50", "rows": 6, "cols": 8, "square_mm": 24, "marker_mm": 18}


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> Iterator[Service]:
    """A running service whose platform carries the ChArUco board (``Settings.pattern``, as
    ``serve --board charuco ...`` or ``HYBRIDCAL_PATTERN`` set it)."""
    with running_service(tmp_path_factory.mktemp("charuco"), pattern=CHARUCO) as svc:
        yield svc


def test_tracking_and_the_camera_check_see_the_charuco_board(service):
    assert service.get("/tool").json()["tracking_fresh"]  # the tracker measures the ChArUco board
    r = service.get("/camera/preview")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    assert r.headers["X-Board-Type"].startswith("ChArUco DICT_4X4_50, 6 x 8 squares of 24 mm")
    for side in ("Left", "Right"):
        assert r.headers[f"X-Board-{side}"].startswith("ok; "), r.headers[f"X-Board-{side}"]
    assert service.get("/robot").json()["description"]["pattern"] == CHARUCO


def test_a_capture_measures_the_board_by_ids(service):
    sid = service.post("/calibrations", role="technician").json()["id"]
    assert service.get(f"/calibrations/{sid}").json()["robot"]["pattern"]["type"] == "charuco"
    assert service.post("/mode", role="surgeon", json={"target": "calibrating"}).status_code == 200
    try:
        r = service.post(f"/calibrations/{sid}/capture", role="technician")
        assert r.status_code == 201, r.text
        pose = r.json()
        assert len(pose["ids"]) == len(pose["points_camera"]) >= 6
        assert pose["ids"] == sorted(set(pose["ids"])) and max(pose["ids"]) < 35
        stored = service.get(f"/calibrations/{sid}/poses/{pose['index']}").json()
        assert stored["ids"] == pose["ids"]
    finally:
        service.to_standby()


# A hand over the board's −x side (board mm): the columns of corners under it are not seen.
HAND = [[-130, -100], [-30, -100], [-40, 100], [-130, 100]]


def test_a_hand_over_the_board_leaves_a_measurable_pose_with_the_corners_seen(tmp_path):
    with running_service(tmp_path, pattern=CHARUCO, sim_occluders=[HAND]) as svc:  # tracking fresh, or it fails
        r = svc.get("/camera/preview")
        assert r.headers["X-Board-Left"].startswith("ok; ") and r.headers["X-Board-Right"].startswith("ok; ")
        sid = svc.post("/calibrations", role="technician").json()["id"]
        assert svc.post("/mode", role="surgeon", json={"target": "calibrating"}).status_code == 200
        r = svc.post(f"/calibrations/{sid}/capture", role="technician")
        assert r.status_code == 201, r.text
        ids = r.json()["ids"]
        x = (np.asarray(ids) % 7 - 3) * 24.0  # the corners' x on the board (7 columns of 24 mm)
        assert 6 <= len(ids) < 35 and x.min() > -40, ids  # nothing under the hand
        svc.to_standby()


def _partial_pose() -> dict:
    """A simulated pose of the shipped robot with only some corners, and their ids."""
    pose = simulated_poses(3)[0]
    keep = [0, 1, 2, 10, 11, 12, 20, 21, 30, 40, 53]
    pose["points_camera"] = [pose["points_camera"][k] for k in keep]
    pose["ids"] = keep
    return pose


def test_rest_poses_with_ids_are_stored_and_bad_ids_refused(service):
    sid = service.post("/calibrations", role="technician", json={"robot": default_robot_description()}).json()["id"]
    good = _partial_pose()
    r = service.post(f"/calibrations/{sid}/poses", role="technician", json=good)
    assert r.status_code == 201, r.text
    bad_cases = {
        "one id too few": {**good, "ids": good["ids"][:-1]},
        "duplicate": {**good, "ids": [0, 0, *good["ids"][2:]]},
        "out of range": {**good, "ids": [*good["ids"][:-1], 54]},
        "negative": {**good, "ids": [-1, *good["ids"][1:]]},
        "not integers": {**good, "ids": [0.5, *good["ids"][1:]]},
    }
    for name, body in bad_cases.items():
        r = service.post(f"/calibrations/{sid}/poses", role="technician", json=body)
        assert r.status_code == 422, (name, r.status_code, r.text)
        assert r.json()["code"] in ("invalid_input", "invalid_request"), name
    assert service.get(f"/calibrations/{sid}").json()["pose_count"] == 1  # nothing else stored
    stored = service.get(f"/calibrations/{sid}/poses/0").json()
    assert stored["ids"] == good["ids"]
    np.testing.assert_allclose(stored["points_camera"], good["points_camera"])


def test_a_session_with_a_bad_charuco_board_is_refused(service):
    before = len(service.get("/calibrations").json())
    for edit in ({"marker_mm": 24}, {"dictionary": "DICT_NOPE"}, {"rows": 2}):
        robot = {**default_robot_description(), "pattern": {**CHARUCO, **edit}}
        r = service.post("/calibrations", role="technician", json={"robot": robot})
        assert r.status_code == 422, (edit, r.text)
        assert "robot.pattern" in r.json()["detail"], r.json()["detail"]
    assert len(service.get("/calibrations").json()) == before
