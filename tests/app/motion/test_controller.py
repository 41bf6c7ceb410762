"""The motion controller with its real parts, stepped by hand (no service, no renderer).

:class:`Bench` wires what the runtime wires (``app/runtime.py``): a :class:`SteppedClock`, the
real :class:`Supervisor` with a calibration in force, the real :class:`SimulatedRobot` and the
:class:`MotionController`, and steps them in the runtime's ``_step`` order: the clock, the
robot's motion, the camera, the encoders and the handles into the supervisor, its tick, then the
controller's tick.

The camera is a model, not the renderer: every 1/30 s of stepped time it captures the TRUE tool
tip (``robot.true_platform_pose()`` and ``model.tool_point``) plus seeded Gaussian noise (σ 0.05
mm per axis, on the platform's translation, so the supervisor's pose and the controller's tool
agree), and delivers it ~30 ms later (on the first tick at or after capture + 30 ms), stamped
with its capture time, as the tracking does. What the renderer and the tracker add (their own
error, dropped frames) is theirs to test; here the controller's logic is judged against the truth.

The truth is judged against the controller's reference (``MotionController.reference_now``)
tick by tick: after the robot's step, the tool is where the previous tick's command put it, so it
is compared with the reference as that command left it (read before the controller's tick).
"""

from __future__ import annotations

import functools
import os
from collections import deque

import numpy as np
import pytest
from hypothesis import Phase, example, given, settings
from hypothesis import strategies as st

from app.errors import Conflict, ModeRefused
from app.hardware import HandReading, SimulatedRobot, simulator_truth
from app.motion.controller import PLACE_SPEED_MM_S, TELEOP_MIN_SPEED_MM_S, MotionController
from app.stepped import SteppedClock
from app.supervisor import Box, CalibrationInForce, Event, Mode, PoseAgeBudget, Sphere, Supervisor, SupervisorConfig
from calib_core.formats import default_robot

DT = 0.02  # the runtime's tick (50 Hz)
FRAME_S = 1.0 / 30.0  # the camera's period
LATENCY_S = 0.03  # capture → delivery
NOISE_MM = 0.05  # σ per axis of the camera's tool measurement
MARGIN_MM = 10.0  # the supervisor's exit margin: the controller's d_safe (as the runtime passes it)

# Property examples: few in the suite (each is a few hundred stepped ticks), many under ``make explore``.
EXAMPLES = 40 if os.environ.get("HYBRIDCAL_HYPOTHESIS_PROFILE") == "explore" else 6


@functools.cache
def _model():
    return default_robot()


