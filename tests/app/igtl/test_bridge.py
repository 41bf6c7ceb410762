"""The OpenIGTLink bridge against a real peer (pyigtl's client) on the running in-process service.

One service on stepped time for the module (``tests/app/api/service_support``), its bridge on a
port the system picks (``igtl_port=0``; ``GET /igtl`` says which). Waits count the service's
own seconds; nothing is timed on the wall clock.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Iterator

import numpy as np
import pytest
from pyigtl import PointMessage, StringMessage

from app.igtl.bridge import OUT_QUEUE
from app.igtl.messages import (
    DEVICES,
    NAME_BYTES,
    PLUS_SEPARATOR,
    PLUS_TRANSFORM,
    STATUS_CONFIG_ERROR,
    STATUS_NOT_READY,
    STATUS_OK,
)
from app.runtime import TRACK_HZ
from app.supervisor.regions import icosphere
from tests.app.api.service_support import Service, running_service

from .igtl_support import RecordingClient


@pytest.fixture(scope="module")
def service(tmp_path_factory) -> Iterator[Service]:
    with running_service(tmp_path_factory.mktemp("igtl"), igtl_port=0) as svc:
        yield svc


def _status(service) -> dict:
    return service.get("/igtl").json()


@pytest.fixture
def client(service) -> Iterator[RecordingClient]:
    c = RecordingClient("127.0.0.1", _status(service)["port"])
    service.wait_for(lambda: c.latest("TRANSFORM", "ToolTipToCamera"), what="the first ToolTipToCamera")
    yield c
    c.stop()


def test_device_names_follow_plus_and_fit_the_header(service, client):
    for d in DEVICES:
        assert len(d.name.encode()) <= NAME_BYTES, d.name
        if d.type.startswith("TRANSFORM"):
            assert PLUS_TRANSFORM.match(d.name) and len(PLUS_SEPARATOR.findall(d.name)) == 1, d.name
    # Everything the bridge sent this client is in the table (so the table is what is checked).
    service.wait_for(lambda: client.latest("POLYDATA", "ForbiddenRegions"), what="the regions' mesh")
    sent = {m.device_name for m in client.messages()}
    assert sent <= {d.name for d in DEVICES}, sent - {d.name for d in DEVICES}
    assert {"ToolTipToCamera", "PlatformToCamera", "SerialBaseToCamera", "RobotMode", "RobotAlarms"} <= sent


def test_transforms_arrive_at_the_tracking_rate_with_the_values_the_api_reports(service, client):
    clock = service.app.state.runtime.clock
    n0, t0 = len(client.messages("TRANSFORM", "ToolTipToCamera")), clock()
    service.wait_for(lambda: clock() - t0 >= 2.0, what="2 s of the service's time")
    n1, t1 = len(client.messages("TRANSFORM", "ToolTipToCamera")), clock()
    expected = TRACK_HZ * (t1 - t0)
    assert 0.75 * expected <= n1 - n0 <= 1.1 * expected + 1, (n1 - n0, expected)
    # The robot stands: the last transform is the tracked tool GET /tool reports (mm, camera frame),
    # within the tracking's frame-to-frame noise.
    tip_message = client.latest("TRANSFORM", "ToolTipToCamera")
    tip = tip_message.matrix
    tool = np.array(service.get("/tool").json()["position_mm"])
    assert np.linalg.norm(tip[:3, 3] - tool) < 0.2, (tip[:3, 3], tool)
    # The same frame's platform (same capture timestamp) has the tip's axes.
    stamp = tip_message.timestamp
    platform = service.wait_for(
        lambda: next((m for m in client.messages("TRANSFORM", "PlatformToCamera") if m.timestamp == stamp), None),
        what="the platform of the tip's frame",
    ).matrix
    np.testing.assert_allclose(platform[:3, :3], tip[:3, :3], atol=1e-6)
    assert client.latest("STATUS", "ToolTipToCamera").code == STATUS_OK
    # No calibration in force yet: SerialBaseToCamera's status says so; once one is, T_a arrives.
    assert service.get("/robot").json()["calibration_in_force"] is None
    assert client.latest("STATUS", "SerialBaseToCamera").status_string == "no calibration in force"
    service.calibrate()
    T_a = np.array(service.get("/robot").json()["calibration_in_force"]["T_a"])
    got = service.wait_for(lambda: client.latest("TRANSFORM", "SerialBaseToCamera"), what="T_a over OpenIGTLink")
    np.testing.assert_allclose(got.matrix, T_a, atol=1e-3)  # float32 on the wire: ~1e-4 mm at 1 m
    assert client.latest("STATUS", "SerialBaseToCamera").code == STATUS_OK


def test_stale_tracking_is_said_in_the_status(service, client):
    camera = service.app.state.runtime.hardware.camera
    camera.alive = False
    try:
        status = service.wait_for(
            lambda: (s := client.latest("STATUS", "ToolTipToCamera")) and s.code == STATUS_NOT_READY and s,
            what="a NOT_READY status for the tool",
        )
        assert "stale" in status.status_string or "lost" in status.status_string, status.status_string
    finally:
        camera.alive = True
    service.wait_for(lambda: client.latest("STATUS", "ToolTipToCamera").code == STATUS_OK, what="tracked again")


def _tasks(service) -> list[dict]:
    return service.get("/tasks").json()["tasks"]


def test_a_point_list_becomes_a_planned_task_that_does_not_move_the_robot(service, client):
    if service.get("/robot").json()["calibration_in_force"] is None:
        service.calibrate()
    before = service.get("/robot").json()
    tool = np.array(service.get("/tool").json()["position_mm"])
    path = np.array([tool + [0.0, 2.0, 0.0], tool + [5.0, 2.0, 0.0]])
    known = {t["id"] for t in _tasks(service)}
    client.send_message(PointMessage(positions=path, names=["entry", "target"], device_name="Path"), wait=False)
    task = service.wait_for(
        lambda: next((t for t in _tasks(service) if t["id"] not in known), None), what="the proposed task"
    )
    assert task["origin"] == "igtl" and task["state"] == "planned", task
    assert task["created_by"].startswith("igtl:") and task["frame"] == "camera"
    full = service.get(f"/tasks/{task['id']}").json()
    assert np.linalg.norm(np.array(full["path_camera"][0]) - path[0]) < 1e-3
    reply = service.wait_for(lambda: client.latest("STATUS", "Path"), what="the proposal's answer")
    assert reply.code == STATUS_OK and f"task {task['id']}" in reply.status_string
    # One point: a target, the path from the tool now to it.
    client.send_message(PointMessage(positions=tool + [0.0, 4.0, 0.0], device_name="Target"), wait=False)
    service.wait_for(lambda: client.latest("STATUS", "Target"), what="the target's answer")
    assert client.latest("STATUS", "Target").code == STATUS_OK, client.latest("STATUS", "Target").status_string
    # A path the robot cannot run: refused, said back, counted.
    dropped = _status(service)["dropped"]
    client.send_message(PointMessage(positions=path + [5000.0, 0.0, 0.0], device_name="Far"), wait=False)
    far = service.wait_for(lambda: client.latest("STATUS", "Far"), what="the refusal")
    assert far.code == STATUS_CONFIG_ERROR and "refused" in far.status_string
    assert _status(service)["dropped"] == dropped + 1
    # Nothing moved: a second of the service's time later the joints are where they were.
    clock = service.app.state.runtime.clock
    t0 = clock()
    service.wait_for(lambda: clock() - t0 >= 1.0, what="1 s of the service's time")
    after = service.get("/robot").json()
    assert not after["moving"] and service.mode() == "standby"
    np.testing.assert_array_equal(after["q_serial"], before["q_serial"])
    np.testing.assert_array_equal(after["q_parallel"], before["q_parallel"])
    assert all(t["state"] == "planned" for t in _tasks(service) if t["origin"] == "igtl")
    for t in _tasks(service):
        if t["state"] == "planned":
            service.post(f"/tasks/{t['id']}/abort", role="surgeon")


def _raw(service, *, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf is not None:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.connect(("127.0.0.1", _status(service)["port"]))
    service.wait_for(lambda: _status(service)["client_connected"], what="the raw client connected")
    return s


def test_bad_messages_are_dropped_and_counted(service):
    s = _raw(service)
    try:
        dropped = _status(service)["dropped"]
        good = StringMessage("hello", device_name="Hello").pack()
        bad_crc = good[:50] + struct.pack("> Q", 12345) + good[58:]
        unknown = b"\x00\x01" + b"FOOBAR".ljust(12, b"\0") + good[14:]  # same body and CRC, a type nobody knows
        s.sendall(bad_crc + unknown + good)
        s.sendall(PointMessage(positions=[1.0, 2.0, 3.0], device_name="Short").pack()[:-10])  # cut short...
        s.sendall(b"\xff" * 10)  # ... and completed with other bytes: a wrong CRC
        st = service.wait_for(lambda: (x := _status(service))["dropped"] >= dropped + 4 and x, what="4 drops")
        assert st["dropped"] == dropped + 4 and st["client_connected"], st
        assert "CRC" in st["last_error"]["reason"], st["last_error"]
        # A header that is not one (body size past any message): the framing is lost, the client dropped.
        header = b"\x00\x01" + b"POINT".ljust(12, b"\0") + b"x" * 20 + b"\0" * 8 + struct.pack("> Q", 2**40)
        s.sendall(header + b"\0" * 8)
        st = service.wait_for(lambda: (x := _status(service))["dropped"] == dropped + 5 and x, what="the 5th drop")
        service.wait_for(lambda: not _status(service)["client_connected"], what="the client dropped")
    finally:
        s.close()


def test_a_stalled_or_vanished_client_never_holds_the_ticks_and_the_next_one_is_served(service):
    """A client that reads nothing fills its buffers: the bridge drops its oldest messages
    (counted) while the supervisor keeps ticking — on stepped time the service's clock advances
    only by ticks, so a tick held by the bridge would stop it. The next client is then served."""
    rt = service.app.state.runtime
    stalled = _raw(service, rcvbuf=4096)
    # A mesh region of ~110 kB (far from the tool) fills the kernel buffers at once: then the queue fills in seconds.
    ball = icosphere(rt.supervisor.tool_position() + [0.0, 0.0, 400.0], 5.0, 4)
    params = {"vertices": ball.vertices.tolist(), "faces": ball.faces.tolist()}
    big = service.post("/regions", role="surgeon", json={"name": "big", "kind": "mesh", "params": params})
    assert big.status_code == 201, big.text
    try:
        t0 = rt.clock()
        sent0 = _status(service)["send_dropped"]
        service.wait_for(
            lambda: _status(service)["send_dropped"] > sent0,
            timeout_s=60.0,
            what="the bridge to drop messages the stalled client does not read",
        )
        assert _status(service)["queued"] <= OUT_QUEUE
        t1 = rt.clock()
        service.wait_for(lambda: rt.clock() >= t1 + 1.0, what="ticks while the client stalls")
        assert rt.clock() - t0 >= 1.0
        # The next client replaces the stalled one and gets the stream.
        nxt = RecordingClient("127.0.0.1", _status(service)["port"])
        try:
            service.wait_for(lambda: nxt.latest("TRANSFORM", "ToolTipToCamera"), what="the next client's stream")
        finally:
            nxt.stop()
    finally:
        stalled.close()
        service.delete(f"/regions/{big.json()['id']}")
    # A client that vanishes (its socket closed) is noticed, and the one after it served.
    service.wait_for(lambda: not _status(service)["client_connected"], what="the vanished client noticed")
    after = RecordingClient("127.0.0.1", _status(service)["port"])
    try:
        service.wait_for(lambda: after.latest("TRANSFORM", "ToolTipToCamera"), what="the stream after a vanished one")
    finally:
        after.stop()


def test_registration_bone_model_regions_and_mode_follow_their_changes(service, client):
    """ModelToCamera is the registration GET /registration reports, BoneModel its mesh (model
    frame), ForbiddenRegions the regions in force (camera frame), RobotMode the mode."""
    from calib_core.anatomy.paired import transform_points

    stl = service.get("/sim/patient.stl")
    model = service.post("/models", role="surgeon", params={"filename": "femur.stl"}, content=stl.content).json()
    plan = service.get("/sim/patient").json()
    T_true = service.app.state.runtime.hardware.patient.T_camera_model
    body = {
        "model_fiducials": plan["fiducials_model"],
        "measured_fiducials": transform_points(T_true, np.asarray(plan["fiducials_model"], float)).tolist(),
        "model_id": model["id"],
    }
    reg = service.post("/registrations", role="surgeon", json=body).json()
    assert service.post(f"/registrations/{reg['id']}/accept", role="surgeon").status_code == 200
    T = np.array(service.get("/registration").json()["T_camera_model"])
    got = service.wait_for(lambda: client.latest("TRANSFORM", "ModelToCamera"), what="ModelToCamera")
    np.testing.assert_allclose(got.matrix, T, atol=1e-3)
    mesh = service.get(f"/models/{model['id']}/mesh").json()
    bone = service.wait_for(
        lambda: (b := client.latest("POLYDATA", "BoneModel")) and len(b.points) and b, what="the bone model"
    )
    np.testing.assert_allclose(bone.points, mesh["vertices"], atol=1e-3)  # model frame, float32
    np.testing.assert_array_equal(bone.triangles(), mesh["faces"])
    # A region: its mesh arrives, on the sphere (camera frame).
    centre = (T[:3, 3] + [0.0, 0.0, -80.0]).tolist()
    region = {"name": "artery", "kind": "sphere", "frame": "camera", "params": {"centre": centre, "radius": 6.0}}
    n = len(client.messages("POLYDATA", "ForbiddenRegions"))
    created = service.post("/regions", role="surgeon", json=region)
    assert created.status_code == 201, created.text
    regions = service.wait_for(
        lambda: (
            len(client.messages("POLYDATA", "ForbiddenRegions")) > n and client.latest("POLYDATA", "ForbiddenRegions")
        ),
        what="the regions' new mesh",
    )
    np.testing.assert_allclose(np.linalg.norm(regions.points - centre, axis=1), 6.0, atol=1e-3)
    service.delete(f"/regions/{created.json()['id']}")
    # The mode: an e-stop is a PANIC status with its reason, the STRING says the mode.
    assert service.post("/mode/estop", role="observer", json={"reason": "igtl test"}).status_code == 200
    try:
        panic = service.wait_for(
            lambda: (s := client.latest("STATUS", "RobotMode")) and s.code == 3 and s, what="the fault's status"
        )
        assert panic.error_name == "fault" and client.latest("STRING", "RobotMode").string.startswith("fault")
    finally:
        service.restore()
        service.post(f"/registrations/{reg['id']}/reject", role="surgeon")
