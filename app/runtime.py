"""The running robot: hardware, tracking, the safety supervisor's tick loop, and their persistence.

Started by the service's lifespan, on one of two clocks:

- real time (the product): *tracking* in its own process (:mod:`app.tracking_worker`) grabs a
  stereo pair, tracks the platform through the real front end and hands the pose and its capture
  time to the supervisor (a dead camera simply stops the poses: the supervisor sees them go
  stale); *tick*, a thread, moves the (simulated) robot, feeds joints and the handles' heartbeat
  to the supervisor, calls :meth:`Supervisor.tick`, and publishes the tool's clearance at 10 Hz;
- stepped time (``Settings.clock = "stepped"``, the simulator only: :mod:`app.stepped`): one
  thread does the same in fixed steps of a clock of its own, tracking in the same thread.

The pose-age limit is the tracking's own budget (:class:`~app.supervisor.PoseAgeBudget`): its
frame period, one missed frame, the tick, and the latency measured over the first second of
frames. Every audit entry is written to the database inside the supervisor's event (the sink
runs before the event returns), so an acknowledged mode change is on disk. On start the log is
resumed from the database and its chain verified; the supervisor always starts in ``standby``.
Whenever motion stops being permitted (standby, fault, a hold inside calibrating) a listener
stops the robot inside the supervisor's event.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from datetime import UTC, datetime

import numpy as np

from app.events import EventHub
from app.hardware import CAMERA_LATENCY_S, Hardware, device_config, make_hardware, simulator_truth
from app.motion.controller import MotionController
from app.services.audit import AuditStore
from app.settings import Settings
from app.stepped import InProcessTracking, SteppedClock
from app.supervisor import (
    AuditLog,
    CalibrationInForce,
    Change,
    Event,
    Mode,
    Outcome,
    PoseAgeBudget,
    Supervisor,
    SupervisorConfig,
)
from app.tracking_worker import TrackingProcess, WorkerSpec, prioritise_this_thread
from calib_core.formats import default_robot, default_robot_description, mean_position_error_mm, parse_robot
from calib_core.numbers import finite_or_none
from calib_core.robot import HybridRobot
from calib_core.vision.tracking import TrackedPose

log = logging.getLogger("hybridcal")

TRACK_HZ = 30.0
TOOL_EVENT_HZ = 10.0
BUDGET_SKIP_FRAMES = 5  # the first frames' latency is the start-up's, not the tracking's
BUDGET_FRAMES = 30  # then one second of frames measures the latency of the pose-age budget


class Runtime:
    """Owns the supervisor and the devices for one robot."""

    def __init__(self, settings: Settings, *, hub: EventHub, audit_store: AuditStore):
        self.settings, self.hub, self.audit_store = settings, hub, audit_store
        self.robot_id = settings.robot_id
        self.robot_description = default_robot_description()
        if settings.pattern is not None:  # another board on the shipped robot's platform (e.g. ChArUco)
            self.robot_description = {**self.robot_description, "pattern": settings.pattern}
        self.robot: HybridRobot = parse_robot(self.robot_description) if settings.pattern else default_robot()
        T_a_true, T_b_true = simulator_truth()
        self.stepped = settings.sim and settings.clock == "stepped"
        self.clock: Callable[[], float] = SteppedClock() if self.stepped else time.monotonic
        occluders = tuple(tuple(map(tuple, poly)) for poly in settings.sim_occluders)
        self.hardware: Hardware = make_hardware(
            self.robot, sim=settings.sim, T_a=T_a_true, T_b=T_b_true, clock=self.clock, occluders=occluders,
            arm_errors=settings.sim_arm_errors, devices=None if settings.sim else device_config(settings),
        )  # fmt: skip
        self.stereo = self.hardware.camera.camera
        self.last_track: TrackedPose | None = None
        if self.stepped:
            self._tracking = InProcessTracking(
                self.hardware.camera, self.robot, self._observe_track, predict=self.predicted_platform
            )
        else:
            spec = WorkerSpec(
                self.robot_description, T_a_true.tolist(), T_b_true.tolist(), self.robot.serial.dof, TRACK_HZ,
                occluders, settings.sim_arm_errors,
                # A real camera: the worker opens the source itself and tracks with its calibration.
                None if settings.sim else settings.camera_source,
                None if settings.sim else str(settings.stereo_calibration),
            )  # fmt: skip
            self._tracking = TrackingProcess(spec, self._observe_track)
        self.audit_verification = None
        self._status: tuple[float, int, dict] | None = None  # GET /mode snapshot: (time, version, status)
        self._status_version = 0
        # Until the latency is measured, the budget with the least latency; stepped time has the
        # simulated camera's latency exactly (its poses arrive that late), nothing to measure.
        self.pose_age_budget: PoseAgeBudget | None = None
        latency = max(PoseAgeBudget.MIN_LATENCY_S, CAMERA_LATENCY_S if self.stepped else 0.0)
        initial = PoseAgeBudget(1.0 / TRACK_HZ, latency, 1.0 / settings.tick_hz)
        self.supervisor = Supervisor(
            SupervisorConfig(
                max_pose_age_s=initial.limit_s,
                max_calibration_age_s=settings.calibration_max_age_h * 3600.0,
                max_calibration_error_mm=settings.calibration_max_error_mm,
                tool_offset_mm=tuple(float(v) for v in self.robot.tool_point),
                robot_heartbeat_timeout_s=settings.robot_heartbeat_timeout_s,
            ),
            robot=self.robot,
            clock=self.clock,
            audit=self._resume_audit(),
        )
        if self.stepped:
            self.pose_age_budget = initial
        self.supervisor.add_listener(self._stop_when_motion_stops)
        self.motion = MotionController(
            model=self.robot,
            supervisor=self.supervisor,
            device=self.hardware.robot,
            clock=self.clock,
            measurement=self._tool_measurement,
            publish=self.hub.publish,
            margin_mm=self.supervisor.config.margins.exit_mm,
            hand=self.hardware.hand,
        )
        self._stop = threading.Event()
        self._lifecycle = threading.Lock()  # start's last step against stop
        self._first_frame = threading.Event()
        self._track_stats: deque = deque(maxlen=300)  # (receipt time, latency, valid, capture interval)
        self._last_failure: tuple | None = None
        self._last_tool_event = -1e9
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------------- persistence
    def _resume_audit(self) -> AuditLog:
        audit = AuditLog(sink=self._persist_audit, entries=self.audit_store.entries())
        self.audit_verification = audit.verify()
        if not self.audit_verification.ok:
            log.error("the stored audit log does not verify: %s", self.audit_verification.reason)
        return audit

    def _persist_audit(self, entry: dict) -> None:
        """The audit sink: durable before the event returns (or, while the database refuses,
        waiting in order in the store: the event stands either way); then published."""
        self.audit_store.append(entry)
        self._status_version += 1  # GET /mode must not answer from a snapshot older than this event
        self.hub.publish("audit", entry=entry)
        if entry["from"] != entry["to"]:
            self.hub.publish(
                "mode", mode=entry["to"], previous=entry["from"], reason=entry["reason"], event=entry["event"]
            )

    def _stop_when_motion_stops(self, change: Change) -> None:
        """Standby, fault, and a hold inside calibrating stop the robot where it is, from the
        moment the supervisor decides it (inside its event)."""
        if not change.motion_permitted:
            self.hardware.robot.stop()

    def activate(self, result: dict, *, activated_at: datetime, result_id: int, actor: str):
        """Put a result in force in the supervisor (its age counts from ``activated_at``)."""
        if activated_at.tzinfo is None:
            activated_at = activated_at.replace(tzinfo=UTC)
        age = max((datetime.now(UTC) - activated_at).total_seconds(), 0.0)
        cal = CalibrationInForce(
            np.asarray(result["T_a"], float),
            np.asarray(result["T_b"], float),
            self.supervisor.clock() - age,
            mean_position_error_mm(result),
            str(result_id),
        )
        return self.supervisor.set_calibration(cal, actor=actor)

    def take_over(self, *, actor: str, reason: str = "") -> Outcome:
        """The surgeon engages the handles (``POST /mode/takeover``): always accepted but in ``fault``."""
        self.hardware.handles.engaged = True
        self.supervisor.observe_handles(True)
        return self.supervisor.takeover(actor=actor, reason=reason)

    def release_handles(self, *, actor: str) -> Outcome:
        """The surgeon lets go of the handles: ``tele_surgical`` holds in ``standby``.

        The event comes first: let go first, and a tick in between would see tele-surgical
        without handles and release them itself, in the supervisor's name, not the surgeon's
        (the robot stops at the transition either way)."""
        outcome = self.supervisor.handle(Event.HANDLES_RELEASED, actor=actor)
        self.hardware.handles.engaged = False
        self.supervisor.observe_handles(False)
        return outcome

    @property
    def calibration(self) -> CalibrationInForce | None:
        return self.supervisor.calibration

    # ------------------------------------------------------------------------------ loops
    STOP_JOIN_S = 0.5  # for the tick thread (a tick is ~1 ms; an audit commit, tens) to end when stopped

    def start(self, *, first_pose_timeout_s: float = 60.0, should_stop: Callable[[], bool] = lambda: False) -> bool:
        """Start tracking, warm the camera, wait for the first tracked frame, then start ticking,
        so that the service comes up seeing the robot (the worker imports and builds its
        renderer's caches: ~2 s). Blocks the calling thread (the service's lifespan calls it in
        a worker thread); abandons the wait and returns False, not ticking, as soon as
        ``should_stop()`` or :meth:`stop` says so. A worker that ends before its first frame, or
        no frame within ``first_pose_timeout_s``, is logged; the ticks start anyway (tracking stale)."""

        def stopping() -> bool:
            return self._stop.is_set() or should_stop()

        if stopping():
            return False
        if self.stepped:  # the first frame and tick here: the service comes up seeing the robot
            self._step(1.0 / self.settings.tick_hz, frame=True)
            return self._start_thread(self._stepped_loop, "hybridcal-stepped")
        self._tracking.start(*self.hardware.robot.joints())
        # The renderer's caches for captures (~1 s): in a daemon thread, so a stop need not wait.
        # (A real camera is not opened here: its device belongs to the tracking worker until a capture.)
        warm_up = self.hardware.camera.grab if self.hardware.simulated else lambda: None
        warm = threading.Thread(target=warm_up, name="hybridcal-camera-warm-up", daemon=True)
        warm.start()
        deadline = time.monotonic() + first_pose_timeout_s
        while not self._first_frame.is_set():
            if stopping():
                return False
            if self._tracking.ended:
                log.warning("the tracking process ended before its first frame: tracking stays stale")
                break
            if time.monotonic() > deadline:
                log.warning("no tracked frame within %.0f s of starting: tracking stays stale", first_pose_timeout_s)
                break
            self._first_frame.wait(0.05)
        while warm.is_alive():
            if stopping():
                return False
            warm.join(0.05)
        return self._start_thread(self._tick_loop, "hybridcal-tick")

    def _start_thread(self, target: Callable[[], None], name: str) -> bool:
        with self._lifecycle:  # not after (or during) stop: the thread would never be joined
            if self._stop.is_set():
                return False
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return True

    def stop(self) -> None:
        """Stop ticking and tracking, close the devices; bounded (~1.5 s at worst, +0.5 s with a serial
        robot), safe before, during or after ``start``."""
        with self._lifecycle:
            self._stop.set()
            threads, self._threads = self._threads, []
        for t in threads:
            t.join(timeout=self.STOP_JOIN_S)
        self._tracking.stop()
        self.hardware.close()  # the serial port (its thread ends after the exchange in flight: ≤ 0.5 s), a camera

    def predicted_platform(self):
        """``T_camera_platform`` (4, 4) the kinematics expect at the robot's joints now with the
        calibration in force, or None without one (it resolves ambiguous half turns in tracking)."""
        cal = self.supervisor.calibration
        if cal is None:
            return None
        q, p = self.hardware.robot.joints()
        return self.robot.forward(np.asarray(q, float), np.asarray(p, float), cal.T_a, cal.T_b)

    def tracked_pose(self, max_age_s: float = 0.2):
        """The last valid tracked platform pose (4, 4) if it is recent, else None."""
        tp = self.last_track
        if tp is None or not tp.valid or self.clock() - tp.timestamp > max_age_s:
            return None
        return tp.T_camera_platform

    def _tool_measurement(self) -> tuple[np.ndarray, float] | None:
        """The tool point (3,) camera frame, mm, of the last valid tracked frame and its capture time."""
        tp = self.last_track
        if tp is None or not tp.valid:
            return None
        T = tp.T_camera_platform
        return T[:3, :3] @ self.robot.tool_point + T[:3, 3], tp.timestamp

    def _observe_track(self, tp: TrackedPose) -> None:
        now = self.clock()
        prev = self.last_track
        self._track_stats.append(
            (now, now - tp.timestamp, tp.valid, None if prev is None else tp.timestamp - prev.timestamp)
        )
        if not tp.valid:
            self._last_failure = (now, tp.status, tp.reason)
        self.last_track = tp
        self._first_frame.set()
        self.supervisor.observe_pose(tp.T_camera_platform if tp.valid else None, tp.timestamp)

    def _tick_loop(self) -> None:
        """Real time: a tick every 1 / ``tick_hz`` s; the tracking process runs by itself."""
        prioritise_this_thread()
        period = 1.0 / self.settings.tick_hz
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            q, p = self.hardware.robot.joints()
            cal = self.supervisor.calibration
            self._tracking.publish_joints(q, p, None if cal is None else (cal.T_a, cal.T_b))
            self._tracking.alive = self.hardware.camera.alive
            self._step(now - last)
            last = now
            self._stop.wait(max(period - (time.monotonic() - now), 0.0))

    def _stepped_loop(self) -> None:
        """Stepped time: advance the clock a tick at a time, a frame whenever one is due; paced to
        real time while the robot stands, up to ``stepped_speedup`` × real time while it moves,
        and slower whenever the machine cannot keep up (time then simply passes slower)."""
        dt, frame_period = 1.0 / self.settings.tick_hz, 1.0 / TRACK_HZ
        next_frame = self.clock() + frame_period
        due = time.monotonic()
        while not self._stop.is_set():
            frame = self.clock() + dt >= next_frame
            if frame:
                next_frame += frame_period
            self._step(dt, frame=frame)
            due += dt / (self.settings.stepped_speedup if self.hardware.robot.moving else 1.0)
            wait = due - time.monotonic()
            if wait < -0.25:  # far behind (a busy machine): go on from now, no burst to catch up
                due = time.monotonic()
            self._stop.wait(max(wait, 0.0))

    def _step(self, dt: float, *, frame: bool = False) -> None:
        """One tick of ``dt`` s: (stepped time: advance the clock and, with ``frame``, track one);
        move the robot, feed the supervisor, tick it, refresh the status, publish the tool."""
        try:
            if self.stepped:
                self.clock.advance(dt)
            self.hardware.robot.step(dt)
            if frame:
                self._tracking.frame()
            # The controller's heartbeat first: a lost one latches fault at this tick (robot_fault).
            self.supervisor.observe_robot(self.hardware.robot.heartbeat(), self.hardware.robot.fault())
            q, p = self.hardware.robot.joints()
            self.supervisor.observe_joints(q, p)
            beat = self.hardware.handles.heartbeat()
            if beat is not None:
                self.supervisor.observe_handles(*beat)
            self.supervisor.tick()
            self.motion.tick()  # tasks and teleoperation, after the supervisor has judged this tick
            self.mode_status()  # refresh the snapshot GET /mode answers from
            now = self.clock()
            if now - self._last_tool_event >= 1.0 / TOOL_EVENT_HZ:
                self._last_tool_event = now
                self.hub.publish("tool", **self.tool_status())
            if self.pose_age_budget is None:
                self._measure_pose_age_budget()
        except Exception:
            log.exception("supervisor tick failed")

    def _measure_pose_age_budget(self) -> None:
        """Once a second of frames has come in: the pose-age limit from their measured latency."""
        stats = list(self._track_stats)[BUDGET_SKIP_FRAMES:]
        if len(stats) < BUDGET_FRAMES:
            return
        budget = PoseAgeBudget.measured(
            frame_period_s=1.0 / TRACK_HZ, latencies_s=[s[1] for s in stats], tick_period_s=1.0 / self.settings.tick_hz
        )
        self.pose_age_budget = budget
        self.supervisor.set_pose_age_limit(budget.limit_s)
        log.info("pose-age limit %.0f ms (%s)", 1e3 * budget.limit_s, budget.as_json())
        if budget.total_s > budget.MAX_LIMIT_S:
            log.warning(
                "tracking latency %.0f ms does not fit the safety budget: the pose-age limit is capped at %.0f ms",
                1e3 * budget.latency_s,
                1e3 * budget.MAX_LIMIT_S,
            )

    # ----------------------------------------------------------------------------- status
    def robot_status(self) -> dict:
        """``GET /robot``: the robot, its joints now, and the calibration in force."""
        q, p = self.hardware.robot.joints()
        cal = self.calibration
        return {
            "robot_id": self.robot_id,
            "description": self.robot_description,
            "simulated": self.hardware.simulated,
            "q_serial": q.tolist(),
            "q_parallel": p.tolist(),
            "moving": self.hardware.robot.moving,
            "calibration_in_force": None
            if cal is None
            else {
                "result_id": int(cal.id) if cal.id.isdigit() else cal.id,
                "T_a": cal.T_a.tolist(),
                "T_b": cal.T_b.tolist(),
                "error_mm": cal.error_mm,
            },
        }

    def tool_status(self) -> dict:
        sup = self.supervisor
        g = sup.last_guards or sup.guard_values(entering=sup.mode is not Mode.ACTIVE)
        p = sup.tool_position()
        return {
            "position_mm": None if p is None else [float(v) for v in p],
            "nearest_region": g.get("nearest_region"),
            "distance_mm": finite_or_none(g.get("distance_mm")),
            "risk": g.get("risk"),
            "pose_age_s": g.get("pose_age_s"),
            "tracking_fresh": g.get("tracking_fresh"),
            "speed_limit_mm_s": g.get("speed_limit_mm_s"),
        }

    STATUS_MAX_AGE_S = 0.05

    def tracking_status(self) -> dict:
        """The tracking's health over its last 300 frames (~10 s): rate, latency from capture to
        the supervisor, gaps between captures, invalid frames, the last failure."""
        stats = list(self._track_stats)
        if not stats:
            return {"frames": 0}
        lat = np.array([s[1] for s in stats])
        gaps = np.array([s[3] for s in stats if s[3] is not None] or [np.nan])
        span = stats[-1][0] - stats[0][0]
        fail = self._last_failure
        secs = self._tracking.frame_seconds or [np.nan]
        return {
            "frames": len(stats),
            "rate_hz": (len(stats) - 1) / span if span > 0 else None,
            "latency_ms": {"median": 1e3 * float(np.median(lat)), "max": 1e3 * float(lat.max())},
            "capture_interval_ms": {"median": 1e3 * float(np.nanmedian(gaps)), "max": 1e3 * float(np.nanmax(gaps))},
            "processing_ms": {"median": 1e3 * float(np.nanmedian(secs)), "max": 1e3 * float(np.nanmax(secs))},
            "invalid": int(sum(not s[2] for s in stats)),
            "last_failure": None
            if fail is None
            else {"age_s": self.clock() - fail[0], "status": fail[1], "reason": fail[2]},
            "max_pose_age_ms": 1e3 * self.supervisor.config.max_pose_age_s,
            "pose_age_budget": None if self.pose_age_budget is None else self.pose_age_budget.as_json(),
            "clock": "stepped" if self.stepped else "real",
        }

    def mode_status(self) -> dict:
        """``GET /mode``: mode, since, reason, allowed targets, alarms.

        Served from a snapshot the tick loop refreshes (50 Hz) and every supervisor event
        invalidates (the audit sink bumps ``_status_version``), so a mode change shows at once;
        ``allowed`` may be one tick old (a request is judged afresh anyway). Computing it per request
        costs the kinematic consistency guard, ~0.3 ms."""
        version = self._status_version
        cached = self._status
        if cached is not None and cached[1] == version and time.monotonic() - cached[0] <= self.STATUS_MAX_AGE_S:
            return cached[2]
        st = self._compute_status()
        self._status = (time.monotonic(), version, st)
        return st

    def _compute_status(self) -> dict:
        sup = self.supervisor
        st = sup.status()
        now_wall, now = time.time(), sup.clock()

        def wall(t: float, taken: float | None = None) -> str:  # ISO; the wall time taken then if any
            return datetime.fromtimestamp(now_wall - (now - t) if taken is None else taken, UTC).isoformat()

        return {
            "mode": st["mode"],
            "since": wall(st["since"], st["since_wall"]),
            "reason": st["reason"],
            "allowed": st["allowed"],
            "held": st["held"],
            "hold_reason": st["hold_reason"],
            "alarms": [
                {
                    **{k: v for k, v in a.items() if k not in ("wall_time", "first_wall_time")},
                    "time": wall(a["time"], a["wall_time"]),
                    "first_time": wall(a["first_time"], a["first_wall_time"]),
                }
                for a in st["alarms"]
            ],
            "handles_engaged": bool(self.hardware.handles.engaged),
        }
