"""The viewer in a running service: a real viser server on a loopback port, fed by the simulator.

One service for the module (``create_app`` under a ``TestClient``: database, runtime, tracking
process, tick thread, the viewer's loop). The scene is read back through viser's own handles
(``scene.get_handle_by_name``); the arrays it holds are float32 metres, so positions are compared
to 1e-4 mm (float32 at 1.2 m resolves ~0.1 µm).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from app.supervisor.regions import Box, Capsule, Sphere, icosphere
from app.viewer import PortInUse, check_port_free
from app.viewer.geometry import MM, RISK_COLORS, arm_points, residual_colors, triglide_drawing

from ..api.service_support import free_port

FLOAT32_MM = 1e-4


def wait_for(predicate: Callable[[], object], *, timeout_s: float = 5.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)
    return value


def wait_frames(viewer, n: int = 3) -> None:
    """Let the loop compute ``n`` more frames (what changed before is then in the scene)."""
    start = viewer.frames
    wait_for(lambda: viewer.frames >= start + n, what=f"{n} viewer frames")


@dataclass
class Running:
    app: object
    viewer: object
    runtime: object
    port: int

    def node(self, name: str):
        return self.viewer.server.scene.get_handle_by_name(name)


@pytest.fixture(scope="module")
def running(tmp_path_factory) -> Iterator[Running]:
    port = free_port()
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("viewer"), sim=True, viewer_port=port))
    with TestClient(app):
        rt = app.state.runtime
        wait_for(lambda: rt.supervisor.tool_position() is not None, timeout_s=10, what="a tracked pose")
        yield Running(app, app.state.viewer, rt, port)


@pytest.fixture
def clean(running) -> Iterator[Running]:
    """Leave no regions, selection or robot motion behind."""
    yield running
    running.runtime.supervisor.set_regions([])
    running.viewer.clear_selection()


def still(running: Running) -> tuple[np.ndarray, np.ndarray]:
    """Wait until the simulated robot stands still; its joints then."""
    wait_for(lambda: not running.runtime.hardware.robot.moving, timeout_s=10, what="the robot to stop")
    return running.runtime.hardware.robot.joints()


def test_serves_on_the_loopback_port_it_was_given(running):
    assert running.viewer.port == running.port
    with pytest.raises(PortInUse):
        check_port_free("127.0.0.1", running.port)


def test_the_loop_keeps_drawing_without_errors(running):
    # Progress, not a rate: the loop's 30 Hz (the 20 Hz) is judged in benchmarks/bench_viewer.py,
    # not here, where a shared 2-core machine may run it at any speed.
    start = running.viewer.frames
    wait_for(lambda: running.viewer.frames >= start + 10, timeout_s=30, what="ten more viewer frames")
    assert running.viewer.errors == 0


def test_the_robot_is_drawn_from_its_kinematics(running):
    rt, robot = running.runtime, running.runtime.robot
    q, p = still(running)
    wait_frames(running.viewer)
    T_a, T_b = rt.hardware.robot.T_a, rt.hardware.robot.T_b  # no calibration in force
    serial_base = running.node("/camera/serial_base")
    np.testing.assert_allclose(serial_base.position / MM, T_a[:3, 3], atol=FLOAT32_MM)
    joints = running.node("/camera/serial_base/joints").points / MM
    np.testing.assert_allclose(joints, arm_points(robot.serial, q, T_b), atol=FLOAT32_MM)
    T_pb = robot.parallel_base_to_camera(q, T_a, T_b)
    np.testing.assert_allclose(running.node("/camera/parallel_base").position / MM, T_pb[:3, 3], atol=FLOAT32_MM)
    d = triglide_drawing(robot.parallel, p)
    np.testing.assert_allclose(running.node("/camera/parallel_base/sliders").points / MM, d.sliders, atol=FLOAT32_MM)
    np.testing.assert_allclose(running.node("/camera/parallel_base/limbs").points / MM, d.limbs, atol=FLOAT32_MM)
    np.testing.assert_allclose(
        running.node("/camera/parallel_base/platform").position / MM, d.platform_origin, atol=FLOAT32_MM
    )
    for name in ("/camera/left", "/camera/right", "/camera/parallel_base/plate", "/camera/parallel_base/rails"):
        assert running.node(name) is not None, name
    assert running.node("/camera/parallel_base/platform/pattern").points.dtype == np.float32


def test_the_arm_follows_the_joints_and_rests_when_they_do(running):
    hw, viewer = running.runtime.hardware.robot, running.viewer
    q0, p0 = still(running)
    wait_frames(viewer)
    sent = viewer.sent["robot"]
    wait_frames(viewer, 10)
    assert viewer.sent["robot"] == sent, "a robot standing still sends nothing"
    try:
        q1 = q0 + np.array([0.15, 0.0, 0.0, 0.0, 0.2])
        p1 = np.clip(p0 + 5.0, *running.runtime.robot.parallel.stroke)
        hw.command(q1, p1)
        still(running)
        wait_frames(viewer)
        assert viewer.sent["robot"] > sent
        q, p = hw.joints()
        np.testing.assert_allclose(q, q1, atol=1e-12)
        pts = arm_points(running.runtime.robot.serial, q, hw.T_b)
        np.testing.assert_allclose(running.node("/camera/serial_base/joints").points / MM, pts, atol=FLOAT32_MM)
        d = triglide_drawing(running.runtime.robot.parallel, p)
        np.testing.assert_allclose(
            running.node("/camera/parallel_base/sliders").points / MM, d.sliders, atol=FLOAT32_MM
        )
    finally:
        hw.command(q0, p0)
        still(running)


def test_select_pose_draws_corners_and_residuals_and_clear_removes_them(clean):
    viewer, rt = clean.viewer, clean.runtime
    measured = rt.robot.pattern_in_camera(rt.hardware.robot.true_platform_pose())  # (54, 3) camera frame, mm
    residual = np.random.default_rng(0).normal(0.0, 0.1, measured.shape)
    viewer.select_pose("pose 7", measured, measured + residual)
    assert viewer.selection == "pose 7"
    m, pr, res = (clean.node(f"/camera/selection/{k}") for k in ("measured", "predicted", "residuals"))
    assert m.points.dtype == np.float32 and pr.points.dtype == np.float32
    np.testing.assert_allclose(m.points / MM, measured, atol=FLOAT32_MM)
    np.testing.assert_allclose(pr.points / MM, measured + residual, atol=FLOAT32_MM)
    assert res.points.shape == (54, 2, 3)
    magnification = float(viewer.gui_magnification.value)
    np.testing.assert_allclose((res.points[:, 1] - res.points[:, 0]) / MM, magnification * residual, atol=0.05)
    mags = np.linalg.norm(residual, axis=1)
    np.testing.assert_array_equal(res.colors[:, 0], residual_colors(mags, viewer.gui_color_max.value))
    rms = np.sqrt(np.mean(mags**2))
    assert "pose 7" in viewer.gui_selection.content and f"RMS {rms:.3f} mm" in viewer.gui_selection.content
    assert f"max {mags.max():.3f} mm" in viewer.gui_selection.content

    # The panel's controls redraw the residuals in place.
    viewer.gui_magnification.value = "10"
    np.testing.assert_allclose((res.points[:, 1] - res.points[:, 0]) / MM, 10 * residual, atol=0.01)
    viewer.gui_color_max.value = 0.1
    np.testing.assert_array_equal(res.colors[:, 0], residual_colors(mags, 0.1))

    viewer.clear_selection()
    assert viewer.selection is None
    for k in ("measured", "predicted", "residuals"):
        assert clean.node(f"/camera/selection/{k}") is None, k
    assert "No pose selected" in viewer.gui_selection.content


@pytest.mark.parametrize(
    "measured, predicted",
    [
        (np.zeros((54, 3)), np.zeros((53, 3))),
        (np.zeros((54, 2)), np.zeros((54, 2))),
        (np.zeros((0, 3)), np.zeros((0, 3))),
        (np.full((4, 3), np.nan), np.zeros((4, 3))),
    ],
    ids=["mismatch", "not-3d", "empty", "nan"],
)
def test_select_pose_rejects_bad_corners_and_keeps_the_selection(clean, measured, predicted):
    clean.viewer.select_pose("kept", np.zeros((3, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError):
        clean.viewer.select_pose("bad", measured, predicted)
    assert clean.viewer.selection == "kept"
    assert clean.node("/camera/selection/residuals").points.shape == (3, 2, 3)


def test_selection_from_many_threads(clean):
    """Worker threads select and clear concurrently: no error, and the scene matches the final state."""
    viewer = clean.viewer
    errors: list[BaseException] = []

    def worker(k: int) -> None:
        rng = np.random.default_rng(k)
        try:
            for i in range(15):
                m = rng.normal(0, 100, (54, 3)) + [0, 0, 1000]
                viewer.select_pose(f"t{k}-{i}", m, m + rng.normal(0, 0.1, m.shape))
                if i % 4 == 3:
                    viewer.clear_selection()
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors
    present = [clean.node(f"/camera/selection/{k}") is not None for k in ("measured", "predicted", "residuals")]
    assert present == [viewer.selection is not None] * 3
    if viewer.selection is not None:
        assert viewer.selection in viewer.gui_selection.content


def test_regions_are_drawn_and_the_tool_shows_its_clearance(clean):
    rt, viewer, sup = clean.runtime, clean.viewer, clean.runtime.supervisor
    wait_for(lambda: sup.tool_position() is not None, what="the tracked tool")
    tool = sup.tool_position()
    regions = [
        Sphere(tool + np.array([0.0, 0.0, 8.0]), 3.0, "near ball"),  # 5 mm away: inside the exit margin, high risk
        Box(tool + np.array([150.0, 0, 0]), np.array([10.0, 20, 30]), np.eye(3), "box"),
        Capsule(tool - np.array([150.0, 0, 0]), tool - np.array([150.0, 0, -50]), 10.0, "capsule"),
        icosphere(tool + np.array([0.0, 150, 0]), 30.0, 2, "ico"),
    ]
    sup.set_regions(regions)
    wait_for(lambda: rt.tool_status()["risk"] == "high", what="the supervisor's verdict")
    wait_frames(viewer)
    drawn = [clean.node(f"/camera/regions/{i}") for i in range(5)]
    assert all(h is not None for h in drawn[:4]) and drawn[4] is None
    assert all(h.opacity == pytest.approx(0.3) for h in drawn[:4])

    tool_node, line, label = (clean.node(n) for n in ("/camera/tool", "/camera/clearance", "/camera/clearance_label"))
    assert tool_node.visible and line.visible and label.visible
    assert tuple(tool_node.color) == RISK_COLORS["high"]
    start, end = line.points[0] / MM
    np.testing.assert_allclose(start, sup.tool_position(), atol=0.1)  # within the tracking jitter + deadband
    assert regions[0].distance(end) == pytest.approx(0.0, abs=1e-3)  # on the sphere (float32)
    assert label.text.endswith(" mm to near ball"), label.text
    # The supervisor's distance, to the label's 0.1 mm, the deadband and the jitter between two reads.
    assert float(label.text.split(" mm")[0]) == pytest.approx(rt.tool_status()["distance_mm"], abs=0.2)

    sup.set_regions([])
    wait_for(lambda: rt.tool_status()["risk"] == "low", what="risk low without regions")
    wait_frames(viewer)
    assert all(clean.node(f"/camera/regions/{i}") is None for i in range(4))
    assert not line.visible and not label.visible
    assert tuple(tool_node.color) == RISK_COLORS["low"]


def test_the_mode_is_shown_and_follows_the_supervisor(running):
    viewer, sup = running.viewer, running.runtime.supervisor
    wait_frames(viewer)
    assert running.node("/camera/mode_label").text == "mode: standby"
    assert "Mode: standby" in viewer.gui_mode.content
    try:
        sup.estop(actor="test", reason="viewer test")
        wait_frames(viewer)
        assert running.node("/camera/mode_label").text == "mode: fault"
        assert "Mode: fault" in viewer.gui_mode.content and "viewer test" in viewer.gui_mode.content
    finally:
        sup.reset(actor="test")
        sup.acknowledge_alarms(actor="test")
    wait_frames(viewer)
    assert running.node("/camera/mode_label").text == "mode: standby"


@dataclass(frozen=True)
class HalfSpace:
    """A region the supervisor can judge (it needs only ``distance`` and ``name``) but the viewer cannot draw."""

    z_mm: float
    name: str = "half-space"

    def distance(self, p: np.ndarray) -> float:
        return float(self.z_mm - p[2])


def test_a_failing_part_is_logged_once_and_the_loop_carries_on(clean, caplog):
    viewer, sup = clean.viewer, clean.runtime.supervisor
    caplog.set_level(logging.ERROR, logger="app.viewer")
    errors = viewer.errors
    sup.set_regions([HalfSpace(5000.0)])
    wait_for(lambda: viewer.errors >= errors + 10, what="failing frames")
    start = viewer.frames
    wait_frames(viewer, 10)
    assert viewer.frames >= start + 10, "the loop carries on"
    records = [r for r in caplog.records if r.name == "app.viewer.scene"]
    assert len(records) == 1 and "regions" in records[0].getMessage() and records[0].exc_info is not None
    sup.set_regions([])
    wait_frames(viewer)
    errors = viewer.errors
    wait_frames(viewer, 5)
    assert viewer.errors == errors, "recovered once the regions can be drawn"


def _placed_bone(running: Running) -> np.ndarray:
    """The bone mesh's vertices (V, 3) mm in the camera frame, as the scene places them: its frame's
    pose applied to the mesh's model-frame vertices."""
    from scipy.spatial.transform import Rotation

    frame = running.node("/camera/registration_bone")
    w, x, y, z = frame.wxyz
    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    V = running.node("/camera/registration_bone/mesh").vertices.astype(float) / MM
    return V @ R.T + np.asarray(frame.position) / MM


