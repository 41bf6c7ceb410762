"""``hybridcal serve`` without ``--sim``: against the ACL simulator on a pty (a process of its own)
and a folder of image pairs as the camera; the controller killed → the service latches ``fault``.

The camera source is ``folder:PATH`` (blank pairs at the stereo file's image size): a UVC camera
does not exist on a CI machine, and the folder source is what ``open_source`` offers in its place.
"""

from __future__ import annotations

import os
import signal

import cv2
import httpx
import numpy as np

from calib_core.vision.camera import default_stereo_camera

from .process_support import audit_entries, auth, create_token, start_acl_simulator, wait_until

WAIT_S = 60.0


def test_serve_starts_with_the_serial_robot_and_a_camera_source_and_faults_when_the_controller_dies(servers, tmp_path):
    link = tmp_path / "scorbot"
    sim = start_acl_simulator(link)
    try:
        stereo = default_stereo_camera()
        stereo.save(tmp_path / "stereo.yaml")
        frames = tmp_path / "frames"
        frames.mkdir()
        w, h = stereo.image_size
        for i in range(3):
            for side in ("left", "right"):
                cv2.imwrite(str(frames / f"{i:03d}_{side}.png"), np.full((h, w), 40, np.uint8))
        data = tmp_path / "data"
        token = create_token(data, "admin")
        devices = [
            "--robot-serial",
            str(link),
            "--camera",
            f"folder:{frames}",
            "--stereo",
            str(tmp_path / "stereo.yaml"),
        ]
        server = servers(data, devices=devices).wait_ready()
        with httpx.Client(base_url=server.url, timeout=10.0) as c:
            robot = c.get("/api/v1/robot", headers=auth(token)).json()
            assert robot["simulated"] is False
            assert robot["q_serial"] == [0.0] * 5 and robot["q_parallel"] == [0.0] * 3  # the encoders at 0 counts
            assert c.get("/api/v1/mode", headers=auth(token)).json()["mode"] == "standby"
            assert wait_until(lambda: c.get("/api/v1/tracking", headers=auth(token)).json()["frames"] >= 1, WAIT_S)

            os.kill(sim.pid, signal.SIGKILL)  # the controller gone: the port vanishes
            sim.wait(WAIT_S)

            def mode():
                return c.get("/api/v1/mode", headers=auth(token)).json()

            assert wait_until(lambda: mode()["mode"] == "fault", WAIT_S), mode()
            m = mode()
            assert [a["name"] for a in m["alarms"]] == ["robot_fault"] and m["alarms"][0]["priority"] == "high"
            entries, verification = audit_entries(c, auth(token))
            assert verification["ok"]
            fault = [e for e in entries if e["event"] == "robot_fault"]
            assert len(fault) == 1 and (fault[0]["from"], fault[0]["to"]) == ("standby", "fault")
            assert str(link) in fault[0]["reason"], fault[0]["reason"]
    finally:
        sim.kill()
        sim.wait(WAIT_S)
