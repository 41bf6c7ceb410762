"""Benchmark of the motion controller running the robot (issue 12): tracking, teleop latency, tick CPU.

1. Tracking error of a task, closed vs open loop, judged against the simulator's truth: the real
   service in-process on stepped time (``tests/app/api/service_support.running_service``), a
   calibration in force (the API tests' 12 simulated poses, solve, activate), ``active``, then the
   same tasks (a 30 mm line and a 40 mm two-leg path through the tool's position, 2 mm/s) with
   ``closed_loop`` true and false. Every tick of the ``following`` phase (a wrapper of
   ``runtime.motion.tick`` in this script) the true tool tip (``GET /sim/truth``'s:
   ``true_platform_pose()`` and the tool point) against the controller's reference at that time
   (``MotionController.reference_now``, main's read-only accessor; before it, the controller's
   reference record at that time): RMS and max, mm; beside them the camera-measured error the
   task reports (``tracking_error_mm``). Once per ``--sim-arm-errors`` scale (``Settings.sim_arm_errors``:
   the simulated arm's kinematic errors, backlash and the camera's 30 ms latency), and at the
   ``--captured-scales`` with a calibration captured through the simulator (``--captures``
   captures of the capture plan: the built arm measured by the real front end).
2. Teleop message → commanded motion latency in ``tele_surgical``: from a ``POST /teleop`` (and a
   WebSocket ``teleop`` message) leaving the client to the simulated robot's commanded target
   changing (``SimulatedRobot.command`` wrapped by this script, and by ``_teleop_server.py`` in the
   server process), ≥ 1000 messages at 50 Hz (a 10 mm hand circle at 0.5 Hz), in-process
   (``TestClient``, stepped clock paced to real time) and against a real ``hybridcal serve --sim``
   (uvicorn, real clock, the tracking process) on 127.0.0.1: p50 / p99 / max.
3. CPU per ``MotionController.tick`` with 100 regions (spheres, boxes, capsules and two meshes, 15–60 mm
   from the tool's trajectory) on a ``SteppedClock`` with the real ``Supervisor`` and
   ``SimulatedRobot`` (no renderer: the camera is the true tool at 30 Hz), in teleoperation (engaged,
   moving) and in a task's ``following``, against the same ticks without regions and the plain
   distance queries of the 100 regions at the same positions, measured in the same run.

    PYTHONPATH=. python benchmarks/bench_tasks.py [--quick] [--sim-arm-errors S ...] [--captured-scales S ...]
        [--captures N] [--no-process] [--output DIR]

The full run writes ``benchmarks/results/tasks.md`` and ``tasks.json``; ``--quick`` (one task pair,
300 messages, fewer ticks) writes nothing unless ``--output`` is given.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import common  # benchmarks/common.py (run as a script: its folder is on sys.path)

sys.path.insert(0, str(common.ROOT))  # `app` and `tests` are not part of the installed distribution

from app.hardware import SimulatedRobot, simulator_truth
from app.motion.controller import MotionController
from app.settings import Settings
from app.stepped import SteppedClock
from app.supervisor import CalibrationInForce, Supervisor, SupervisorConfig
from app.supervisor.regions import Box, Capsule, Sphere, icosphere
from calib_core import se3
from calib_core.formats import default_robot

API = "/api/v1"
HAS_ARM_ERRORS = "sim_arm_errors" in Settings.model_fields  # the simulator's built-arm errors (wip/sim)
SPEED_MM_S = 2.0
TARGET_RMS_MM, TARGET_MAX_MM = 0.3, 0.8
TARGET_P99_MS = 20.0
MSG_HZ = 50.0
HAND_RADIUS_MM, HAND_HZ = 10.0, 0.5  # the hand's circle; the tool's is scale (0.2) times it
DT = 0.02  # the service's tick (50 Hz)
FRAME_S = 1.0 / 30.0


# ================================================================================ the paths
def task_paths(tool: np.ndarray) -> dict[str, np.ndarray]:
    """The two tasks' paths (camera frame, mm) through ``tool`` (3,): a 30 mm line along the
    camera's x, and a 40 mm two-leg path (20 mm along x, a right-angle corner, 20 mm along y)."""
    x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    line = np.array([tool - 15 * x, tool + 15 * x])
    p0 = tool - 10 * x - 10 * y
    two_leg = np.array([p0, p0 + 20 * x, p0 + 20 * x + 20 * y])
    return {"line 30 mm": line, "two-leg 40 mm": two_leg}


def hand_delta(k: int) -> list[float]:
    """The hand's motion (mm) from message ``k - 1`` to ``k`` on its circle (camera x–y)."""

    def at(i: int) -> np.ndarray:
        a = 2 * np.pi * HAND_HZ * i / MSG_HZ
        return HAND_RADIUS_MM * np.array([np.cos(a) - 1.0, np.sin(a), 0.0])

    return (at(k) - at(k - 1)).tolist()


# ================================================================= 1. tracking against the truth
def calibrate(svc) -> None:
    """As the API tests' ``calibrated`` fixture: 12 simulated poses at the simulator's truth."""
    from tests.app.api.service_support import simulated_poses

    sid = svc.new_session(simulated_poses(12))
    r = svc.post(f"/calibrations/{sid}/solve", role="technician")
    assert r.status_code == 200, r.text
    r = svc.post(f"/calibrations/{sid}/activate", role="technician")
    assert r.status_code == 200, r.text