class Bench:
    """The runtime's motion loop on stepped time, with a camera model (see the module docstring).

    ``calibration``: the ``(T_a, T_b)`` put in force (default: the simulator's truth). Per tick
    it keeps ``truth`` (the true tool after the robot's step, camera frame, mm), ``reference``
    (the controller's reference as the previous command left it, or None) and ``joints``."""

    def __init__(self, *, seed: int = 0, calibration: tuple[np.ndarray, np.ndarray] | None = None):
        self.model = model = _model()
        T_a, T_b = simulator_truth()
        self.clock = SteppedClock(1000.0)
        self.robot = SimulatedRobot(model, T_a, T_b)
        budget = PoseAgeBudget(FRAME_S, LATENCY_S, DT)
        self.sup = Supervisor(
            SupervisorConfig(max_pose_age_s=budget.limit_s, tool_offset_mm=tuple(float(v) for v in model.tool_point)),
            robot=model,
            clock=self.clock,
        )
        self.sup.add_listener(lambda change: None if change.motion_permitted else self.robot.stop())  # the runtime's
        self.events: list[tuple[str, dict]] = []
        self.ctl = MotionController(
            model=model,
            supervisor=self.sup,
            device=self.robot,
            clock=self.clock,
            measurement=lambda: self._measured,
            publish=lambda kind, **body: self.events.append((kind, body)),
            margin_mm=self.sup.config.margins.exit_mm,
        )
        cal_T_a, cal_T_b = calibration or (T_a, T_b)
        self.sup.set_calibration(CalibrationInForce(cal_T_a, cal_T_b, self.clock(), 0.1, "cal"), actor="test")
        self.rng = np.random.default_rng(seed)
        self.handles_engaged = False
        self._measured: tuple[np.ndarray, float] | None = None
        self._in_flight: deque = deque()  # (delivery time, capture time, noisy platform pose)
        self._next_frame = self.clock()
        self.truth: list[np.ndarray] = []
        self.reference: list[np.ndarray | None] = []
        self.phases: list[str | None] = []  # the running task's phase as the previous command left it
        self.joints: list[np.ndarray] = []
        self.times: list[float] = []
        self.run(0.5)  # a few frames in: tracking fresh

    # ------------------------------------------------------------------ the loop
    def tool(self) -> np.ndarray:
        """The true tool tip (3,) now, camera frame, mm."""
        T = self.robot.true_platform_pose()
        return T[:3, :3] @ self.model.tool_point + T[:3, 3]

    def step(self) -> None:
        now = self.clock.advance(DT)
        self.robot.step(DT)
        if now >= self._next_frame - 1e-9:  # a capture: the truth now, with the camera's noise
            self._next_frame += FRAME_S
            T = self.robot.true_platform_pose().copy()
            T[:3, 3] += self.rng.normal(0.0, NOISE_MM, 3)
            self._in_flight.append((now + LATENCY_S, now, T))
        while self._in_flight and self._in_flight[0][0] <= now + 1e-9:
            _, captured, T = self._in_flight.popleft()
            self.sup.observe_pose(T, captured)
            self._measured = (T[:3, :3] @ self.model.tool_point + T[:3, 3], captured)
        q, p = self.robot.joints()
        self.sup.observe_joints(q, p)
        self.sup.observe_handles(self.handles_engaged, now)
        self.truth.append(self.tool())
        self.reference.append(self.ctl.reference_now)
        task = self.ctl.current_task()
        self.phases.append(None if task is None else task.phase)
        self.joints.append(np.concatenate([q, p]))
        self.times.append(now)
        self.sup.tick()
        self.ctl.tick()

    def run(self, seconds: float, until=None) -> int:
        """Step ``seconds`` of stepped time, or until ``until()`` is truthy; the ticks stepped."""
        n = round(seconds / DT)
        for k in range(n):
            self.step()
            if until is not None and until():
                return k + 1
        return n

    # ------------------------------------------------------------------ modes
    def to_active(self) -> None:
        out = self.sup.request("active", actor="surgeon:test")
        assert out.accepted, out.reason

    def takeover(self) -> None:
        """The runtime's ``take_over``: the handles engage, then the event."""
        self.handles_engaged = True
        self.sup.observe_handles(True)
        assert self.sup.takeover(actor="surgeon:test").accepted

    def teleop(self, seq: int, delta=(0.0, 0.0, 0.0), *, deadman: bool = True, clutch: bool = False) -> dict:
        return self.ctl.teleop_message(seq=seq, delta_mm=list(delta), deadman=deadman, clutch=clutch)

    def audit(self, event: str) -> list[dict]:
        return [e for e in self.sup.audit.entries() if e["event"] == event]


def _line_task(bench: Bench, offsets, speed: float = 5.0, **kw):
    """A camera-frame task through ``tool + offset`` for each offset (mm)."""
    tip = bench.tool()
    points = [(tip + np.asarray(o, float)).tolist() for o in offsets]
    return bench.ctl.create_task(frame="camera", points=points, speed_mm_s=speed, actor="surgeon:test", **kw)


def _following_errors(bench: Bench, since: int) -> np.ndarray:
    """|true tool − reference| (mm) over the ticks since ``since`` that had a reference."""
    pairs = [(t, r) for t, r in zip(bench.truth[since:], bench.reference[since:], strict=True) if r is not None]
    assert pairs, "the task never followed its path"
    return np.array([np.linalg.norm(t - r) for t, r in pairs])


PATH = [(0.0, 3.0, 0.0), (15.0, 3.0, 0.0), (15.0, 3.0, 10.0)]  # two legs near the tool: 25 mm