def test_show_registration_draws_the_bone_and_its_errors_and_clear_removes_them(clean):
    """A registration of the simulated patient (the real core): the placed bone, residuals, TRE
    spheres and check points are in the scene, in metres; a payload it cannot draw changes nothing."""
    from calib_core.anatomy.phantom import Patient, bone_mesh

    from .test_registration_geometry import _homogeneous, _payload

    viewer = clean.viewer
    patient = Patient(mesh=bone_mesh(rings=20, segments=21, max_edge_mm=None))
    p = _payload(patient, excluded=(1,), fle_mm=0.3, surface=30)
    V, F = np.asarray(patient.mesh.vertices), np.asarray(patient.mesh.faces)
    try:
        viewer.show_registration(p, V, F)
        assert viewer.registration == "registration 1 (proposed)"
        d = viewer.drawn_registration
        T = np.asarray(p["T_camera_model"])
        np.testing.assert_allclose(_placed_bone(clean), _homogeneous(T, V), atol=FLOAT32_MM)
        measured = clean.node("/camera/registration/measured")
        np.testing.assert_allclose(measured.points / MM, p["fiducials"]["measured"], atol=FLOAT32_MM)
        res = clean.node("/camera/registration/residuals")
        k = float(viewer.gui_reg_magnification.value)
        np.testing.assert_allclose(
            (res.points[:, 1] - res.points[:, 0]) / MM, k * (d.fiducials_predicted - d.fiducials_measured), atol=0.05
        )
        np.testing.assert_array_equal(res.colors[:, 0], d.fiducial_colors)
        assert "excluded" in clean.node("/camera/registration/fiducial_labels/1").text
        for i, t in enumerate(d.targets):
            sphere = clean.node(f"/camera/registration/targets/{i}")
            assert sphere.radius == pytest.approx(t.radius_mm * MM)
            assert f"TRE {t.rms_mm:.2f} mm" in clean.node(f"/camera/registration/target_labels/{i}").text
        assert clean.node("/camera/registration/surface").points.shape == (30, 3)
        assert clean.node("/camera/registration/check_lines").points.shape == (2, 2, 3)
        assert f"FRE {p['fre_mm']:.2f} mm over 5 fiducials (1 excluded)" in viewer.gui_registration.content
        # New browsers open on the bone.
        look = np.asarray(viewer.server.initial_camera.look_at) / MM
        assert np.linalg.norm(look - _homogeneous(T, V).mean(axis=0)) < 100.0

        viewer.gui_reg_magnification.value = "1"  # the panel redraws the residuals in place
        np.testing.assert_allclose(
            (res.points[:, 1] - res.points[:, 0]) / MM, d.fiducials_predicted - d.fiducials_measured, atol=FLOAT32_MM
        )
        bad = dict(p, T_camera_model=(2 * np.eye(4)).tolist())
        with pytest.raises(ValueError, match="rigid"):
            viewer.show_registration(bad, V, F)
        assert viewer.registration == "registration 1 (proposed)"
        assert clean.node("/camera/registration_bone/mesh") is not None
        # Another fit of the same model moves the bone's frame; the mesh is not sent again.
        mesh = clean.node("/camera/registration_bone/mesh")
        look_before = np.array(viewer.server.initial_camera.look_at)
        moved = _payload(patient, fle_mm=0.3, seed=4)
        viewer.show_registration(moved, V, F)
        assert clean.node("/camera/registration_bone/mesh") is mesh
        np.testing.assert_array_equal(viewer.server.initial_camera.look_at, look_before)  # the view is left
        np.testing.assert_allclose(_placed_bone(clean), _homogeneous(np.asarray(moved["T_camera_model"]), V), atol=1e-3)
    finally:
        viewer.clear_registration()
    assert viewer.registration is None
    assert clean.node("/camera/registration_bone/mesh") is None and clean.node("/camera/registration/measured") is None
    assert "No registration shown" in viewer.gui_registration.content