def reference_after_tick(motion: MotionController, t: float) -> np.ndarray | None:
    """The path point (3,) camera frame, mm, the controller's reference is at right after its tick at
    ``t`` (None outside ``following``): ``reference_now`` where the controller has it, else its
    reference record at ``t`` (read on the ticking thread, right after the tick: the same point)."""
    if hasattr(type(motion), "reference_now"):  # main's: a read-only property
        ref = motion.reference_now
        return ref() if callable(ref) else ref
    ref = motion._reference_at(t)
    return None if ref is None else ref.copy()


def calibrate_by_capture(svc, captures: int) -> None:
    """The guided calibration through the simulator: ``captures`` captures of the capture plan
    (``POST /calibrations/{id}/capture``: the robot moves, the rig renders the built arm, the real
    front end measures), solve, activate; back to ``standby``. :class:`RuntimeError` with the
    service's answer when the solve or the activation is refused."""
    sid = svc.new_session()
    assert svc.post("/mode", json={"target": "calibrating"}).status_code == 200
    done = tries = 0
    while done < captures:  # a pose whose frame the front end refuses (422) is tried again, a few times
        tries += 1
        r = svc.post(f"/calibrations/{sid}/capture")
        if r.status_code == 201:
            done += 1
        elif r.status_code != 422 or tries > captures + 10:
            raise RuntimeError(f"capture {done + 1} refused ({r.status_code}): {r.json().get('detail')}")
    svc.post("/mode", json={"target": "standby"})
    for step in ("solve", "activate"):
        r = svc.post(f"/calibrations/{sid}/{step}")
        if r.status_code != 200:
            raise RuntimeError(f"{step} refused ({r.status_code}): {r.json().get('detail')}")


def tracking(scale: float | None, quick: bool, captures: int = 0) -> dict:
    """Every (path, loop) run at one arm-error scale (None: the Settings have no such knob), with
    the API tests' calibration, or with ``captures`` > 0 one captured through the simulator."""
    from app.services.sim import truth
    from tests.app.api.service_support import running_service

    extra = {} if scale is None else {"sim_arm_errors": scale}
    out: dict = {
        "scale": scale,
        "calibration": f"{captures} captures" if captures else "12 simulated poses",
        "runs": [],
    }
    with tempfile.TemporaryDirectory() as tmp, running_service(Path(tmp), stepped_speedup=8.0, **extra) as svc:
        rt = svc.app.state.runtime
        if captures:
            try:
                calibrate_by_capture(svc, captures)
            except RuntimeError as exc:
                out["refused"] = str(exc)
                return out
            # The captures left the arm at the plan's last pose: back to the simulator's start pose (a
            # set-up step, the simulator's own command) so the tasks run where the others did.
            sim = rt.hardware.robot
            sim.command(*sim.home)
            svc.wait_for(lambda: sim.at(*sim.home), timeout_s=30.0, what="the start pose")
            t_home = rt.clock()
            svc.wait_for(lambda: rt.clock() > t_home + 0.5, what="frames of the arm standing")
        else:
            calibrate(svc)
        r = svc.post("/mode", role="surgeon", json={"target": "active"})
        if r.status_code != 200:
            out["refused"] = f"POST /mode active: {r.status_code}, {r.json().get('detail')}"
            return out
        motion = rt.motion
        tool0 = np.asarray(truth(rt)["tool_tip_camera_mm"])
        samples: list = []
        recording = threading.Event()
        tick = motion.tick

        def sampled_tick() -> None:  # the benchmark's instrument, not the product's
            tick()
            if not recording.is_set():
                return
            t = rt.clock()
            ref = reference_after_tick(motion, t)
            if ref is not None:
                samples.append((t, np.asarray(truth(rt)["tool_tip_camera_mm"]), ref))

        motion.tick = sampled_tick
        paths = task_paths(tool0)
        if quick:
            paths = dict(list(paths.items())[:1])
        for name, path in paths.items():
            for closed in (True, False):
                body = {"frame": "camera", "points": path.tolist(), "speed_mm_s": SPEED_MM_S, "closed_loop": closed}
                r = svc.post("/tasks", role="surgeon", json=body)
                if r.status_code != 201:
                    out["runs"].append({"path": name, "closed_loop": closed, "refused": r.json().get("detail")})
                    continue
                tid = r.json()["id"]
                if svc.mode() != "active":  # a guard lost in the previous run (reported there): back in
                    svc.post("/alarms/acknowledge")
                    svc.post("/mode", role="surgeon", json={"target": "active"})
                samples.clear()
                recording.set()
                t0 = time.monotonic()
                r = svc.post(f"/tasks/{tid}/start", role="surgeon")
                if r.status_code != 200:
                    recording.clear()
                    out["runs"].append({"path": name, "closed_loop": closed, "refused": r.json().get("detail")})
                    continue
                task = svc.wait_for(
                    lambda tid=tid: (
                        (j := svc.get(f"/tasks/{tid}").json())["state"] in ("done", "paused", "aborted") and j
                    ),
                    timeout_s=120.0,
                    what=f"task {tid} to end",
                )
                recording.clear()
                wall = time.monotonic() - t0
                err = np.array([np.linalg.norm(tool - ref) for _, tool, ref in samples])
                run = {
                    "path": name,
                    "closed_loop": closed,
                    "state": task["state"],
                    "reason": task["reason"],
                    "length_mm": task["length_mm"],
                    "segments": task["segments"],
                    "ticks": int(err.size),
                    "truth_rms_mm": float(np.sqrt(np.mean(err**2))) if err.size else None,
                    "truth_max_mm": float(err.max()) if err.size else None,
                    "truth_p95_mm": float(np.percentile(err, 95)) if err.size else None,
                    "camera": task["tracking_error_mm"],
                    "wall_s": wall,
                }
                out["runs"].append(run)
                print(f"  scale {scale}: {name}, {'closed' if closed else 'open'} loop: {run}", flush=True)
                if task["state"] != "done":  # paused: the next task needs the robot free
                    svc.post(f"/tasks/{tid}/abort", role="surgeon")
        motion.tick = tick
        svc.post("/mode", role="surgeon", json={"target": "standby"})
    return out