# ============================================================================ tasks
def test_a_task_runs_to_done_with_the_true_tool_on_its_path():
    bench = Bench(seed=1)
    bench.to_active()
    task = _line_task(bench, PATH)
    since = len(bench.truth)
    bench.ctl.start(task.id, actor="surgeon:test")
    bench.run(30.0, until=lambda: task.state != "running")
    assert task.state == "done" and task.progress == 1.0, (task.state, task.reason)
    errors = _following_errors(bench, since)
    rms = float(np.sqrt(np.mean(errors**2)))
    assert rms <= 0.3 and errors.max() <= 0.8, (rms, errors.max())
    # The reference covered the whole path, and the tool ended on its last point.
    refs = np.array([r for r in bench.reference[since:] if r is not None])
    assert np.linalg.norm(refs[-1] - task.path_camera[-1]) < 1e-6
    assert np.linalg.norm(bench.tool() - task.path_camera[-1]) < 0.3
    # The controller's own record (the camera's view) agrees in size with the truth.
    summary = task.record.summary()
    assert summary["samples"] > 0 and summary["rms"] <= 0.3
    assert [e["actor"] for e in bench.audit("task_started")] == ["surgeon:test"]
    assert [e["actor"] for e in bench.audit("task_done")] == ["supervisor"]
    bench.step()  # the done tick's last command executed: the robot stands
    assert not bench.robot.moving


def _offset_calibration() -> tuple[np.ndarray, np.ndarray]:
    """The truth with T_b's translation off by 1.4 mm: the model misplaces the tool by that much."""
    T_a, T_b = simulator_truth()
    T_b = T_b.copy()
    T_b[:3, 3] += [1.0, -0.8, 0.6]
    return T_a, T_b


@pytest.mark.parametrize("closed_loop", [True, False], ids=["closed", "open"])
def test_the_closed_loop_takes_out_a_calibration_error_the_open_loop_keeps(closed_loop):
    """With a calibration 1.4 mm off, closed loop on the camera the true tool still tracks within
    0.3 mm RMS; open loop it is off by about the calibration's error (what the loop is for)."""
    bench = Bench(seed=2, calibration=_offset_calibration())
    bench.to_active()
    task = _line_task(bench, PATH[:2], closed_loop=closed_loop)
    since = len(bench.truth)
    bench.ctl.start(task.id, actor="surgeon:test")
    bench.run(30.0, until=lambda: task.state != "running")
    assert task.state == "done", task.reason
    rms = float(np.sqrt(np.mean(_following_errors(bench, since) ** 2)))
    if closed_loop:
        assert rms <= 0.3, rms
    else:
        assert rms >= 1.0, rms


def test_a_long_path_runs_in_segments_and_no_placement_outruns_the_arm():
    """120 mm at 20 mm/s: two placements of the serial arm. The second swings the wrist where
    the tool moves little per radian, so the arm's joint speed (1.2 rad/s) binds: the placement
    waits for it rather than run ahead of it (an arm catching up at full joint speed took the tool
    to 36 mm/s, and with the camera's latency the supervisor's consistency guard left active).
    The true tool never exceeds the placement's and the task's 20 mm/s, and active holds."""
    bench = Bench(seed=12)
    bench.to_active()
    task = _line_task(bench, [(0.0, 0.0, 0.0), (120.0, 0.0, 0.0)], speed=20.0)
    assert len(task.plan.segments) == 2
    since = len(bench.truth)
    bench.ctl.start(task.id, actor="surgeon:test")
    bench.run(60.0, until=lambda: task.state != "running")
    assert task.state == "done" and task.segment == 1, task.reason
    # The true tool's speed over each tick, by the phase of the command it executed: placing
    # bounded by 20 mm/s (2 % for the joint path's curvature between its samples), the whole task
    # by 20 mm/s and the closed loop's bias corrections (0.2 × the camera's noise per frame, ≤ 0.06
    # mm in a tick: 3 mm/s).
    speeds = np.linalg.norm(np.diff(np.array(bench.truth[since:]), axis=0), axis=1) / DT
    placing = [v for v, ph in zip(speeds, bench.phases[since + 1 :], strict=True) if ph == "placing"]
    assert placing and max(placing) <= PLACE_SPEED_MM_S * 1.02, max(placing)
    assert speeds.max() <= 20.0 + 3.0, speeds.max()
    assert not [e for e in bench.sup.audit.entries() if e["from"] != e["to"] and e["clock"] > bench.times[since]]
    errors = _following_errors(bench, since)
    assert np.sqrt(np.mean(errors**2)) <= 0.3 and errors.max() <= 0.8