def test_a_stored_registration_is_shown_through_the_api(clean):
    """``PUT /viewer/registration``: the stored registration of the simulated patient (its mesh
    uploaded as the dashboard does) is drawn with its model; 404 for an unknown one; DELETE clears."""
    from app.auth import create_token

    from .test_registration_geometry import _homogeneous

    client = TestClient(clean.app)  # the running app's own TestClient would restart it: requests only
    token = create_token(clean.app.state.db, "admin")
    h = {"Authorization": f"Bearer {token}"}
    plan = client.get("/api/v1/sim/patient", headers=h).json()
    stl = client.get("/api/v1/sim/patient.stl", headers=h).content
    model = client.post("/api/v1/models?filename=patient.stl", content=stl, headers=h).json()
    truth = np.asarray(client.get("/api/v1/sim/truth", headers=h).json()["T_camera_model"])
    X = np.asarray(plan["fiducials_model"])
    Y = _homogeneous(truth, X) + np.random.default_rng(5).normal(0, 0.2, X.shape)
    body = {
        "model_fiducials": X.tolist(),
        "measured_fiducials": Y.tolist(),
        "model_id": model["id"],
        "targets": plan["targets"],
        "excluded": [0],
    }
    reg = client.post("/api/v1/registrations", json=body, headers=h)
    assert reg.status_code == 201, reg.text
    rid = reg.json()["id"]
    try:
        r = client.put("/api/v1/viewer/registration", json={"id": rid}, headers=h)
        assert r.status_code == 200, r.text
        assert r.json() == {
            "registration": f"registration {rid} (proposed)",
            "id": rid,
            "state": "proposed",
            "mesh": True,
        }
        assert client.get("/api/v1/viewer", headers=h).json()["registration"] == f"registration {rid} (proposed)"
        V, _ = clean.app.state.models.mesh(model["id"])
        T = np.asarray(reg.json()["T_camera_model"])
        np.testing.assert_allclose(_placed_bone(clean), _homogeneous(T, V), atol=FLOAT32_MM)
        assert clean.viewer.drawn_registration.excluded.tolist() == [True] + [False] * (len(X) - 1)
        assert client.put("/api/v1/viewer/registration", json={"id": rid + 1000}, headers=h).status_code == 404
        assert clean.viewer.registration == f"registration {rid} (proposed)"  # kept
        assert client.delete("/api/v1/viewer/registration", headers=h).status_code == 204
        assert clean.viewer.registration is None and clean.node("/camera/registration_bone/mesh") is None
    finally:
        clean.viewer.clear_registration()