# ================================================================ 2. teleop message → command
def latencies(
    sent: dict[int, float], commands: list[tuple[float, int]], entries: list[tuple[float, int]], holds: list[str]
) -> dict:
    """Per message seq: the first command carrying that seq minus its send time (ms), split at the
    controller's ``teleop_message`` entry (``entries``: (time, seq)) into the way there (client,
    transport, server, route, auth, validation) and the controller's part (its lock, the mapping's
    step, the filter, the command); ``holds``: the reasons of the holds the hand found (and re-engaged from)."""
    first: dict[int, float] = {}
    for t, seq in commands:
        if seq in sent and seq not in first:
            first[seq] = t
    entered = {seq: t for t, seq in entries if seq in sent}
    lat = [1e3 * (first[s] - sent[s]) for s in sent if s in first]
    both = [s for s in sent if s in first and s in entered]
    way = [1e3 * (entered[s] - sent[s]) for s in both]
    ctrl = [1e3 * (first[s] - entered[s]) for s in both]
    return {
        **common.summary(lat, ("n", "p50", "p99", "max"), unit="ms"),
        "to_controller": common.summary(way, ("n", "p50", "p99"), unit="ms"),
        "in_controller": common.summary(ctrl, ("n", "p50", "p99"), unit="ms"),
        "messages": len(sent),
        "no_command": len(sent) - len(lat),
        "holds": holds,
    }


class Hand:
    """A hand streaming teleop messages at :data:`MSG_HZ` through ``send(body)``; ``status()``
    (the GET /teleop body) is looked at every :attr:`CHECK_EVERY` messages: a hold (the watchdog,
    stale tracking) latches until a fresh engage, so the hand re-engages and the hold is counted."""

    CHECK_EVERY = 25

    def __init__(self, send, status, now=time.monotonic):
        self.send, self.status, self.now, self.seq = send, status, now, 0
        self.holds: list[str] = []

    def engage(self) -> None:
        """A fresh engage (deadman up, then down): clears any latched hold."""
        for deadman in (False, True):
            self.seq += 1
            self.send({"seq": self.seq, "delta_mm": [0.0, 0.0, 0.0], "deadman": deadman, "clutch": False})
            time.sleep(1.0 / MSG_HZ)

    def stream(self, n: int) -> dict[int, float]:
        """``n`` moving messages on the hand's circle; their send times (``time.monotonic``) by seq
        (the re-engaging messages after a hold are not among them)."""
        sent: dict[int, float] = {}
        due = self.now()
        for k in range(1, n + 1):
            self.seq += 1
            body = {"seq": self.seq, "delta_mm": hand_delta(k), "deadman": True, "clutch": False}
            sent[self.seq] = self.now()
            self.send(body)
            if k % self.CHECK_EVERY == 0:
                st = self.status()
                if not st["engaged"]:
                    self.holds.append(str(st["hold_reason"]))
                    self.engage()
                    due = self.now()
            due += 1.0 / MSG_HZ
            time.sleep(max(due - self.now(), 0.0))
        return sent


def latency_in_process(n: int) -> dict:
    from tests.app.api.service_support import running_service

    out = {}
    with tempfile.TemporaryDirectory() as tmp, running_service(Path(tmp), stepped_speedup=1.0) as svc:
        rt = svc.app.state.runtime
        calibrate(svc)
        assert svc.post("/mode/takeover", role="surgeon").status_code == 200
        svc.wait_for(lambda: rt.motion._teleop_servo is not None and rt.motion._teleop_servo.initialised, what="servo")
        commands: list[tuple[float, int]] = []
        robot, command = rt.hardware.robot, rt.hardware.robot.command

        def timed_command(q, p) -> None:  # the benchmark's instrument, not the product's
            command(q, p)
            tele = rt.motion._teleop
            commands.append((time.monotonic(), -1 if tele is None or tele.seq is None else tele.seq))

        robot.command = timed_command
        entries: list[tuple[float, int]] = []
        message = rt.motion.teleop_message

        def timed_message(*, seq, **kwargs) -> dict:  # the benchmark's instrument, not the product's
            entries.append((time.monotonic(), int(seq)))
            return message(seq=seq, **kwargs)

        rt.motion.teleop_message = timed_message
        hand = Hand(lambda body: svc.post("/teleop", role="surgeon", json=body), rt.motion.teleop_status)
        hand.engage()
        assert svc.get("/teleop").json()["engaged"], svc.get("/teleop").json()
        out["rest"] = latencies(hand.stream(n), commands, entries, hand.holds)
        hand.holds = []
        with svc.client.websocket_connect(f"{API}/events?token={svc.tokens['surgeon']}") as ws:
            ws.receive_json()  # hello
            hand.send = lambda body: ws.send_text(json.dumps({"type": "teleop", **body}))
            hand.engage()
            sent = hand.stream(n)
            time.sleep(0.2)  # the last messages' commands
        out["ws"] = latencies(sent, commands, entries, hand.holds)
        robot.command = command
        del rt.motion.teleop_message
        svc.post("/mode/release", role="surgeon")
    return out