def _start_and_follow(bench: Bench, offsets=PATH, speed: float = 5.0):
    """A task started and run until it follows its path (the robot moving along it)."""
    bench.to_active()
    task = _line_task(bench, offsets, speed=speed)
    bench.ctl.start(task.id, actor="surgeon:test")
    bench.run(20.0, until=lambda: task.phase == "following" and task.s_mm > 3.0)
    assert task.state == "running" and task.phase == "following", (task.state, task.phase, task.reason)
    return task


def _stands(bench: Bench, seconds: float = 0.5) -> None:
    """The robot does not move: no target, and the joints do not change over ``seconds``."""
    assert not bench.robot.moving
    k = len(bench.joints)
    bench.run(seconds)
    np.testing.assert_array_equal(np.ptp(np.array(bench.joints[k - 1 :]), axis=0), 0.0)


def test_takeover_mid_task_pauses_it_within_one_tick_and_the_robot_stops():
    bench = Bench(seed=3)
    task = _start_and_follow(bench)
    bench.takeover()
    assert not bench.robot.moving  # stopped inside the supervisor's event
    bench.step()
    assert bench.sup.mode is Mode.TELE_SURGICAL
    assert task.state == "paused" and "took over" in task.reason, task.reason
    assert bench.ctl.current_task() is task and bench.ctl.reference_now is None
    _stands(bench)
    assert [e["actor"] for e in bench.audit("task_started")] == ["surgeon:test"]
    paused = bench.audit("task_paused")
    assert len(paused) == 1 and paused[0]["actor"] == "supervisor" and "took over" in paused[0]["reason"]
    assert paused[0]["to"] == "tele_surgical"
    # Resuming needs active: refused in tele-surgical.
    with pytest.raises(ModeRefused, match="only in active"):
        bench.ctl.start(task.id, actor="surgeon:test")


def test_after_a_takeover_the_task_resumes_where_it_paused_and_ends_on_its_path():
    """The surgeon takes over mid-task, moves the tool ~2 mm off the path, lets go; back in
    active the task resumes (placed again, approaching the point it paused at) and finishes with
    the true tool on its path."""
    bench = Bench(seed=11)
    task = _start_and_follow(bench)
    s_paused = task.s_mm
    bench.takeover()
    bench.step()
    hand = Hand(bench)
    hand.send()
    hand.move((1.0, 0.0, 0.0), 10)
    hand.hold(0.5)
    assert np.linalg.norm(bench.tool() - task.point_at(s_paused)) > 1.5  # off the path
    assert bench.sup.handle(Event.HANDLES_RELEASED, actor="surgeon:test").mode is Mode.STANDBY
    bench.handles_engaged = False
    bench.run(0.2)
    bench.to_active()
    since = len(bench.truth)
    bench.ctl.start(task.id, actor="surgeon:test")
    bench.run(30.0, until=lambda: task.state != "running")
    assert task.state == "done" and task.s_mm >= s_paused, task.reason
    errors = _following_errors(bench, since)
    assert np.sqrt(np.mean(errors**2)) <= 0.3 and errors.max() <= 0.8
    assert np.linalg.norm(bench.tool() - task.path_camera[-1]) < 0.3
    assert [e["actor"] for e in bench.audit("task_resumed")] == ["surgeon:test"]


