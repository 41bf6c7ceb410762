"""The running robot: hardware, tracking, the safety supervisor's tick loop, and their persistence.

Started by the service's lifespan:

- *tracking*, in its own process (:mod:`app.tracking_worker`): grab a stereo pair, track the
  platform through the real front end, hand the pose and its capture time to the supervisor.
  A dead camera simply stops the poses: the supervisor sees them go stale.
- *tick*, a thread: move the (simulated) robot, feed joints and the handles' heartbeat to the supervisor,
  call :meth:`Supervisor.tick`, and publish the tool's clearance at 10 Hz.

Every audit entry is written to the database inside the supervisor's event (the sink runs before
the event returns), so an acknowledged mode change is on disk. On start the log is resumed from
the database and its chain verified; the supervisor always starts in ``standby``. Entering
``standby`` or ``fault`` holds the robot where it is (a transition listener, inside the event).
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
from app.hardware import Hardware, make_hardware, simulator_truth
from app.numbers import finite_or_none
from app.services.audit import AuditStore
from app.settings import Settings
from app.supervisor import AuditLog, CalibrationInForce, Change, Event, Mode, Outcome, Supervisor, SupervisorConfig
from app.tracking_worker import TrackingProcess, WorkerSpec, prioritise_this_thread
from calib_core.formats import default_robot, default_robot_description, mean_position_error_mm
from calib_core.robot import HybridRobot
from calib_core.vision.tracking import TrackedPose

log = logging.getLogger("hybridcal")

TRACK_HZ = 30.0
TOOL_EVENT_HZ = 10.0


class Runtime:
    """Owns the supervisor and the devices for one robot."""

    def __init__(self, settings: Settings, *, hub: EventHub, audit_store: AuditStore):
        self.settings, self.hub, self.audit_store = settings, hub, audit_store
        self.robot_id = settings.robot_id
        self.robot_description = default_robot_description()
        self.robot: HybridRobot = default_robot()
        T_a_true, T_b_true = simulator_truth()
        self.hardware: Hardware = make_hardware(self.robot, sim=settings.sim, T_a=T_a_true, T_b=T_b_true)
        self.stereo = self.hardware.camera.camera
        self.last_track: TrackedPose | None = None
        self._tracking = TrackingProcess(
            WorkerSpec(self.robot_description, T_a_true.tolist(), T_b_true.tolist(), self.robot.serial.dof, TRACK_HZ),
            self._observe_track,
        )
        self.audit_verification = None
        self._status: tuple[float, int, dict] | None = None  # GET /mode snapshot: (time, version, status)
        self._status_version = 0
        self.supervisor = Supervisor(
            SupervisorConfig(
                max_calibration_age_s=settings.calibration_max_age_h * 3600.0,
                max_calibration_error_mm=settings.calibration_max_error_mm,
                tool_offset_mm=tuple(float(v) for v in self.robot.tool_point),
            ),
            robot=self.robot,
            audit=self._resume_audit(),
        )
        self.supervisor.add_listener(self._stop_when_motion_stops)
        self._stop = threading.Event()
        self._lifecycle = threading.Lock()  # start's last step against stop
        self._first_frame = threading.Event()
        self._track_stats: deque = deque(maxlen=300)  # (receipt time, latency, valid, capture interval)
        self._last_failure: tuple | None = None
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------------- persistence
    def _resume_audit(self) -> AuditLog:
        audit = AuditLog(sink=self._persist_audit, entries=self.audit_store.entries())
        self.audit_verification = audit.verify()
        if not self.audit_verification.ok:
            log.error("the stored audit log does not verify: %s", self.audit_verification.reason)
        return audit

    def _persist_audit(self, entry: dict) -> None:
        """The audit sink: durable before the event returns; then published."""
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
        """The surgeon lets go of the handles: ``tele_surgical`` holds in ``standby``."""
        self.hardware.handles.engaged = False
        self.supervisor.observe_handles(False)
        return self.supervisor.handle(Event.HANDLES_RELEASED, actor=actor)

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
        self._tracking.start(*self.hardware.robot.joints())
        # The renderer's caches for captures (~1 s): in a daemon thread, so a stop need not wait.
        warm = threading.Thread(target=self.hardware.camera.grab, name="hybridcal-camera-warm-up", daemon=True)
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
        with self._lifecycle:  # not after (or during) stop: the thread would never be joined
            if self._stop.is_set():
                return False
            t = threading.Thread(target=self._tick_loop, name="hybridcal-tick", daemon=True)
            t.start()
            self._threads.append(t)
        return True

    def stop(self) -> None:
        """Stop ticking and tracking; bounded (~1.5 s at worst), safe before, during or after ``start``."""
        with self._lifecycle:
            self._stop.set()
            threads, self._threads = self._threads, []
        for t in threads:
            t.join(timeout=self.STOP_JOIN_S)
        self._tracking.stop()

    def tracked_pose(self, max_age_s: float = 0.2):
        """The last valid tracked platform pose (4, 4) if it is recent, else None."""
        tp = self.last_track
        if tp is None or not tp.valid or time.monotonic() - tp.timestamp > max_age_s:
            return None
        return tp.T_camera_platform

    def _observe_track(self, tp: TrackedPose) -> None:
        now = time.monotonic()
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
        prioritise_this_thread()
        period = 1.0 / self.settings.tick_hz
        last, last_tool = time.monotonic(), 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            try:
                self.hardware.robot.step(now - last)
                q, p = self.hardware.robot.joints()
                self._tracking.publish_joints(q, p)
                self._tracking.alive = self.hardware.camera.alive
                self.supervisor.observe_joints(q, p)
                beat = self.hardware.handles.heartbeat()
                if beat is not None:
                    self.supervisor.observe_handles(*beat)
                self.supervisor.tick()
                self.mode_status()  # refresh the snapshot GET /mode answers from
                if now - last_tool >= 1.0 / TOOL_EVENT_HZ:
                    last_tool = now
                    self.hub.publish("tool", **self.tool_status())
            except Exception:
                log.exception("supervisor tick failed")
            last = now
            self._stop.wait(max(period - (time.monotonic() - now), 0.0))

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
            else {"age_s": time.monotonic() - fail[0], "status": fail[1], "reason": fail[2]},
            "max_pose_age_ms": 1e3 * self.supervisor.config.max_pose_age_s,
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
        since_wall = time.time() - (sup.clock() - st["since"])
        return {
            "mode": st["mode"],
            "since": datetime.fromtimestamp(since_wall, UTC).isoformat(),
            "reason": st["reason"],
            "allowed": st["allowed"],
            "alarms": [
                {**a, "time": datetime.fromtimestamp(time.time() - (sup.clock() - a["time"]), UTC).isoformat()}
                for a in st["alarms"]
            ],
            "handles_engaged": bool(self.hardware.handles.engaged),
        }
