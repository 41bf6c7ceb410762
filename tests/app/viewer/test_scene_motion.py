"""The 3D scene of motion in a running service (stepped clock, a real viser server): a task's
planned path and its executed trace coloured by tracking error, drawn from the real
:class:`~app.motion.controller.MotionController`; in teleoperation, the constraint when it acts
(the region it names highlighted, an arrow along its outward normal at the tool).

Read back through viser's handles (float32 metres: positions to 1e-4 mm)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from app.viewer.geometry import (
    CONSTRAINT_COLORS,
    MM,
    PATH_COLOR,
    REGION_ACTIVE_COLOR,
    REGION_COLOR,
    polyline_segments,
    trace_segments,
)

from ..api.service_support import Service, free_port, running_service, simulated_poses

FLOAT32_MM = 1e-4


@pytest.fixture(scope="module")
def svc(tmp_path_factory) -> Iterator[Service]:
    """A service with its viewer, and a calibration in force. Never faster than real time: the
    viewer's loop (the gizmo's heartbeat) runs in real time, so the 200 ms teleop watchdog must be
    200 real ms (at the 4x speed-up it was 50, which a loaded machine's loop jitter exceeds)."""
    with running_service(tmp_path_factory.mktemp("scene-motion"), viewer_port=free_port(), stepped_speedup=1.0) as s:
        sid = s.new_session(simulated_poses(12))
        assert s.post(f"/calibrations/{sid}/solve", role="technician").status_code == 200
        assert s.post(f"/calibrations/{sid}/activate", role="technician").status_code == 200
        yield s


def _node(svc: Service, name: str):
    return svc.app.state.viewer.server.scene.get_handle_by_name(name)


def _frames(svc: Service, n: int = 3) -> None:
    viewer = svc.app.state.viewer
    start = viewer.frames
    svc.wait_for(lambda: viewer.frames >= start + n, timeout_s=10, what=f"{n} viewer frames")


def test_the_task_path_and_its_trace_coloured_by_error(svc):
    svc.restore()
    tool = np.asarray(svc.get("/tool").json()["position_mm"])
    points = [tool.tolist(), (tool + [0.0, 0.0, 5.0]).tolist()]
    r = svc.post("/tasks", role="surgeon", json={"frame": "camera", "points": points, "speed_mm_s": 4.0})
    assert r.status_code == 201, r.text
    task = r.json()
    assert svc.post("/mode", role="surgeon", json={"target": "active"}).status_code == 200
    assert svc.post(f"/tasks/{task['id']}/start", role="surgeon").status_code == 200
    svc.wait_for(lambda: svc.get(f"/tasks/{task['id']}").json()["state"] == "done", timeout_s=60, what="the task done")
    _frames(svc, 3)
    viewer = svc.app.state.viewer
    # The planned path: the resampled camera-frame path as a polyline.
    path = _node(svc, "/camera/task/path")
    assert path.visible
    np.testing.assert_allclose(path.points / MM, polyline_segments(np.asarray(task["path_camera"])), atol=FLOAT32_MM)
    assert tuple(np.asarray(path.colors).reshape(-1, 3)[0]) == PATH_COLOR
    # The trace: the measured points, each vertex coloured by its tracking error, once more at the end.
    svc.wait_for(lambda: _node(svc, "/camera/task/trace").visible, timeout_s=10, what="the trace drawn")
    _frames(svc, int(viewer.RATE_HZ / viewer.TRACE_HZ) + 2)  # past the trace's rate limit: its final draw
    trace = svc.get(f"/tasks/{task['id']}/trace").json()
    segs, colors = trace_segments(trace["measured_mm"], trace["error_mm"])
    drawn = _node(svc, "/camera/task/trace")
    assert len(segs) == len(trace["t"]) - 1 > 0
    np.testing.assert_allclose(drawn.points / MM, segs, atol=FLOAT32_MM)
    np.testing.assert_array_equal(drawn.colors, colors)
    e = svc.get(f"/tasks/{task['id']}").json()["tracking_error_mm"]
    md = viewer.gui_motion.content
    assert f"Task {task['id']}" in md and "(done)" in md, md
    assert f"RMS {e['rms']:.3f} mm, max {e['max']:.3f} mm over {e['samples']} samples" in md, md
    # Done, it stays drawn and is not read again (no new frames sent for it).
    sent = viewer.sent["motion"]
    _frames(svc, 10)
    assert viewer.sent["motion"] == sent
    svc.restore()


def test_the_constraint_highlights_its_region_and_points_out_of_it(svc):
    svc.restore()
    tool = np.asarray(svc.get("/tool").json()["position_mm"])
    centre = tool + [22.0, 0.0, 0.0]  # 17 mm from the tool: 7 mm beyond the 10 mm margin
    region = {"name": "nerve", "kind": "sphere", "params": {"centre": centre.tolist(), "radius": 5.0}}
    assert svc.post("/regions", role="surgeon", json=region).status_code == 201
    other = {"name": "far", "kind": "sphere", "params": {"centre": [0, 0, 9000], "radius": 1}}
    assert svc.post("/regions", role="surgeon", json=other).status_code == 201
    assert svc.post("/mode/takeover", role="surgeon", json={}).status_code == 200
    viewer = svc.app.state.viewer
    arrow = _node(svc, "/camera/constraint")
    seq = 0

    def push(dx: float, deadman: bool = True):
        nonlocal seq
        seq += 1
        body = {"seq": seq, "delta_mm": [dx, 0.0, 0.0], "deadman": deadman, "clutch": False}
        r = svc.post("/teleop", role="surgeon", json=body)
        assert r.status_code == 200, r.text
        return r.json()

    try:
        # Towards the region, message after message, until the scene shows the constraint acting. A
        # late message (the watchdog's 200 ms are the stepped clock's, up to 4x real time while the
        # robot moves) holds: the deadman is released and pressed again, as the operator would.
        deadline = time.monotonic() + 60
        st = push(5.0)
        while not (
            "nerve" in (st["constraint"] or {}).get("active", [])
            and arrow.visible
            and viewer._region_handles
            and tuple(viewer._region_handles[0].color) == REGION_ACTIVE_COLOR
        ):
            st = push(5.0)
            if "no teleop message" in (st["hold_reason"] or ""):  # the watchdog
                push(0.0, deadman=False)
            assert time.monotonic() < deadline, f"the constraint never showed: {st}"
        c = st["constraint"]
        assert c["status"] in ("constrained", "held") and "nerve" in c["active"], st
        # Only the region it names is highlighted; the arrow starts at the tool and points away from it.
        assert tuple(viewer._region_handles[1].color) == REGION_COLOR
        a = np.asarray(arrow.points).reshape(-1, 2, 3)[0] / MM
        out = (a[0] - centre) / np.linalg.norm(a[0] - centre)
        np.testing.assert_allclose((a[1] - a[0]) / np.linalg.norm(a[1] - a[0]), out, atol=1e-3)
        assert tuple(np.asarray(arrow.colors).reshape(-1, 3)[0]) in {
            CONSTRAINT_COLORS["constrained"],
            CONSTRAINT_COLORS["held"],
        }
        assert "nerve" in _node(svc, "/camera/constraint_label").text
    finally:
        svc.restore()
    # Out of tele-surgical: the arrow hidden, the region's own colour back.
    _frames(svc, 3)
    assert not arrow.visible


def test_dragging_the_gizmo_teleoperates_and_its_end_holds(svc):
    """The drag gizmo, driven as viser's drag callbacks drive it (start, moves, end): the deadman
    held for the drag, the tool moved by scale · the drag, a still held gizmo kept engaged past the
    200 ms watchdog by the viewer's loop, the drag's end holding the robot."""
    svc.restore()
    viewer = svc.app.state.viewer
    gizmo = _node(svc, "/camera/teleop_gizmo")
    _frames(svc)
    assert not gizmo.visible  # standby: no gizmo
    assert svc.post("/mode/takeover", role="surgeon").status_code == 200
    try:
        _frames(svc)
        tool = np.asarray(svc.get("/tool").json()["position_mm"])
        assert gizmo.visible
        np.testing.assert_allclose(np.asarray(gizmo.position) / MM, tool, atol=0.2)  # at the tool
        truth = lambda: np.asarray(svc.get("/sim/truth", role="admin").json()["tool_tip_camera_mm"])  # noqa: E731
        start = truth()
        at = np.asarray(gizmo.position, float)
        viewer.gizmo.start(at)
        assert svc.get("/teleop").json()["engaged"]
        for k in range(1, 21):  # a 20 mm drag along x
            viewer.gizmo.moved(at + np.array([k * 1.0, 0.0, 0.0]) * MM)
            _frames(svc, 1)
        clock = svc.app.state.runtime.clock
        still_from = clock()
        svc.wait_for(lambda: clock() - still_from > 0.6, timeout_s=5, what="0.6 s of a still, held gizmo")
        status = svc.get("/teleop").json()
        assert status["engaged"], status  # the viewer's heartbeat kept the operator present
        # The tool gets there at the filter's speed (4 mm/s at least): judged once it has had the
        # service's time to (a busy machine slows the stepped clock, so the drag itself may have
        # taken little of it), still engaged all the way.
        moved = svc.wait_for(
            lambda: abs((d := truth() - start)[0] - 0.2 * 20.0) < 0.3 and d.tolist(),
            timeout_s=5,
            what="the tool 4 mm along x",
        )
        np.testing.assert_allclose(moved, [0.2 * 20.0, 0.0, 0.0], atol=0.3)
        assert svc.get("/teleop").json()["engaged"]
        viewer.gizmo.end()
        status = svc.get("/teleop").json()
        assert not status["engaged"] and status["hold_reason"] == "deadman released", status
        _frames(svc)
        np.testing.assert_allclose(np.asarray(gizmo.position) / MM, svc.get("/tool").json()["position_mm"], atol=0.3)
    finally:
        viewer.gizmo.end()
        svc.to_standby()