def test_estop_mid_task_aborts_it_and_the_robot_stops():
    bench = Bench(seed=4)
    task = _start_and_follow(bench)
    assert bench.sup.estop(actor="operator:test", reason="test").accepted
    assert not bench.robot.moving
    bench.step()
    assert bench.sup.mode is Mode.FAULT
    assert task.state == "aborted" and "emergency stop" in task.reason, task.reason
    assert bench.ctl.current_task() is None
    _stands(bench)
    aborted = bench.audit("task_aborted")
    assert len(aborted) == 1 and aborted[0]["actor"] == "supervisor" and aborted[0]["to"] == "fault"
    assert [e["event"] for e in bench.sup.audit.entries()].index("estop") < bench.sup.audit.entries().index(aborted[0])


def test_a_user_pause_and_abort_are_audited_with_their_actor():
    bench = Bench(seed=5)
    task = _start_and_follow(bench)
    bench.ctl.pause(task.id, actor="surgeon:other")
    assert task.state == "paused" and not bench.robot.moving
    _stands(bench, 0.3)
    bench.ctl.start(task.id, actor="surgeon:test")  # resumes: placed again, then on from where it was
    assert task.state == "running"
    bench.run(2.0)
    bench.ctl.abort(task.id, actor="surgeon:third")
    assert task.state == "aborted" and not bench.robot.moving
    assert [e["actor"] for e in bench.audit("task_paused")] == ["surgeon:other"]
    assert [e["actor"] for e in bench.audit("task_resumed")] == ["surgeon:test"]
    assert [e["actor"] for e in bench.audit("task_aborted")] == ["surgeon:third"]


def test_a_region_added_ahead_of_a_task_stops_it_at_the_margin_and_active_holds():
    """A sphere put 15 mm before the path's end while the task runs: the task pauses at its
    margin naming it, the true tool never comes within the margin (less 0.5 mm of servo error),
    and the robot rests there in ``active`` (the camera's noise does not trip the supervisor's
    clearance guard: the task keeps its clearance beyond the margin)."""
    bench = Bench(seed=6)
    task = _start_and_follow(bench, offsets=[(0.0, 0.0, 0.0), (60.0, 0.0, 0.0)], speed=5.0)
    a, b = task.path_camera[0], task.path_camera[-1]
    nerve = Sphere(b - 15.0 * (b - a) / np.linalg.norm(b - a), 5.0, name="nerve")
    assert nerve.distance(bench.tool()) > 30.0  # well ahead
    bench.sup.set_regions([nerve])
    since = len(bench.truth)
    bench.run(30.0, until=lambda: task.state != "running")
    assert task.state == "paused" and "nerve" in task.reason and "margin" in task.reason, task.reason
    bench.run(2.0)  # resting at the margin, with the camera's noise on the tool
    closest = min(nerve.distance(t) for t in bench.truth[since:])
    assert closest >= MARGIN_MM - 0.5, closest
    assert closest <= bench.ctl.task_margin_mm + 1.0, closest  # it did go up to the margin
    assert bench.sup.mode is Mode.ACTIVE and not bench.sup.alarms, [a.name for a in bench.sup.alarms]
    assert not bench.robot.moving
    paused = bench.audit("task_paused")
    assert len(paused) == 1 and paused[0]["actor"] == "supervisor" and "nerve" in paused[0]["reason"]


# ============================================================================ teleoperation
def _teleop_bench(seed: int, regions=()) -> Bench:
    """The surgeon has the robot (takeover from standby), the teleop mapping started."""
    bench = Bench(seed=seed)
    if regions:
        bench.sup.set_regions(list(regions))
    bench.takeover()
    bench.run(0.2)
    status = bench.ctl.teleop_status()
    assert status["mode"] == "tele_surgical" and not status["engaged"], status
    return bench


class Hand:
    """The surgeon's hand: one message per tick (the ≥ 50 Hz the contract asks for), seq counted."""

    def __init__(self, bench: Bench):
        self.bench, self.seq = bench, 0

    def send(self, delta=(0.0, 0.0, 0.0), *, deadman: bool = True, clutch: bool = False) -> dict:
        self.seq += 1
        return self.bench.teleop(self.seq, delta, deadman=deadman, clutch=clutch)

    def move(self, delta, ticks: int, **kw) -> None:
        """``delta`` (mm of hand) per tick for ``ticks`` ticks."""
        for _ in range(ticks):
            self.send(delta, **kw)
            self.bench.step()

    def hold(self, seconds: float, **kw) -> None:
        """Keep the link alive without moving the hand: the tool settles on its goal."""
        self.move((0.0, 0.0, 0.0), round(seconds / DT), **kw)