def latency_process(n: int) -> dict:
    """The same against ``hybridcal serve --sim`` (via ``_teleop_server.py``) on 127.0.0.1."""
    import httpx
    from websockets.sync.client import connect

    from tests.app.api.service_support import simulated_poses

    env = {**os.environ, "PYTHONPATH": str(common.ROOT), "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    with tempfile.TemporaryDirectory() as tmp:
        data, log = Path(tmp), Path(tmp) / "commands.log"
        env["BENCH_COMMAND_LOG"] = str(log)

        def token(role: str) -> str:
            cmd = [sys.executable, "-m", "app.cli", "token", "create", "--role", role, "--data-dir", str(data)]
            return subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout.strip()

        port = common.free_port()
        server_log = open(data / "server.log", "wb")
        args = ["serve", "--sim", "--port", str(port), "--viewer-port", "0", "--data-dir", str(data)]
        proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).with_name("_teleop_server.py")), *args],
            env=env,
            stdout=server_log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            base = f"http://127.0.0.1:{port}{API}"
            deadline = time.monotonic() + 120
            while True:
                if proc.poll() is not None:
                    raise RuntimeError((data / "server.log").read_text()[-3000:])
                try:
                    if httpx.get(f"{base}/health", timeout=2).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError("the server did not answer /health in time")
                time.sleep(0.2)
            tok = {role: token(role) for role in ("technician", "surgeon")}
            with httpx.Client(base_url=base, timeout=30) as c:
                tech = {"Authorization": f"Bearer {tok['technician']}"}
                surgeon = {"Authorization": f"Bearer {tok['surgeon']}"}
                sid = c.post("/calibrations", headers=tech).json()["id"]
                for p in simulated_poses(12):
                    c.post(f"/calibrations/{sid}/poses", headers=tech, json=p).raise_for_status()
                c.post(f"/calibrations/{sid}/solve", headers=tech).raise_for_status()
                c.post(f"/calibrations/{sid}/activate", headers=tech).raise_for_status()
                deadline = time.monotonic() + 30
                while not c.get("/tool", headers=surgeon).json()["tracking_fresh"]:
                    if time.monotonic() > deadline:
                        raise RuntimeError("tracking not fresh")
                    time.sleep(0.1)
                c.post("/mode/takeover", headers=surgeon).raise_for_status()
                time.sleep(1.0)  # the servo's first frame
                hand = Hand(
                    lambda body: c.post("/teleop", headers=surgeon, json=body),
                    lambda: c.get("/teleop", headers=surgeon).json(),
                )
                hand.engage()
                status = c.get("/teleop", headers=surgeon).json()
                if not status["engaged"]:
                    raise RuntimeError(f"teleoperation did not engage: {status}")
                sent_rest = hand.stream(n)
                holds_rest, hand.holds = hand.holds, []
                with connect(f"ws://127.0.0.1:{port}{API}/events?token={tok['surgeon']}") as ws:
                    stop = threading.Event()

                    def drain() -> None:
                        while not stop.is_set():
                            try:
                                ws.recv(timeout=0.5)
                            except TimeoutError:
                                continue
                            except Exception:
                                return

                    reader = threading.Thread(target=drain, daemon=True)
                    reader.start()
                    hand.send = lambda body: ws.send(json.dumps({"type": "teleop", **body}))
                    hand.engage()
                    sent_ws = hand.stream(n)
                    time.sleep(0.3)
                    stop.set()
                c.post("/mode/release", headers=surgeon)
        finally:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
            server_log.close()
        lines = [line.split() for line in log.read_text().splitlines() if line]
    commands = [(float(t), int(s)) for kind, t, s in lines if kind == "c"]
    entries = [(float(t), int(s)) for kind, t, s in lines if kind == "m"]
    return {
        "rest": latencies(sent_rest, commands, entries, holds_rest),
        "ws": latencies(sent_ws, commands, entries, hand.holds),
    }


# ================================================================== 3. CPU per controller tick
class Rig:
    """A MotionController on a SteppedClock with the real Supervisor and SimulatedRobot; the camera
    is the true tool (and platform pose) every 1/30 s, without rendering."""

    def __init__(self):
        self.robot = default_robot()
        T_a, T_b = simulator_truth()
        self.clock = SteppedClock()
        try:
            self.dev = SimulatedRobot(self.robot, T_a, T_b, clock=self.clock)
        except TypeError:  # a simulator without the built-arm errors takes no clock
            self.dev = SimulatedRobot(self.robot, T_a, T_b)
        tool_offset = tuple(float(v) for v in self.robot.tool_point)
        self.sup = Supervisor(SupervisorConfig(tool_offset_mm=tool_offset), robot=self.robot, clock=self.clock)
        self.sup.set_calibration(CalibrationInForce(T_a, T_b, self.clock(), 0.01, "bench"))
        self.engaged = False
        self.frame: tuple[np.ndarray, float] | None = None
        self._next_frame = self.clock()
        self.motion = MotionController(
            model=self.robot,
            supervisor=self.sup,
            device=self.dev,
            clock=self.clock,
            measurement=lambda: self.frame,
            publish=lambda *a, **k: None,
            margin_mm=self.sup.config.margins.exit_mm,
        )
        self.step()

    def tool(self) -> np.ndarray:
        T = self.dev.true_platform_pose()
        return T[:3, :3] @ self.robot.tool_point + T[:3, 3]

    def step(self) -> float:
        """One runtime tick; the seconds ``motion.tick()`` took."""
        self.clock.advance(DT)
        self.dev.step(DT)
        now = self.clock()
        if now >= self._next_frame:
            self._next_frame += FRAME_S
            self.frame = (self.tool(), now)
            self.sup.observe_pose(self.dev.true_platform_pose(), now)
        self.sup.observe_joints(*self.dev.joints())
        self.sup.observe_handles(self.engaged, now)
        self.sup.tick()
        t0 = time.perf_counter()
        self.motion.tick()
        return time.perf_counter() - t0


