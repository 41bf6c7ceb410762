"""The motion controller: tasks in ``active``, teleoperation in ``tele_surgical`` (contract §10).

Owned by the runtime (``Runtime.motion``) and ticked after the supervisor, every tick:

1. the encoders and the camera: joint readings into the tool servo's history; a new tracked
   frame updates the servo's bias (:mod:`app.motion.servo`) and, while a task follows its path,
   the tracking record (the measured tool against the path point of the frame's capture time);
2. a running task steps: ``placing`` (the serial arm along a straight joint path at a bounded
   tool speed), ``approaching`` (the triglide puts the tool on the segment's first point, closed
   loop), ``following`` (the reference moves along the path at the task's speed, capped by the
   supervisor's speed limit; the triglide follows it, closed loop). If the mode changed since the
   task started — a takeover, a guard lost, an e-stop — the task pauses (aborts on an e-stop);
3. in ``tele_surgical`` the teleoperation mapping (:class:`~app.motion.teleop.Teleop`) ticks; a
   message (``POST /teleop``, the WebSocket) is applied at once, not at the next tick.

Every commanded tool velocity, task or teleoperation, goes through the forbidden regions'
:class:`~app.motion.constraints.VelocityFilter` (the dampers, the triglide's stroke, the speed
limit) and every command through :meth:`Supervisor.command_motion` with the mode and its start,
so no command follows a transition. A task stops at a region's margin (paused, the region named)
with :data:`TASK_CLEARANCE_MM` to spare, so that ``active`` (left when the camera's tool comes
within the margin) holds while it rests there; the tool's power is gated off inside the margin.
Starts, pauses, resumes, aborts and ends are audited in the supervisor's log.

Locks: the controller's own, then (inside) the supervisor's; never the other way round (the
supervisor's listener here only stops the robot and sets a flag).
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.errors import Conflict, ModeRefused, NotFound
from app.motion.constraints import ConstraintConfig, Filtered, VelocityFilter, stroke_rate
from app.motion.servo import ToolServo
from app.motion.tasks import Task, plan_path, validate_path
from app.motion.teleop import Teleop, TeleopConfig
from app.supervisor import Change, Mode, Supervisor
from calib_core.errors import InputError, ReachError
from calib_core.robot import HybridRobot
from calib_core.se3 import Array

log = logging.getLogger("hybridcal")

EVENT_HZ = 10.0  # task and teleop events while moving
PLACE_SPEED_MM_S = 20.0  # the serial arm's placement: the tool's speed along the joint path, at most
PLACE_SAMPLES = 65  # the placement's joint path, sampled for its tool arc length
SETTLE_FRAMES = 8  # frames after a placement before the bias is trusted for the approach
NO_FRAME_S = 1.0  # a closed loop without a new frame this long pauses the task
DONE_HOLD_S = 0.2  # at the path's end, the tool holds this long (the last frames recorded)
TELEOP_MIN_SPEED_MM_S = 4.0  # in tele_surgical the speed limit never drops below this: the tool can always retreat
# A task keeps this much beyond the margin (planning and motion): ``active`` is left when the
# camera's tool comes within the margin, so a task stopped *on* it trips that guard with the next
# noisy frame (a guard_lost alarm, standby) instead of resting paused in ``active``.
TASK_CLEARANCE_MM = 1.0


@dataclass
class _Placement:
    """The serial arm's move to a segment's configuration: a straight joint path, sampled."""

    q0: Array
    p0: Array
    q1: Array
    p1: Array
    lam: Array  # (K,) joint-path parameter
    arc: Array  # (K,) model tool arc length along it, mm
    x: Array  # (3,) the model tool where the last step left it (camera frame, mm)
    s: float = 0.0


class MotionController:
    """Tasks and teleoperation for one robot (see the module docstring)."""

    def __init__(
        self,
        *,
        model: HybridRobot,
        supervisor: Supervisor,
        device,  # app.hardware.Robot
        clock: Callable[[], float],
        measurement: Callable[[], tuple[Array, float] | None],  # (tool mm camera, capture time) of the last valid frame
        publish: Callable[..., None],
        margin_mm: float,
        hand=None,  # app.hardware.HandController: a device streaming the hand, polled every tick
    ):
        self.model, self.sup, self.device, self.clock = model, supervisor, device, clock
        self.measurement, self.publish = measurement, publish
        self.margin_mm = margin_mm
        self.hand = hand
        self.tasks: dict[int, Task] = {}
        self._next_id = 1
        self._lock = threading.RLock()
        self._current: Task | None = None  # running or paused
        self._task_since: float | None = None  # the supervisor's ``since`` when it (re)started
        self._servo: ToolServo | None = None
        self._placement: _Placement | None = None
        self._x_cmd: Array | None = None  # the tool position commanded (the true one aimed at), camera frame
        self._q_hold: Array | None = None  # the serial configuration the triglide works from
        self._reference: deque = deque(maxlen=400)  # (t, path point or None): the reference by time
        self._frames_since_place = 0
        self._last_frame_t: float | None = None
        self._done_since: float | None = None
        self._last_tick: float | None = None
        self._filter_cache: dict[bool, tuple[int, VelocityFilter]] = {}
        self._last_filtered: Filtered | None = None
        self._teleop: Teleop | None = None
        self._teleop_since: float | None = None
        self._teleop_scale = TeleopConfig().scale
        self._teleop_servo: ToolServo | None = None
        self._last_teleop_cmd = None
        self._teleop_unplaced = False  # the mapping began before the camera placed the tool: rebase it then
        self._joints_seen: tuple[Array, Array] | None = None
        self._joints_changed_at = -np.inf  # the last tick the encoders moved
        self._last_event = -1e9
        supervisor.add_listener(self._on_change)

    # ====================================================================== the listener
    def _on_change(self, change: Change) -> None:
        """Inside the supervisor's event: leaving ``active`` while a task moves stops the robot
        at once (tele-surgical permits motion, so the runtime's own listener would not)."""
        if change.previous is Mode.ACTIVE and change.mode is not Mode.ACTIVE:
            task = self._current
            if task is not None and task.state == "running":
                self.device.stop()

    # ====================================================================== helpers
    @property
    def task_margin_mm(self) -> float:
        """The clearance a task keeps from every region: the margin and :data:`TASK_CLEARANCE_MM`."""
        return self.margin_mm + TASK_CLEARANCE_MM

    def _filter(self, *, task: bool = False) -> VelocityFilter:
        """The regions' velocity filter: d_safe the margin (teleoperation), or a task's margin."""
        regions = self.sup.regions
        cached = self._filter_cache.get(task)
        if cached is None or cached[0] != id(regions):
            d_safe = self.task_margin_mm if task else self.margin_mm
            cached = (id(regions), VelocityFilter(regions, ConstraintConfig(d_safe_mm=d_safe)))
            self._filter_cache[task] = cached
        return cached[1]

    def _calibration(self):
        cal = self.sup.calibration
        if cal is None:
            raise Conflict("no calibration in force: activate one before planning or running a task")
        return cal

    def _speed_limit(self) -> float | None:
        return self.sup.last_guards.get("speed_limit_mm_s")

    def _note(self, event: str, actor: str, reason: str) -> None:
        self.sup.note(event, actor=actor, reason=reason)

    def _task_event(self, task: Task) -> None:
        self.publish(
            "task",
            **task.to_json(path=False),
            error_mm=task.last_error_mm,
            tool_mm=None if task.last_tool_mm is None else [float(v) for v in task.last_tool_mm],
        )

    # ====================================================================== tasks: API
    def create_task(
        self,
        *,
        frame: str,
        points,
        speed_mm_s: float,
        approach=None,
        closed_loop: bool = True,
        name: str = "",
        actor: str,
        origin: str = "rest",
    ) -> Task:
        """Plan a task (``planned``) or raise why it cannot be: :class:`InputError` (the path,
        a region's margin), :class:`ReachError` (the arm cannot place it), :class:`Conflict` (no
        calibration, or no registration for a model-frame path)."""
        P = validate_path(points)
        if not 0 < speed_mm_s <= 20:
            raise InputError(f"speed_mm_s must be in (0, 20] mm/s, got {speed_mm_s}")
        cal = self._calibration()
        registration_id = None
        approach_c = None if approach is None else np.asarray(approach, float)
        if frame == "model":
            reg = self.sup.registration
            if reg is None:
                raise Conflict("a model-frame task needs a registration of the anatomy in force: accept one first")
            T = reg.T_camera_model
            P = P @ T[:3, :3].T + T[:3, 3]
            if approach_c is not None:
                approach_c = T[:3, :3] @ approach_c
            registration_id = reg.id
        elif frame != "camera":
            raise InputError(f"frame must be 'model' or 'camera', got {frame!r}")
        if self.sup.unplaced_regions:
            raise Conflict(
                f"forbidden region {self.sup.unplaced_regions[0]!r} is in the model frame and no registration "
                "places it: a task cannot be checked against it"
            )
        q, _ = self.device.joints()
        plan, approach_used = plan_path(
            self.model,
            P,
            approach_camera=approach_c,
            T_a=cal.T_a,
            T_b=cal.T_b,
            q_serial=q,
            regions=list(self.sup.regions),
            margin_mm=self.task_margin_mm,
        )
        with self._lock:
            task = Task(
                id=self._next_id,
                name=name,
                frame=frame,
                points=np.asarray(points, float),
                speed_mm_s=float(speed_mm_s),
                closed_loop=bool(closed_loop),
                plan=plan,
                approach_camera=approach_used,
                calibration_id=str(cal.id),
                registration_id=registration_id,
                created_by=actor,
                origin=origin,
            )
            self.tasks[task.id] = task
            self._next_id += 1
        self._note("task_planned", actor, task.audit_summary())
        self._task_event(task)
        return task

    def get(self, task_id: int) -> Task:
        task = self.tasks.get(task_id)
        if task is None:
            raise NotFound(f"no task {task_id}")
        return task

    def trace(self, task_id: int) -> dict:
        """``GET /tasks/{id}/trace``: the task's tracking record (a copy, taken under the lock)."""
        with self._lock:
            return self.get(task_id).record.to_json()

    def current_task(self) -> Task | None:
        return self._current

    @property
    def reference_now(self) -> Array | None:
        """The path point (3,) the task's reference was last commanded to (camera frame, mm; a
        copy), or None outside ``following``: read-only, for judging the true tool against it."""
        with self._lock:
            if not self._reference or self._reference[-1][1] is None:
                return None
            return self._reference[-1][1].copy()

    def start(self, task_id: int, *, actor: str) -> Task:
        """Start a planned task or resume a paused one: only in ``active``."""
        with self._lock:
            task = self.get(task_id)
            if task.state not in ("planned", "paused"):
                raise Conflict(f"task {task_id} is {task.state}: only a planned or paused task can start")
            other = self._current
            if other is not None and other is not task and other.state in ("running", "paused"):
                raise Conflict(f"task {other.id} is {other.state}: abort it first")
            if self.sup.mode is not Mode.ACTIVE or self.sup.held:
                raise ModeRefused(f"a task runs only in active (the mode is {self.sup.mode.value})")
            cal = self._calibration()
            if str(cal.id) != task.calibration_id:
                raise Conflict(
                    f"task {task_id} was placed with calibration {task.calibration_id}, calibration {cal.id} is in "
                    "force now: plan it again"
                )
            if task.frame == "model":
                reg = self.sup.registration
                if reg is None or reg.id != task.registration_id:
                    raise Conflict(
                        f"task {task_id} was placed with registration {task.registration_id}, which is no longer in "
                        "force: plan it again"
                    )
            resuming = task.state == "paused"
            task.state, task.reason = "running", ""
            self._current = task
            self._task_since = self.sup.since
            self._begin_placement(task)
        self._note("task_resumed" if resuming else "task_started", actor, task.audit_summary())
        self._task_event(task)
        return task

    def pause(self, task_id: int, *, actor: str, reason: str = "paused by the user") -> Task:
        with self._lock:
            task = self.get(task_id)
            if task.state != "running":
                raise Conflict(f"task {task_id} is {task.state}: only a running task can pause")
            self._pause(task, reason, actor=actor)
        return task

    def abort(self, task_id: int, *, actor: str, reason: str = "aborted by the user") -> Task:
        with self._lock:
            task = self.get(task_id)
            if task.state in ("done", "aborted"):
                raise Conflict(f"task {task_id} is already {task.state}")
            self._abort(task, reason, actor=actor)
        return task

    # ====================================================================== tasks: states
    def _stop_robot(self) -> None:
        self.device.stop()
        self._placement = None

    def _pause(self, task: Task, reason: str, *, actor: str = "supervisor") -> None:
        self._stop_robot()
        task.state, task.reason = "paused", reason
        self._reference.append((self.clock(), None))
        self._note("task_paused", actor, f"{task.audit_summary()}: {reason}")
        self._task_event(task)

    def _abort(self, task: Task, reason: str, *, actor: str = "supervisor") -> None:
        if task.state == "running":
            self._stop_robot()
        task.state, task.phase, task.reason = "aborted", None, reason
        if self._current is task:
            self._current = None
        self._reference.append((self.clock(), None))
        self._note("task_aborted", actor, f"{task.audit_summary()}: {reason}")
        self._task_event(task)

    def _finish(self, task: Task) -> None:
        task.state, task.phase, task.reason = "done", None, ""
        task.s_mm = task.length_mm
        self._current = None
        self._reference.append((self.clock(), None))
        e = task.record.summary()
        err = "" if e["rms"] is None else f", tracking error rms {e['rms']:.3f} mm, max {e['max']:.3f} mm"
        self._note("task_done", "supervisor", f"{task.audit_summary()}{err}")
        self._task_event(task)

    def _interrupted(self, task: Task, mode: Mode) -> None:
        """The mode changed under a running task: an e-stop aborts it, anything else pauses it."""
        why = self.sup.status()["reason"]
        if mode is Mode.FAULT:
            self._abort(task, f"emergency stop: {why}")
        elif mode is Mode.TELE_SURGICAL:
            self._pause(task, f"the surgeon took over: {why}")
        else:
            self._pause(task, f"the robot left active ({mode.value}): {why}")

    def _begin_placement(self, task: Task) -> None:
        """Move the serial arm to the current segment's configuration, the sliders at the model's
        values for the point the task resumes from."""
        cal = self.sup.calibration
        seg = task.plan.segments[task.segment]
        q1 = seg.q_serial.copy()
        start = task.point_at(task.s_mm)
        servo = ToolServo(self.model, cal.T_a, cal.T_b, closed_loop=task.closed_loop)
        try:
            p1 = servo.sliders_for(q1, start)
        except ReachError:  # the planned value (the segment's first point), always within the stroke
            p1 = seg.q_parallel[0].copy()
        q0, p0 = self.device.joints()
        lam = np.linspace(0.0, 1.0, PLACE_SAMPLES)
        tools = self.model.tool_in_camera(
            q0[None] + lam[:, None] * (q1 - q0)[None], p0[None] + lam[:, None] * (p1 - p0)[None], cal.T_a, cal.T_b
        )
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tools, axis=0), axis=1))])
        self._placement = _Placement(q0, p0, q1, p1, lam, arc, tools[0])
        self._servo, self._q_hold, self._x_cmd = servo, q1, None
        task.phase = "placing"

    # ====================================================================== the tick
    def tick(self) -> None:
        """One control tick (the runtime's, after the supervisor's)."""
        with self._lock:
            now = self.clock()
            dt = 0.0 if self._last_tick is None else min(max(now - self._last_tick, 0.0), 0.05)
            self._last_tick = now
            q, p = self.device.joints()
            seen = self._joints_seen
            if seen is None or not (np.array_equal(seen[0], q) and np.array_equal(seen[1], p)):
                self._joints_seen, self._joints_changed_at = (q, p), now
            for servo in (self._servo, self._teleop_servo):
                if servo is not None:
                    servo.observe_joints(now, q, p)
            self._observe_camera(now)
            mode, since = self.sup.mode, self.sup.since
            task = self._current
            if task is not None and task.state == "running":
                if mode is not Mode.ACTIVE or since != self._task_since or self.sup.held:
                    self._interrupted(task, mode)
                elif dt > 0:
                    self._task_step(task, now, dt)
            if mode is Mode.TELE_SURGICAL:
                self._teleop_step(now, since, q, p)
            elif self._teleop is not None:
                self._teleop = self._teleop_servo = self._last_teleop_cmd = None
            if now - self._last_event >= 1.0 / EVENT_HZ:
                self._last_event = now
                if task is not None and task.state == "running":
                    self._task_event(task)
                if mode is Mode.TELE_SURGICAL:
                    self.publish("teleop", **self.teleop_status())

    def _observe_camera(self, now: float) -> None:
        m = self.measurement()
        if m is None:
            return
        tool, captured = m
        task = self._current
        for servo in (self._servo, self._teleop_servo):
            if servo is None or captured <= servo.last_capture:
                continue
            if servo is self._servo and self._placement is not None:
                continue  # the arm is moving: its bias is not this placement's
            if servo.observe_tool(tool, captured) is None:
                continue
            if servo is self._servo:
                self._frames_since_place += 1
                self._last_frame_t = now
                if task is not None and task.state == "running":
                    target = self._reference_at(captured)
                    if target is not None:
                        task.last_error_mm = task.record.add(captured, tool, target)
                    task.last_tool_mm = np.asarray(tool, float)

    def _reference_at(self, t: float) -> Array | None:
        """The path point the robot was carrying out at time ``t`` (None outside ``following``).

        A command issued on a tick is carried out by the robot's next step: at tick ``k+1`` the
        robot is where tick ``k`` sent it. A frame captured at ``t`` between ticks ``k`` and
        ``k+1`` therefore sees the robot between the references of ticks ``k−1`` and ``k``, in
        proportion. Judged against the reference of its own tick instead, the record would add
        speed × tick (0.4 mm at 20 mm/s) to the error."""
        entries = list(self._reference)
        j = next((i for i in range(len(entries) - 1, -1, -1) if entries[i][0] <= t), None)
        if j is None or j == 0:
            return None
        (t_prev, before), (t_k, after) = entries[j - 1], entries[j]
        if before is None or after is None:
            return None
        t_next = entries[j + 1][0] if j + 1 < len(entries) else t_k + (t_k - t_prev)
        f = (t - t_k) / (t_next - t_k) if t_next > t_k else 0.0
        return before + min(max(f, 0.0), 1.0) * (after - before)

    def _task_step(self, task: Task, now: float, dt: float) -> None:
        if task.phase == "placing":
            self._placement_step(task, now, dt)
            return
        servo = self._servo
        if task.closed_loop and now - self._last_frame_t > NO_FRAME_S:
            self._pause(task, f"no camera measurement of the tool for {NO_FRAME_S:g} s")
            return
        if self._x_cmd is None:  # the first frames after arriving: the bias, then start from there
            if task.closed_loop and self._frames_since_place < SETTLE_FRAMES:
                return
            _, p = self.device.joints()
            self._x_cmd = servo.estimated_tool(self._q_hold, p)
        limit = self._speed_limit()
        speed = task.speed_mm_s if limit is None else min(task.speed_mm_s, limit)
        if task.phase == "approaching":
            target = task.point_at(task.s_mm)
            if np.linalg.norm(target - self._x_cmd) <= 1e-6:
                task.phase = "following"
        if task.phase == "following":
            if np.linalg.norm(task.point_at(task.s_mm) - self._x_cmd) < 0.5:  # the reference waits for a held tool
                task.s_mm = min(task.s_mm + speed * dt, task.segment_end_mm())
            target = task.point_at(task.s_mm)
        if not self._servo_to(task, target, dt, speed):
            return
        if task.phase == "following":
            self._reference.append((now, target.copy()))
            if task.s_mm >= task.segment_end_mm() - 1e-9 and np.linalg.norm(target - self._x_cmd) <= 1e-6:
                if task.segment + 1 < len(task.plan.segments):
                    task.segment += 1
                    self._reference.append((now, None))
                    self._begin_placement(task)
                elif self._done_since is None:
                    self._done_since = now
                elif now - self._done_since >= DONE_HOLD_S:
                    self._done_since = None
                    self._finish(task)

    def _servo_to(self, task: Task, target: Array, dt: float, speed: float) -> bool:
        """One filtered step of the commanded tool towards ``target``; False if the task stopped."""
        servo, q = self._servo, self._q_hold
        _, p_now = self.device.joints()
        v_d = (target - self._x_cmd) / dt
        R = servo.camera_rotation_of_parallel_base(q)
        stroke = stroke_rate(self.model.parallel, p_now, R, dt, margin_mm=servo.config.stroke_margin_mm)
        f = self._filter(task=True).filter(self._x_cmd, v_d, dt, stroke=stroke, speed_limit_mm_s=speed)
        self._last_filtered = f
        task.power_enabled = f.power_enabled
        if f.active or f.status == "held":
            names = ", ".join(f.active) or (f.nearest or "?")
            self._pause(task, f"stopped at the margin of forbidden region {names} ({f.reason or 'damper binding'})")
            return False
        if f.stroke_limited:
            self._pause(task, "the triglide's stroke is exhausted: the serial arm's error exceeds the stroke margin")
            return False
        x_new = self._x_cmd + f.velocity * dt
        try:
            p = servo.sliders_for(q, x_new)
        except ReachError as exc:
            self._pause(task, str(exc))
            return False
        if not self.sup.command_motion(lambda: self.device.command(q, p), mode=Mode.ACTIVE, since=self._task_since):
            self._interrupted(task, self.sup.mode)
            return False
        self._x_cmd = x_new
        return True

    def _placement_step(self, task: Task, now: float, dt: float) -> None:
        pl = self._placement
        limit = self._speed_limit()
        speed = PLACE_SPEED_MM_S if limit is None else min(PLACE_SPEED_MM_S, limit)
        if self.device.moving and pl.s < pl.arc[-1]:
            # The arm has not reached the last command (a joint at its speed limit where the tool
            # moves little per radian): no further ahead. Commands running ahead let the lag grow,
            # and the arm catching up at full joint speed moves the tool faster than ``speed``.
            return
        if pl.s >= pl.arc[-1]:
            if self.device.moving or not self.device.at(pl.q1, pl.p1):
                return
            # Arrived: the bias is this placement's from the frames captured from now on.
            cal = self.sup.calibration
            self._servo = ToolServo(self.model, cal.T_a, cal.T_b, closed_loop=task.closed_loop)
            self._servo.ignore_frames_before(now)
            q, p = self.device.joints()
            self._servo.observe_joints(now, q, p)
            self._placement, self._frames_since_place, self._last_frame_t = None, 0, now
            self._x_cmd = None
            task.phase = "approaching"
            return
        s_new = min(pl.s + speed * dt, float(pl.arc[-1]))
        lam = float(np.interp(s_new, pl.arc, pl.lam)) if pl.arc[-1] > 0 else 1.0
        if s_new >= pl.arc[-1]:
            lam = 1.0
        q = pl.q0 + lam * (pl.q1 - pl.q0)
        p = pl.p0 + lam * (pl.p1 - pl.p0)
        cal = self.sup.calibration
        x_old, x_new = pl.x, self.model.tool_in_camera(q, p, cal.T_a, cal.T_b)
        m = self.measurement()
        here = x_old if m is None else m[0]
        f = self._filter(task=True).filter(here, (x_new - x_old) / dt, dt, speed_limit_mm_s=max(speed, 1e-6) * 1.5)
        self._last_filtered = f
        task.power_enabled = f.power_enabled
        if f.active or f.status == "held":
            names = ", ".join(f.active) or (f.nearest or "?")
            self._pause(task, f"the arm's placement stopped at the margin of forbidden region {names}")
            return
        if not self.sup.command_motion(lambda: self.device.command(q, p), mode=Mode.ACTIVE, since=self._task_since):
            self._interrupted(task, self.sup.mode)
            return
        pl.s, pl.x = (s_new if lam < 1.0 else float(pl.arc[-1])), x_new

    # ====================================================================== teleoperation
    def _read_hand(self, now: float) -> None:
        """A hand controller's newest sample into the mapping (absolute positions); a failed
        read holds, latched until the operator re-engages."""
        try:
            r = self.hand.read()
        except Exception as exc:  # a device's failure of any kind: hold, never guess
            self._teleop.fault(now, f"the hand controller failed: {exc}")
            return
        if r is not None:
            self._teleop.message(
                r.time, seq=r.seq, deadman=r.deadman, clutch=r.clutch, hand_mm=np.asarray(r.position_mm, float)
            )

    def _teleop_step(self, now: float, since: float, q: Array, p: Array) -> None:
        if self._teleop is None or self._teleop_since != since:
            self._start_teleop(now, since, q, p)
        tele, servo = self._teleop, self._teleop_servo
        if self.hand is not None:
            self._read_hand(now)
        if servo is None:
            tele.fault(now, "no calibration in force")
        elif not servo.initialised:
            tele.fault(now, "waiting for the camera's first measurement of the tool")
        else:
            if self._teleop_unplaced:  # the camera has placed the tool (held till now): start from there
                tele.rebase(servo.estimated_tool(self._q_hold, p))
                self._teleop_unplaced = False
            if not self.sup.last_guards.get("tracking_fresh", False):
                tele.fault(now, "tracking is stale")
        was_engaged = self._last_teleop_cmd is not None and self._last_teleop_cmd.engaged
        cmd = tele.tick(now, project=self._project, constrain=self._constrain)
        self._last_teleop_cmd = cmd
        if not cmd.engaged:
            if was_engaged:
                self.device.stop()
            return
        if not np.any(cmd.velocity):
            return
        try:
            sliders = servo.sliders_for(self._q_hold, cmd.position)
        except ReachError as exc:
            tele.fault(now, str(exc))
            self.device.stop()
            return
        q_hold = self._q_hold
        self.sup.command_motion(lambda: self.device.command(q_hold, sliders), mode=Mode.TELE_SURGICAL, since=since)

    def _start_teleop(self, now: float, since: float, q: Array, p: Array) -> None:
        """Entering ``tele_surgical``: the mapping starts at the tool as estimated now; the servo's
        bias carries over from a task's when the arm has not moved since, else the next frame's."""
        cal = self.sup.calibration
        self.device.stop()  # the surgeon has the robot now: whatever it was doing, it holds
        self._teleop_since, self._last_teleop_cmd = since, None
        if cal is None:
            self._teleop_servo = None
            self._teleop = Teleop(np.zeros(3), now, TeleopConfig(scale=self._teleop_scale))
            return
        servo = ToolServo(self.model, cal.T_a, cal.T_b, closed_loop=True)
        old = self._servo
        if old is not None and old.initialised and self._placement is None and self._q_hold is not None:
            if np.allclose(old.T_a, cal.T_a) and np.allclose(self._q_hold, q, atol=1e-9):
                servo.bias, servo.initialised = old.bias.copy(), True
        m = self.measurement()
        if not servo.initialised and m is not None and self._joints_changed_at < m[1] and now - m[1] <= 0.2:
            servo.observe_joints(m[1], q, p)  # the arm stood since before that frame: these were its joints
            servo.observe_tool(*m)
        servo.observe_joints(now, q, p)
        self._teleop_servo = servo
        self._q_hold = q.copy()
        self._teleop_unplaced = not servo.initialised
        x0 = servo.estimated_tool(q, p) if servo.initialised else self.model.tool_in_camera(q, p, cal.T_a, cal.T_b)
        self._teleop = Teleop(x0, now, TeleopConfig(scale=self._teleop_scale))

    def _project(self, goal: Array) -> Array:
        return self._filter().project_goal(goal)[0]

    def _constrain(self, position: Array, velocity: Array, dt: float) -> Array:
        servo = self._teleop_servo
        _, p_now = self.device.joints()
        R = servo.camera_rotation_of_parallel_base(self._q_hold)
        stroke = stroke_rate(self.model.parallel, p_now, R, dt, margin_mm=servo.config.stroke_margin_mm)
        limit = self._speed_limit()
        limit = TeleopConfig().max_speed_mm_s if limit is None else max(limit, TELEOP_MIN_SPEED_MM_S)
        f = self._filter().filter(position, velocity, dt, stroke=stroke, speed_limit_mm_s=limit)
        self._last_filtered = f
        return f.velocity

    def teleop_message(self, *, seq: int, delta_mm, deadman: bool, clutch: bool) -> dict:
        """A hand message (``POST /teleop``, the WebSocket): applied at once; the state after it.
        :class:`ModeRefused` outside ``tele_surgical``."""
        d = np.asarray(delta_mm, float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.max(np.abs(d)) > 50:
            raise InputError("delta_mm must be 3 finite numbers of at most 50 mm each")
        with self._lock:
            mode, since = self.sup.mode, self.sup.since
            if self.hand is not None:
                raise Conflict("a hand controller drives the teleoperation: messages are not taken")
            if mode is not Mode.TELE_SURGICAL:
                raise ModeRefused(f"teleoperation works only in tele_surgical (the mode is {mode.value})")
            now = self.clock()
            q, p = self.device.joints()
            if self._teleop is None or self._teleop_since != since:
                self._start_teleop(now, since, q, p)
            self._teleop.message(now, seq=int(seq), deadman=bool(deadman), clutch=bool(clutch), delta_mm=d)
            self._teleop_step(now, since, q, p)
            return self.teleop_status()

    def set_teleop_scale(self, scale: float) -> dict:
        with self._lock:
            if self._teleop is None:
                raise Conflict("the teleoperation scale can be changed only while the clutch is pressed")
            self._teleop.set_scale(scale)
            self._teleop_scale = self._teleop.scale
            return self.teleop_status()

    def teleop_status(self) -> dict:
        """``GET /teleop``."""
        tele, cmd, f = self._teleop, self._last_teleop_cmd, self._last_filtered
        return {
            "mode": self.sup.mode.value,
            "engaged": bool(tele is not None and tele.engaged),
            "deadman": bool(tele is not None and tele.deadman),
            "clutch": bool(tele is not None and tele.clutch),
            "scale": self._teleop_scale,
            "hold_reason": None if cmd is None else cmd.hold_reason,
            "commanded_mm": None if tele is None else [float(v) for v in tele.position],
            "limited": [] if cmd is None else list(cmd.limited),
            "nearest_region": None if f is None else f.nearest,
            "distance_mm": None if f is None or not np.isfinite(f.distance_mm) else float(f.distance_mm),
            "constraint": None
            if f is None
            else {"status": f.status, "active": list(f.active), "power_enabled": bool(f.power_enabled)},
            "seq": None if tele is None else tele.seq,
        }