def test_teleop_moves_the_true_tool_by_scale_times_the_hand_and_deadman_release_holds_at_once():
    bench = _teleop_bench(7)
    hand = Hand(bench)
    start = bench.tool()
    assert hand.send((5.0, 0.0, 0.0))["engaged"]  # the engaging message's delta is not applied
    hand.move((0.5, -0.25, 0.25), 20)  # 10, -5, 5 mm of hand
    hand.hold(0.6)
    moved = bench.tool() - start
    np.testing.assert_allclose(moved, 0.2 * np.array([10.0, -5.0, 5.0]), atol=0.2)
    # Moving again, then the deadman is let go: held at once, the robot stopped by that message.
    hand.move((1.0, 0.0, 0.0), 5)
    assert bench.robot.moving
    status = hand.send((1.0, 0.0, 0.0), deadman=False)
    assert not status["engaged"] and status["hold_reason"] == "deadman released"
    assert not bench.robot.moving
    k = len(bench.joints)
    hand.move((1.0, 0.0, 0.0), 10, deadman=False)  # the hand moves on: nothing follows
    np.testing.assert_array_equal(np.ptp(np.array(bench.joints[k - 1 :]), axis=0), 0.0)


def test_the_watchdog_holds_and_stays_latched_until_the_deadman_is_pressed_again():
    bench = _teleop_bench(8)
    hand = Hand(bench)
    hand.send()
    hand.move((1.0, 0.0, 0.0), 10)
    assert bench.ctl.teleop_status()["engaged"]
    bench.run(0.2)  # no message for 200 ms
    status = bench.ctl.teleop_status()
    assert not status["engaged"] and "no teleop message for 200 ms" in status["hold_reason"], status
    assert not bench.robot.moving
    k = len(bench.joints)
    hand.move((1.0, 0.0, 0.0), 15)  # messages resume, deadman still pressed: still held
    status = bench.ctl.teleop_status()
    assert not status["engaged"] and "release and press the deadman" in status["hold_reason"], status
    np.testing.assert_array_equal(np.ptp(np.array(bench.joints[k - 1 :]), axis=0), 0.0)
    # Deadman off, then on: a fresh engage, and the hand moves the tool again.
    hand.send(deadman=False)
    assert hand.send()["engaged"]
    before = bench.tool()
    hand.move((1.0, 0.0, 0.0), 10)
    hand.hold(0.6)
    assert np.linalg.norm(bench.tool() - before - [2.0, 0.0, 0.0]) < 0.2


class StreamingHand:
    """A hand controller at the adapter's boundary (``app.hardware.HandController``): absolute
    positions sampled on the bench's clock, as a haptic arm or an OpenIGTLink stream would give."""

    def __init__(self, bench: Bench):
        self.bench, self.seq, self.position, self.deadman, self.fail = bench, 0, np.zeros(3), False, None

    def read(self) -> HandReading | None:
        if self.fail is not None:
            raise OSError(self.fail)
        self.seq += 1
        return HandReading(self.seq, self.bench.clock(), self.position.copy(), self.deadman)