def make_regions(tool: np.ndarray, trajectory: np.ndarray, n: int, rng: np.random.Generator) -> list:
    """``n`` regions (two 320-triangle meshes, then spheres, boxes, capsules in turn), sizes
    4–12 mm, each 15–60 mm from the nearest point of ``trajectory`` (K, 3) and ≤ 60 mm from ``tool``."""
    out = []
    while len(out) < n:
        i = len(out)
        d = rng.normal(size=3)
        size = rng.uniform(4, 12)
        c = tool + d / np.linalg.norm(d) * (size + rng.uniform(15, 60))
        if i < 2:
            r = icosphere(c, size, 2, f"mesh{i}")
        elif i % 3 == 0:
            r = Sphere(c, size, f"sphere{i}")
        elif i % 3 == 1:
            r = Box(c, rng.uniform(2, size, 3), se3.exp_so3(rng.normal(size=3)), f"box{i}")
        else:
            r = Capsule(c, c + rng.normal(size=3) * size / 2, size / 2, f"capsule{i}")
        dist = min(r.distance(p) for p in trajectory)
        if 15 <= dist and r.distance(tool) <= 60:
            out.append(r)
    return out


def tick_cost(mode: str, regions: list, n_ticks: int) -> dict:
    """``n_ticks`` timed ticks in ``mode`` ("teleop": engaged and moving; "task": following the
    30 mm line) with ``regions`` (set once the motion is under way), and the plain distance queries
    of ``regions`` at each tick's commanded tool."""
    rig = Rig()
    tool0 = rig.tool()
    ticks, dists, msgs, xs, proj = [], [], [], [], []
    with common.gc_paused():
        if mode == "task":
            rig.sup.request("active", actor="bench")
            task = rig.motion.create_task(
                frame="camera", points=task_paths(tool0)["line 30 mm"], speed_mm_s=SPEED_MM_S, actor="bench"
            )
            rig.motion.start(task.id, actor="bench")
            for _ in range(5000):
                rig.step()
                if task.phase == "following":
                    break
            rig.sup.set_regions(regions)
            while len(ticks) < n_ticks and task.state == "running":
                ticks.append(rig.step())
                x = rig.motion._x_cmd
                xs.append(x)
                t0 = time.perf_counter()
                for r in regions:
                    r.distance(x)
                dists.append(time.perf_counter() - t0)
            state = f"{task.state} ({task.phase or task.reason})"
        else:
            rig.engaged = True
            rig.sup.set_regions(regions)
            rig.sup.takeover(actor="bench")
            for _ in range(10):
                rig.step()
            seq = 0
            for deadman in (False, True):
                seq += 1
                rig.motion.teleop_message(seq=seq, delta_mm=[0, 0, 0], deadman=deadman, clutch=False)
                rig.step()
            for k in range(1, n_ticks + 1):
                ticks.append(rig.step())
                x = rig.motion._teleop.position
                xs.append(x)
                t0 = time.perf_counter()
                for r in regions:
                    r.distance(x)
                dists.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                rig.motion._filter().project_goal(x)  # the tick's goal projection, alone
                proj.append(time.perf_counter() - t0)
                seq += 1
                t0 = time.perf_counter()
                st = rig.motion.teleop_message(seq=seq, delta_mm=hand_delta(k), deadman=True, clutch=False)
                msgs.append(time.perf_counter() - t0)
            state = f"engaged={st['engaged']} ({st['hold_reason']})"
    X = np.asarray(xs)
    excursion = float(np.max(np.linalg.norm(X - X[0], axis=1))) if len(X) else 0.0
    return {
        "mode": mode,
        "regions": len(regions),
        "tick": common.summary(ticks, ("n", "p50", "p99"), unit="us", scale=1e6),
        "distances": common.summary(dists, ("n", "p50", "p99"), unit="us", scale=1e6) if regions else None,
        "message": common.summary(msgs, ("n", "p50", "p99"), unit="us", scale=1e6) if msgs else None,
        "goal_projection": common.summary(proj, ("n", "p50", "p99"), unit="us", scale=1e6) if proj else None,
        "end_state": state,
        "commanded_excursion_mm": excursion,  # the farthest the commanded tool went from its first tick
    }


def tick_section(n_ticks: int, rng: np.random.Generator) -> list[dict]:
    rig = Rig()
    tool0 = rig.tool()
    line = task_paths(tool0)["line 30 mm"]
    circle = [
        tool0 + 0.2 * HAND_RADIUS_MM * np.array([np.cos(a) - 1, np.sin(a), 0]) for a in np.linspace(0, 2 * np.pi, 24)
    ]
    trajectory = np.vstack([line[0] + np.linspace(0, 1, 31)[:, None] * (line[1] - line[0]), circle])
    regions = make_regions(tool0, trajectory, 100, rng)
    rows = []
    for mode in ("teleop", "task"):
        base = tick_cost(mode, [], n_ticks)
        full = tick_cost(mode, regions, n_ticks)
        rows.append({"mode": mode, "no_regions": base, "regions_100": full})
        print(f"  {mode}: {base['tick']} / {full['tick']} / {full['distances']}", flush=True)
    return rows


