"""What the simulated arm's errors do to the calibration and the supervisor (``Settings.sim_arm_errors``).

For each scale of the simulator's arm errors (joint zeros 0.5°, axes 0.2° and 1 mm, backlash 0.1° /
0.01 mm at scale 1; ``calib_core.simulate.true_robot``, ``app.hardware.SimulatedRobot``), the real
service on stepped time (``create_app`` under a ``TestClient``, ``clock="stepped"``, as the API
tests run it: camera latency 30 ms, the real front end on rendered pixels):

1. a guided calibration: ``--captures`` captures (``POST /calibrations/{id}/capture``, each the
   planner's next pose), ``solve``; the result's mean position error (mean ``|t_c − t_m|`` over the
   poses, mm: what ``Settings.calibration_max_error_mm`` = 0.5 mm gates), then ``activate``;
2. at ``--check-poses`` further poses in the camera's view (drawn as the simulator draws its home),
   the robot moved there and left standing for 0.3 s: the supervisor's consistency error
   (camera-measured vs kinematically predicted platform position with the calibration in force,
   mm: the 2 mm guard of ``active``) and the open-loop tool error (the kinematic prediction of the
   tool tip against the simulator's true tip, ``/sim/truth``'s, mm).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_sim_errors.py [--scales 0 0.1 0.5 1] [--captures 30]

Prints one table (markdown); writes nothing.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

API = "/api/v1"


def run(scale: float, captures: int, check_poses: int) -> dict:
    from fastapi.testclient import TestClient

    from app.auth import create_token
    from app.db import open_database
    from app.main import create_app
    from app.settings import Settings
    from calib_core.formats import mean_position_error_mm
    from calib_core.vision.camera import default_stereo_camera
    from calib_core.workspace import TRACKABLE_VIEW, sample_poses

    with tempfile.TemporaryDirectory() as tmp:
        s = Settings(data_dir=Path(tmp), sim=True, viewer_port=0, clock="stepped", stepped_speedup=4.0,
                     sim_arm_errors=scale)  # fmt: skip
        app = create_app(s)
        db = open_database(s.url)
        h = {"Authorization": f"Bearer {create_token(db, 'admin', 'bench')}"}
        db.close()
        with TestClient(app) as c:
            rt = app.state.runtime
            clock = rt.clock

            def wait(pred, timeout_s=60.0):
                end = time.monotonic() + 300
                t_end = clock() + timeout_s
                while not pred():
                    if clock() > t_end or time.monotonic() > end:
                        raise TimeoutError("timed out")
                    time.sleep(0.02)

            wait(lambda: c.get(API + "/tool", headers=h).json()["tracking_fresh"])
            sid = c.post(API + "/calibrations", headers=h).json()["id"]
            assert c.post(API + "/mode", headers=h, json={"target": "calibrating"}).status_code == 200
            t0 = time.monotonic()
            for i in range(captures):
                r = c.post(f"{API}/calibrations/{sid}/capture", headers=h)
                assert r.status_code == 201, f"capture {i}: {r.text}"
            r = c.post(f"{API}/calibrations/{sid}/solve", headers=h)
            if r.status_code != 200:  # the solver refuses a fit that does not explain the data
                return {"scale": scale, "calibration_mm": float("nan"), "activated": False,
                        "refusal": f"solve {r.status_code}: {r.json().get('detail')}"}  # fmt: skip
            result = r.json()
            error = mean_position_error_mm(result)
            activated = c.post(f"{API}/calibrations/{sid}/activate", headers=h)
            out = {"scale": scale, "calibration_mm": error, "activated": activated.status_code == 200,
                   "capture_s": time.monotonic() - t0}  # fmt: skip
            if not out["activated"]:
                out["refusal"] = activated.json().get("detail")
                return out
            robot, sim = rt.robot, rt.hardware.robot
            view = TRACKABLE_VIEW.seen_by(default_stereo_camera())
            qs, ps = sample_poses(sim.true_model, check_poses, view=view, T_a=sim.T_a, T_b=sim.T_b,
                                  rng=np.random.default_rng(5))  # fmt: skip
            cons, tool = [], []
            cal = rt.supervisor.calibration
            for q, p in zip(qs, ps, strict=True):
                sim.command(q, p)
                wait(lambda q=q, p=p: sim.at(q, p))
                t_at = clock()
                wait(lambda t_at=t_at: clock() > t_at + 0.3)  # fresh frames of the robot standing there
                cons.append(rt.supervisor.guard_values(entering=True)["consistency_error_mm"])
                truth = c.get(API + "/sim/truth", headers=h).json()["tool_tip_camera_mm"]
                predicted = robot.tool_in_camera(*sim.joints(), cal.T_a, cal.T_b)
                tool.append(float(np.linalg.norm(predicted - np.asarray(truth))))
            out |= {"consistency_mm": cons, "tool_mm": tool}
            c.post(API + "/mode", headers=h, json={"target": "standby"})
            return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[0.0, 0.1, 0.5, 1.0])
    ap.add_argument("--captures", type=int, default=30)
    ap.add_argument("--check-poses", type=int, default=5)
    a = ap.parse_args()
    print(
        "| scale | calibration mean error (mm) | activated | "
        "consistency mean / max (mm) | open-loop tool mean / max (mm) |"
    )
    print("|---|---|---|---|---|")
    for scale in a.scales:
        r = run(scale, a.captures, a.check_poses)
        if r["activated"]:
            cons, tool = np.array(r["consistency_mm"]), np.array(r["tool_mm"])
            print(f"| {scale:g} | {r['calibration_mm']:.3f} | yes | {cons.mean():.2f} / {cons.max():.2f} | "
                  f"{tool.mean():.2f} / {tool.max():.2f} |", flush=True)  # fmt: skip
        else:
            print(f"| {scale:g} | {r['calibration_mm']:.3f} | no: {r['refusal']} | – | – |", flush=True)


if __name__ == "__main__":
    main()