def test_a_hand_controller_drives_the_tool_and_a_failed_read_holds_until_a_fresh_engage():
    bench = _teleop_bench(12)
    device = StreamingHand(bench)
    bench.ctl.hand = device
    start = bench.tool()
    device.deadman = True
    for _ in range(50):  # 1 s: the hand 20 mm along y at 20 mm/s
        device.position = device.position + [0.0, 0.4, 0.0]
        bench.step()
    bench.run(0.5)
    np.testing.assert_allclose(bench.tool() - start, [0.0, 0.2 * 20.0, 0.0], atol=0.2)
    with pytest.raises(Conflict):  # one source drives one mapping
        bench.teleop(1, (1.0, 0.0, 0.0))
    device.fail = "the haptic arm's USB link dropped"
    bench.step()
    status = bench.ctl.teleop_status()
    assert not status["engaged"] and "USB link dropped" in status["hold_reason"], status
    device.fail = None
    held = bench.tool()
    for _ in range(25):  # readings again, the deadman still pressed: latched, nothing moves
        device.position = device.position + [0.4, 0.0, 0.0]
        bench.step()
    assert not bench.ctl.teleop_status()["engaged"]
    np.testing.assert_allclose(bench.tool(), held, atol=0.05)
    device.deadman = False
    bench.step()
    device.deadman = True
    for _ in range(25):  # a fresh engage: it moves again, from where it held (no jump)
        device.position = device.position + [0.4, 0.0, 0.0]
        bench.step()
    bench.run(0.5)
    assert bench.ctl.teleop_status()["engaged"]
    np.testing.assert_allclose(bench.tool() - held, [0.2 * 10.0, 0.0, 0.0], atol=0.2)


def test_clutch_reindexes_the_scale_changes_only_clutched_and_old_messages_are_ignored():
    bench = _teleop_bench(9)
    hand = Hand(bench)
    hand.send()
    with pytest.raises(Conflict):
        bench.ctl.set_teleop_scale(0.5)  # engaged: a change would jump the tool
    # Clutched: the hand moves, the tool does not; the scale may change.
    start = bench.tool()
    hand.move((2.0, 0.0, 0.0), 10, clutch=True)
    hand.hold(0.3, clutch=True)
    assert np.linalg.norm(bench.tool() - start) < 0.2
    assert bench.ctl.set_teleop_scale(0.5)["scale"] == 0.5
    hand.send()  # released: re-indexed where the hand is now, no jump
    hand.move((0.0, 0.0, 1.0), 8)
    hand.hold(0.6)
    np.testing.assert_allclose(bench.tool() - start, [0.0, 0.0, 4.0], atol=0.2)
    # A message out of sequence (older or repeated seq) neither moves the tool nor feeds the watchdog.
    here, seq = bench.tool(), hand.seq
    status = bench.teleop(seq - 3, (40.0, 40.0, 40.0))
    assert status["seq"] == seq
    status = bench.teleop(seq, (40.0, 40.0, 40.0))
    assert status["seq"] == seq
    bench.run(0.1)
    hand.hold(0.4)
    assert np.linalg.norm(bench.tool() - here) < 0.2
    # Stale messages only: the watchdog is not fed by them.
    for k in range(12):
        bench.teleop(seq - k, (1.0, 0.0, 0.0))
        bench.step()
    assert "no teleop message" in bench.ctl.teleop_status()["hold_reason"]


# ============================================================================ properties
SERVO_TOL_MM = 0.3
"""How far the true tool may be from the commanded one: the teleop servo's bias comes from the
camera (σ = 0.05 mm per axis), its first frame taken whole (|noise| > 0.3 mm = 6σ has probability
~1e-7 in 3D), later ones filtered (gain 0.2: ~0.02 mm per axis). With the simulator's truth in
force the model adds nothing; the filter keeps the *commanded* tool outside the margin exactly
(convex regions: the damper's discrete-time bound)."""


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _region_near(kind: str, tool: np.ndarray, direction: np.ndarray, clearance_mm: float, size_mm: float, seed: int):
    """A sphere or an (oriented) box along ``direction`` from the tool, ``clearance_mm`` beyond the
    margin from it (its centre placed by bisection on the exact signed distance)."""
    u = direction / np.linalg.norm(direction)
    rng = np.random.default_rng(seed)
    half = size_mm * rng.uniform(0.5, 1.5, 3)
    R = _rotation(rng)

    def make(s: float):
        c = tool + s * u
        return Sphere(c, size_mm, name="sphere") if kind == "sphere" else Box(c, half, R, name="box")

    want = MARGIN_MM + clearance_mm
    lo, hi = 0.0, want + 10.0 * size_mm
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if make(mid).distance(tool) < want else (lo, mid)
    region = make(hi)
    assert abs(region.distance(tool) - want) < 1e-6
    return region