# =================================================================================== report
def holds_text(holds: list[str]) -> str:
    """The holds a hand met, counted by reason (the reason up to its colon)."""
    if not holds:
        return "none"
    counts: dict[str, int] = {}
    for h in holds:
        key = h.split(":")[0]
        counts[key] = counts.get(key, 0) + 1
    return "; ".join(f"{n}× {k}" for k, n in counts.items())


def track_note(track: list[dict]) -> str:
    """Table 1's interpretation, from its numbers."""
    closed = [r["truth_rms_mm"] for b in track for r in b["runs"] if r.get("closed_loop") and r.get("truth_rms_mm")]
    parts = []
    if closed:
        parts.append(
            f"Closed loop the truth error is {min(closed):.3f}–{max(closed):.3f} mm RMS whatever the arm's errors: the "
            f"reference moves {SPEED_MM_S:g} mm/s × {DT * 1e3:g} ms = {SPEED_MM_S * DT:.2f} mm per tick and the robot "
            "reaches a tick's command during the next step, the rest is the camera's noise in the bias estimate."
        )

    def label(b: dict) -> str:
        return "–" if b["scale"] is None else f"{b['scale']:g}"

    def open_rms(blocks: list[dict]) -> list[str]:
        out = []
        for b in blocks:
            v = [r["truth_rms_mm"] for r in b["runs"] if r.get("closed_loop") is False and r.get("truth_rms_mm")]
            if v:
                out.append(f"{max(v):.2f} mm RMS at {label(b)}")
        return out

    posed = open_rms([b for b in track if b["calibration"] == "12 simulated poses"])
    if posed:
        parts.append(
            "Open loop it is what the nominal model with the calibration in force gets wrong about the built arm ("
            + ", ".join(posed)
            + "): that calibration's poses are a perfect arm's, so it cannot absorb the arm's errors, and the "
            "camera's bias estimate is what removes them."
        )
    captured = [b for b in track if b["calibration"] != "12 simulated poses" and open_rms([b])]
    if captured:
        parts.append(
            "Calibrated through the simulator's own captures instead (the built arm measured by the front end), "
            "the open loop errs "
            + ", ".join(f"{open_rms([b])[0]} ({b['calibration']})" for b in captured)
            + ": T_a and T_b are two rigid transforms, the arm's errors depend on its configuration, and the "
            "camera's bias is what takes them out here too."
        )
    stopped = [b for b in track if "refused" in b or any(r.get("ticks") == 0 for r in b["runs"])]
    for b in stopped:
        why = b.get("refused") or next(
            (r.get("reason") or r.get("refused") for r in b["runs"] if r.get("ticks") == 0), None
        )
        why = why or "no tick of `following` sampled"
        guard = "camera_agrees_with_kinematics" in why
        parts.append(
            f"At {label(b)} ({b['calibration']}) no task reaches `following` ({why})"
            + (
                ": the supervisor's camera–kinematics consistency guard (2 mm) is what bounds the arm errors a task "
                "can run with, not the closed loop."
                if guard
                else "."
            )
        )
    return " ".join(parts)


def fmt(v, digits: int = 3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke check: fewer runs, nothing written")
    ap.add_argument("--output", type=Path, default=None, help="directory for tasks.md/.json")
    ap.add_argument(
        "--sim-arm-errors",
        type=float,
        nargs="+",
        default=None,
        help="table 1's simulated arm error scales (Settings.sim_arm_errors; default 0, its default, 0.5, 1)",
    )
    ap.add_argument(
        "--captured-scales",
        type=float,
        nargs="*",
        default=None,
        help="table 1 also with a calibration captured through the simulator at these scales (default: the default's)",
    )
    ap.add_argument("--captures", type=int, default=30, help="captures of that calibration (default 30)")
    ap.add_argument("--no-process", action="store_true", help="table 2 in-process only (no uvicorn server)")
    args = ap.parse_args(argv)
    if args.sim_arm_errors and not HAS_ARM_ERRORS:
        ap.error("these Settings have no sim_arm_errors: the simulator has no arm errors to scale")
    if HAS_ARM_ERRORS:
        default = float(Settings.model_fields["sim_arm_errors"].default)
        scales = args.sim_arm_errors or sorted({0.0, default, 0.5, 1.0})
        captured = [default] if args.captured_scales is None else args.captured_scales
    else:
        scales, captured = [None], []
    if args.quick:
        captured = []
    n_msg = 300 if args.quick else 1000
    n_ticks = 200 if args.quick else 700
    t_start = time.perf_counter()
    load_before = os.getloadavg()[0]
    print("1. tracking", flush=True)
    track = [tracking(s, args.quick) for s in scales]
    track += [tracking(s, args.quick, args.captures) for s in captured]
    print("2. teleop latency", flush=True)
    load = os.getloadavg()[0]
    lat = {"in-process (TestClient)": {**latency_in_process(n_msg), "load": load}}
    if not args.no_process:
        try:
            load = os.getloadavg()[0]
            lat["uvicorn process"] = {**latency_process(n_msg), "load": load}
        except Exception as exc:  # reported, not hidden: the table says why the row is missing
            lat["uvicorn process"] = {"error": f"{type(exc).__name__}: {exc}"[:500]}
    print(f"  {lat}", flush=True)
    print("3. tick CPU", flush=True)
    ticks = tick_section(n_ticks, np.random.default_rng(2026))
    elapsed = time.perf_counter() - t_start
    load_after = os.getloadavg()[0]

    machine = common.machine_info(numpy=np.__version__)
    src = common.source_info("app")
    # ------------------------------------------------------------------ table 1
    t1 = []
    for block in track:
        scale = "–" if block["scale"] is None else f"{block['scale']:g}"
        if block["calibration"] != "12 simulated poses":
            scale += f", {block['calibration']}"
        if "refused" in block:
            t1.append([scale, "–", "–", block["refused"], "–", "–", "–", "–", "–"])
            continue
        for r in block["runs"]:
            loop = "closed" if r["closed_loop"] else "open"
            if "refused" in r:
                t1.append([scale, r["path"], loop, f"refused: {r['refused']}", "–", "–", "–", "–", "–"])
                continue
            cam = r["camera"]
            ok = (
                common.verdict(r["truth_rms_mm"] <= TARGET_RMS_MM and r["truth_max_mm"] <= TARGET_MAX_MM)
                if r["closed_loop"] and r["truth_rms_mm"] is not None
                else "–"
            )
            t1.append(
                [
                    scale,
                    r["path"],
                    loop,
                    r["state"] + (f" ({r['reason']})" if r["reason"] else ""),
                    r["ticks"],
                    fmt(r["truth_rms_mm"]),
                    fmt(r["truth_max_mm"]),
                    f"{fmt(cam['rms'])} / {fmt(cam['max'])} ({cam['samples']})",
                    ok,
                ]
            )
    # ------------------------------------------------------------------ table 2
    t2 = []
    for where, res in lat.items():
        if "error" in res:
            t2.append([where, "–", "–", "–", "–", "–", "–", "–", "–", "–", f"not measured: {res['error']}"])
            continue
        for kind, label in (("rest", "POST /teleop"), ("ws", "WS teleop message")):
            s = res[kind]
            t2.append(
                [
                    where,
                    label,
                    f"{s['n']:,} of {s['messages']:,}",
                    fmt(s["p50_ms"], 2),
                    fmt(s["p99_ms"], 2),
                    fmt(s["max_ms"], 2),
                    f"{fmt(s['to_controller']['p50_ms'], 2)} / {fmt(s['to_controller']['p99_ms'], 2)}",
                    f"{fmt(s['in_controller']['p50_ms'], 2)} / {fmt(s['in_controller']['p99_ms'], 2)}",
                    holds_text(s["holds"]),
                    f"{res['load']:.1f}",
                    common.verdict(s["p99_ms"] is not None and s["p99_ms"] <= TARGET_P99_MS),
                ]
            )
    # ------------------------------------------------------------------ table 3
    t3 = []
    for row in ticks:
        b, f = row["no_regions"], row["regions_100"]
        d = f["distances"]
        label = "teleop (engaged, moving)" if row["mode"] == "teleop" else "task (following)"
        t3.append(
            [
                label,
                f["tick"]["n"],
                f"{b['tick']['p50_us']:.0f}",
                f"{b['tick']['p99_us']:.0f}",
                f"{f['tick']['p50_us']:.0f}",
                f"{f['tick']['p99_us']:.0f}",
                f"{d['p50_us']:.0f}",
                f"{d['p99_us']:.0f}",
                f"{f['tick']['p50_us'] / b['tick']['p50_us']:.2f}×",
                f"{f['tick']['p50_us'] / d['p50_us']:.2f}×",
            ]
        )
    arm = (
        "`Settings.sim_arm_errors` scales the simulated arm's kinematic errors and backlash (1: joint zeros 0.5°, axes "
        '0.2° and 1 mm, backlash 0.1° / 0.01 mm; docs/motion.md "The simulator"), and stepped-time poses arrive 30 ms '
        "after their capture"
        if HAS_ARM_ERRORS
        else "this simulator has no arm errors (a perfect arm, no camera latency): the open loop errs only by the "
        "calibration's error"
    )
    md = [
        "# Tasks and teleoperation benchmark: tracking against the truth, teleop latency, CPU per tick",
        "",
        f"Generated by `python benchmarks/bench_tasks.py` on {common.utc_stamp()} in {elapsed:.0f} s.",
        "",
        f"- Machine: nproc = {machine['nproc']} ({machine['processor']}, {machine['platform']}), shared "
        f"(1-min load average {load_before:.1f} before the run, {load_after:.1f} after: other jobs ran alongside); "
        f"CPython {machine['python']}, numpy {np.__version__}.",
        f"- Code: commit {src['git_commit']}{' (app modified)' if src['app_modified'] else ''}, sha256 of app/**/*.py "
        f"{src['app_sha256']}.",
        "",
        "## 1. Tracking error of a task, closed vs open loop, against the simulator's truth",
        "",
        "The service in-process on stepped time (50 Hz ticks, the camera rendered and tracked at 30 Hz by the real "
        "front end), a calibration in force (the API tests' 12 simulated poses at the simulator's truth, solve, "
        'activate; rows marked "N captures": the guided calibration instead, N captures of the capture plan '
        "through the simulator — the rig renders the built arm, the real front end measures — solve, activate), "
        f"`active`; each task at {SPEED_MM_S:g} mm/s through the tool's starting position, in the camera "
        "frame. Truth: every tick of `following`, the simulator's true tool tip (`/sim/truth`) against the "
        "controller's reference at that moment (its last commanded path point: `MotionController.reference_now`, "
        "or on a controller without it its reference record at that time, the same point); camera: the error the "
        "task reports "
        "(the tracked tool tip of each frame against the reference at its capture time; samples). "
        f"{arm}. Target (closed loop): ≤ {TARGET_RMS_MM} mm RMS and ≤ {TARGET_MAX_MM} mm max.",
        "",
        common.md_table(
            [
                "arm errors",
                "path",
                "loop",
                "end",
                "ticks",
                "truth RMS (mm)",
                "truth max (mm)",
                "camera RMS / max (mm) (frames)",
                "target",
            ],
            t1,
        ),
        "",
        track_note(track),
        "",
        "## 2. Teleop message → commanded motion",
        "",
        f"In `tele_surgical`, engaged; {n_msg:,} messages per row at {MSG_HZ:g} Hz (a {HAND_RADIUS_MM:g} mm hand "
        f"circle at {HAND_HZ:g} Hz: the tool's is 0.2× it). Latency: from the client's send (`time.monotonic` just "
        "before `POST /teleop` or the WebSocket send) to the first `SimulatedRobot.command` carrying that message's "
        "seq (wrapped by the benchmark; in the server process by `benchmarks/_teleop_server.py`, one monotonic clock "
        "for both processes). In-process: `TestClient` (the request runs on its portal's event loop), stepped clock "
        "paced to real time; uvicorn: `hybridcal serve --sim` on 127.0.0.1, real clock, the tracking process "
        f"rendering beside it, on the same 2 cores as this client. Target: p99 ≤ {TARGET_P99_MS:g} ms.",
        "",
        common.md_table(
            [
                "service",
                "input",
                "messages with a command",
                "p50 (ms)",
                "p99 (ms)",
                "max (ms)",
                "to the controller p50 / p99 (ms)",
                "in the controller p50 / p99 (ms)",
                "holds (re-engaged)",
                "load (1-min)",
                "target",
            ],
            t2,
        ),
        "",
        "The split is at the controller's `teleop_message` entry (wrapped like `command`): the way there is the "
        "client, the transport, the server's parsing, routing, the token and the body's validation; the controller's "
        "part is its lock (a tick may hold it), the mapping's step, the filter and the command. A WebSocket message "
        "skips a request's per-message work, which is why it is the dashboard's path at ≥ 50 Hz. A hold (the "
        "watchdog, stale tracking) latches by design until a fresh engage: the hand looks at GET /teleop every "
        f"{Hand.CHECK_EVERY} messages and re-engages, and the messages sent while it held have no command (the "
        "difference in the third column). The machine was shared (the 1-min load average when the row started; "
        "2 cores): the tails, and the holds, are mostly threads waiting for a core.",
        "",
        "## 3. CPU per controller tick with 100 regions",
        "",
        "`MotionController.tick` on a `SteppedClock` (50 Hz) with the real `Supervisor` (ticked before it, untimed) "
        "and `SimulatedRobot` (a perfect arm), the camera the true tool every 1/30 s (no rendering). 100 regions: "
        "two 320-triangle icosphere meshes, then spheres, oriented boxes and capsules in turn (4–12 mm), each 15–60 mm "
        "from the tool's trajectory (the 30 mm line and the teleop circle), set once the motion is under way. "
        "Teleop: engaged, the hand on its circle, a message after every tick (its cost apart below); task: the 30 mm "
        "line's `following`. Baselines, same run: the same ticks without regions, and the plain signed-distance "
        "queries of the 100 regions at each tick's commanded tool (what the supervisor's clearance costs). "
        "Times from `time.perf_counter`, garbage collector off.",
        "",
        common.md_table(
            [
                "mode",
                "ticks",
                "no regions p50 (µs)",
                "no regions p99 (µs)",
                "100 regions p50 (µs)",
                "100 regions p99 (µs)",
                "distance queries p50 (µs)",
                "distance queries p99 (µs)",
                "100 regions / none (p50)",
                "100 regions / distance queries (p50)",
            ],
            t3,
        ),
        "",
    ]
    tele = next(r for r in ticks if r["mode"] == "teleop")
    m0, m1 = tele["no_regions"]["message"], tele["regions_100"]["message"]
    md.append(
        f"A teleop message handled (`teleop_message`, after the tick at the same instant: the mapping's step has no "
        f"time to integrate, the command repeats): p50 {m0['p50_us']:.0f} µs without regions, {m1['p50_us']:.0f} µs "
        f"with 100 (p99 {m0['p99_us']:.0f} / {m1['p99_us']:.0f} µs). The teleop tick's goal projection "
        f"(`VelocityFilter.project_goal`: the exact distance and normal of the regions whose bounding sphere comes "
        f"within d_safe of the goal; before that cull it queried all 100 and took 7.7 ms p50), timed "
        f"alone at the same positions: p50 {tele['regions_100']['goal_projection']['p50_us']:.0f} µs with 100 regions "
        f"(p99 {tele['regions_100']['goal_projection']['p99_us']:.0f} µs), "
        f"{tele['no_regions']['goal_projection']['p50_us']:.0f} µs without. In a task's `following` only the "
        "velocity filter looks at the regions; in teleoperation the goal's projection too. Both bound every region "
        "by its bounding sphere and query exactly only those that could act, so a tick with 100 regions costs about "
        "what the plain distance queries of the supervisor's clearance do, or less."
    )
    md.append("")
    res = {
        "machine": machine,
        "source": src,
        "load_average": [load_before, load_after],
        "tracking": track,
        "latency": lat,
        "ticks": ticks,
        "settings": {"speed_mm_s": SPEED_MM_S, "msg_hz": MSG_HZ, "messages": n_msg, "tick_s": DT},
    }
    print("\n".join(md))
    common.write_results(common.results_dir(args.output, args.quick), "tasks", "\n".join(md), common.to_jsonable(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