# No shrinking: an example is ~0.25 s of stepping, and shrinking one failure took minutes; the
# failing example is reported as drawn (derandomised: it reproduces).
@settings(max_examples=EXAMPLES, deadline=None, phases=[Phase.explicit, Phase.generate])
@example("sphere", (1.0, 0.0, 0.0), 0.5, 5.0, 1.0, 1.0, 20.0, 0)  # head on, fast, at full scale: always run
@given(
    kind=st.sampled_from(["sphere", "box"]),
    direction=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.2),
    clearance_mm=st.floats(0.5, 8.0),
    size_mm=st.floats(2.0, 15.0),
    scale=st.sampled_from([0.2, 0.5, 1.0]),
    seeking=st.floats(0.0, 1.0),  # 0: a random walk, 1: straight at the region
    hand_mm=st.floats(0.5, 20.0),  # hand motion per message
    seed=st.integers(0, 2**16),
)
def test_teleop_streams_never_take_the_true_tool_into_a_margin_nor_past_the_speed_limit(
    kind, direction, clearance_mm, size_mm, scale, seeking, hand_mm, seed
):
    bench = Bench(seed=seed)
    region = _region_near(kind, bench.tool(), np.array(direction), clearance_mm, size_mm, seed)
    bench.sup.set_regions([region])
    bench.takeover()
    bench.run(0.1)
    hand = Hand(bench)
    hand.send(clutch=True)
    bench.ctl.set_teleop_scale(scale)
    rng = np.random.default_rng(seed)
    last = np.array(hand.send()["commanded_mm"])
    limits, speeds, since = [], [], len(bench.truth)
    for k in range(75):  # 1.5 s of messages, one a tick
        to_region = region.nearest_point(last) - last
        walk = rng.normal(size=3)
        d = seeking * to_region / max(np.linalg.norm(to_region), 1e-9) + (1 - seeking) * walk / np.linalg.norm(walk)
        d = hand_mm * d / max(np.linalg.norm(d), 1e-9)
        hand.send(d, deadman=rng.random() > 0.03)  # now and then the deadman slips: a re-engage
        bench.step()
        limit = bench.sup.last_guards["speed_limit_mm_s"]  # the limit this tick's command was judged on
        now = np.array(bench.ctl.teleop_status()["commanded_mm"])
        speeds.append(np.linalg.norm(now - last) / DT)
        limits.append(max(limit, TELEOP_MIN_SPEED_MM_S))
        last = now
    hand.hold(0.3)
    closest = min(region.distance(t) for t in bench.truth[since:])
    assert closest >= MARGIN_MM - SERVO_TOL_MM, (closest, region)
    excess = np.array(speeds) - np.array(limits)
    assert excess.max() <= 1e-6 * max(limits), (excess.max(), int(excess.argmax()))
    assert bench.sup.mode is Mode.TELE_SURGICAL


@pytest.mark.parametrize("speed", [2.0, 20.0])
def test_the_tracking_record_is_the_cameras_view_of_the_true_error_at_any_speed(speed):
    """The task's record (the camera's tool against the path point it should have been at when
    the frame was captured) is the true error plus the camera's noise (3D: √3 σ), whatever the
    speed: it judges each frame against the command the robot was executing then, not one a tick
    ahead (which would add speed × tick: 0.4 mm at 20 mm/s)."""
    bench = Bench(seed=10)
    bench.to_active()
    length = max(10.0, 2.0 * speed)  # ≥ 2 s of following at 20 mm/s, 5 s at 2 mm/s
    task = _line_task(bench, [(0.0, 3.0, 0.0), (length, 3.0, 0.0)], speed=speed)
    since = len(bench.truth)
    bench.ctl.start(task.id, actor="surgeon:test")
    bench.run(40.0, until=lambda: task.state != "running")
    assert task.state == "done", task.reason
    truth_rms = float(np.sqrt(np.mean(_following_errors(bench, since) ** 2)))
    expected = np.hypot(truth_rms, np.sqrt(3) * NOISE_MM)
    summary = task.record.summary()
    assert summary["samples"] >= 30 and summary["rms"] == pytest.approx(expected, abs=0.03), (summary, expected)
