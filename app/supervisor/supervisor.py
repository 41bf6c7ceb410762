"""The safety supervisor: the only thing that changes the robot's mode.

It is pure logic with an injected clock: the service feeds it observations (tracked platform
pose, joint readings, the handles' heartbeat, the calibration in force, forbidden regions) and
events (requests, e-stop, takeover, reset), and calls :meth:`Supervisor.tick` periodically. Every
event is looked up in the state table (:mod:`.table`), judged against guard values taken at that
moment, applied, and written to the hash-chained audit log with those guard values.

Concurrency: events are serialised by one lock, and nothing slow happens under it — guard values
(distances to meshes, kinematics) are computed before the lock is taken, so an e-stop waits at
most for another event's table lookup and audit append, never for a guard. The guards must still
be those of the state the event is applied to: every change of mode, calibration, regions or
alarms bumps a version number, and an event whose guards were computed under an older version
computes them again (a request that keeps losing that race is refused, never judged on stale
guards). E-stop and takeover need no guards and never wait for them.

Edges, not levels, are logged: a tick that changes nothing leaves no entry; tracking going stale
or fresh again, the risk level changing, and every guard failure that moves the mode do.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime

import numpy as np

from app.history import History
from calib_core.robot import HybridRobot

from .audit import AuditLog
from .regions import Clearance, Margins, Region, clearance
from .table import REQUESTS, TABLE, Event, Mode

log = logging.getLogger(__name__)

JOINT_HISTORY = 100  # joint readings kept (2 s at the 50 Hz tick: latency ≪ that)

HIGH_PRIORITY_ALARMS = frozenset({"estop", "robot_fault", "consistency_fault", "calibration_invalidated", "guard_lost"})
MOTION_MODES = frozenset({Mode.CALIBRATING, Mode.ACTIVE, Mode.TELE_SURGICAL})


@dataclass(frozen=True)
class SupervisorConfig:
    max_pose_age_s: float = 0.1  # tracked pose older than this is stale (the service derives it: PoseAgeBudget)
    fresh_frames_to_resume: int = 5  # after stale tracking, this many valid poses before it counts as fresh again
    heartbeat_timeout_s: float = 0.2  # handles silent longer than this are lost
    # The robot's controller silent longer than this (no good reading) is a robot fault: latched.
    robot_heartbeat_timeout_s: float = 1.0
    max_calibration_age_s: float = 12 * 3600.0
    max_calibration_error_mm: float = 0.5  # mean |t_c − t_m| after calibration
    consistency_tolerance_mm: float = 2.0  # camera vs kinematic platform position
    margins: Margins = field(default_factory=Margins)
    tool_offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # tool point, platform frame


@dataclass(frozen=True)
class PoseAgeBudget:
    """How old the tracked pose may be before it counts as stale (``max_pose_age_s``), from the
    tracking itself: a pose is up to one frame period old when the next is due, ``missed_frames``
    more may be late or lost, the newest arrives ``latency_s`` after its capture (capture → the
    supervisor, measured), and the tick that looks comes up to a tick period later. Seconds."""

    frame_period_s: float
    latency_s: float
    tick_period_s: float
    missed_frames: int = 1

    MIN_LATENCY_S = 0.02  # a measured latency below this (an idle machine) is not a budget
    MAX_LIMIT_S = 0.25  # above this a stale pose is too old to stop on (12 mm at the 50 mm/s limit)
    LATENCY_MARGIN = 1.5  # on the measured 95th percentile

    @property
    def total_s(self) -> float:
        """``(1 + missed_frames) · frame period + latency + tick period``."""
        return (1 + self.missed_frames) * self.frame_period_s + self.latency_s + self.tick_period_s

    @property
    def limit_s(self) -> float:
        """The pose-age limit: :attr:`total_s`, capped at :attr:`MAX_LIMIT_S`."""
        return min(self.total_s, self.MAX_LIMIT_S)

    @classmethod
    def measured(
        cls, *, frame_period_s: float, latencies_s, tick_period_s: float, missed_frames: int = 1
    ) -> PoseAgeBudget:
        """The budget with ``latency_s`` from measured capture → supervisor latencies (s): their
        95th percentile times :attr:`LATENCY_MARGIN`, at least :attr:`MIN_LATENCY_S`."""
        lat = np.asarray(latencies_s, float)
        p95 = float(np.percentile(lat, 95)) if lat.size else 0.0
        latency = max(cls.LATENCY_MARGIN * p95, cls.MIN_LATENCY_S)
        return cls(frame_period_s, latency, tick_period_s, missed_frames)

    def as_json(self) -> dict:
        return {
            "frame_period_ms": 1e3 * self.frame_period_s,
            "missed_frames": self.missed_frames,
            "latency_ms": 1e3 * self.latency_s,
            "tick_period_ms": 1e3 * self.tick_period_s,
            "limit_ms": 1e3 * self.limit_s,
            "capped": self.total_s > self.MAX_LIMIT_S,
        }


@dataclass(frozen=True)
class CalibrationInForce:
    T_a: np.ndarray  # (4, 4)
    T_b: np.ndarray  # (4, 4)
    activated_at: float  # supervisor clock, s
    error_mm: float  # mean |t_c − t_m| after calibration
    id: str = ""


@dataclass(frozen=True)
class RegistrationInForce:
    """The registration of the patient's anatomy in force: it places the model-frame regions."""

    T_camera_model: np.ndarray  # (4, 4): model (CT) frame → camera frame, mm
    id: str = ""
    summary: str = ""  # what the audit entry records of it (its numbers and a digest of the stored answer)


@dataclass
class Alarm:
    """An alarm kind, coalesced: raised again while unacknowledged, it counts and moves to the end."""

    name: str
    priority: str  # "high" or "medium"
    time: float  # the latest occurrence (supervisor clock, s)
    reason: str  # the latest occurrence's
    acknowledged: bool = False
    count: int = 1  # occurrences since it was first raised (unacknowledged)
    first_time: float | None = None  # the first occurrence (None: ``time``)
    wall_time: float | None = None  # ``time`` on the wall clock (Unix s), taken when it happened
    first_wall_time: float | None = None

    def __post_init__(self):
        if self.first_time is None:
            self.first_time = self.time
        if self.first_wall_time is None:
            self.first_wall_time = self.wall_time


@dataclass(frozen=True)
class Change:
    """A change of mode or of the motion hold, as the listeners see it (supervisor clock, s)."""

    previous: Mode
    mode: Mode
    held: bool  # motion held inside the mode (calibrating while tracking is stale)
    event: Event
    reason: str
    time: float

    @property
    def hold_reason(self) -> str | None:
        """Why the motion is held (the holding event's reason), or None."""
        return self.reason if self.held else None

    @property
    def motion_permitted(self) -> bool:
        """Whether the robot may move now (by itself or driven): calibrating, active or tele-surgical, not held."""
        return self.mode in MOTION_MODES and not self.held


@dataclass(frozen=True)
class Outcome:
    accepted: bool
    mode: Mode
    previous: Mode
    reason: str
    guards: dict


class Supervisor:
    """Robot-mode state machine with guards, alarms and an audit trail."""

    def __init__(
        self,
        config: SupervisorConfig | None = None,
        *,
        robot: HybridRobot | None = None,
        regions: list[Region] | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        audit: AuditLog | None = None,
    ):
        self.config = config or SupervisorConfig()
        self.robot = robot
        self.clock, self.wall_clock = clock, wall_clock
        self.audit = audit if audit is not None else AuditLog()  # an empty log is falsy
        self._lock = threading.Lock()
        self._mode = Mode.STANDBY  # never wakes up active: a new supervisor starts in standby
        self._since = clock()
        # The wall-clock time of ``_since``, taken then: converting later (wall now − (clock now −
        # since)) jitters wherever the clock is not the wall's (stepped time runs slower when busy).
        self._since_wall = wall_clock()
        self._reason = "started"
        self.alarms: list[Alarm] = []
        # Observations (each replaced whole, so a reader sees an old or a new value, never half).
        self._pose: tuple[np.ndarray, float] | None = None  # T_camera_platform, capture time
        self._joints: tuple[np.ndarray, np.ndarray] | None = None  # q_serial, q_parallel
        # (time, q_serial, q_parallel) of the recent readings: a pose is judged against the joints
        # of its capture time, not of now (a moving arm is a frame plus the latency further on).
        self._joint_history = History(maxlen=JOINT_HISTORY)
        self._handles: tuple[bool, float] | None = None  # engaged, last heartbeat time
        # The robot controller's last good reply (clock) and the fault it reports; None: no robot
        # reports (a supervisor on its own, in tests): then nothing is judged.
        self._robot: tuple[float | None, str | None] | None = None
        self._calibration: CalibrationInForce | None = None
        self._camera_regions: list[Region] = list(regions or [])
        self._model_regions: list[Region] = []  # model (CT) frame: placed by the registration in force
        self._registration: RegistrationInForce | None = None
        self._regions: list[Region] = list(self._camera_regions)  # in force: camera + placed model regions
        self._unplaced: tuple[str, ...] = ()  # model-frame regions that cannot be placed (no registration)
        self._last_guards: dict = {}
        self._tracking_ok: bool | None = None  # the tracking edge last reported (None: none yet)
        self._frames_since_stale = 0  # valid poses observed since tracking went stale
        self._held = False  # motion held inside the mode (a rule's ``hold``); a new mode starts released
        self._hold_reason: str | None = None
        self._last_risk: str | None = None
        self._version = 0  # bumped by every change a guard depends on other than measurements
        self._listeners: list[Callable[[Change], None]] = []

    def add_listener(self, listener: Callable[[Change], None]) -> None:
        """Call ``listener(change)`` on every change of mode or of the motion hold, inside the event
        that makes it (under the event lock, before it is audited and the event returns): for what
        must follow at once, such as stopping the robot when motion stops being permitted.
        A listener must be quick and must not call the supervisor; one that raises is logged and
        the others still run (the change stands)."""
        self._listeners.append(listener)

    # ------------------------------------------------------------------------ observations
    def observe_pose(self, T_camera_platform: np.ndarray | None, timestamp: float) -> None:
        """The tracked platform pose (None: the tracker lost it) and its capture time (clock)."""
        if T_camera_platform is not None:
            self._pose = (np.asarray(T_camera_platform, dtype=float), float(timestamp))
            self._frames_since_stale += 1

    def set_pose_age_limit(self, seconds: float) -> None:
        """The tracked pose's age limit (s), derived by the service from the tracking's period and
        measured latency (:class:`PoseAgeBudget`)."""
        if not 0 < seconds < 1:
            raise ValueError(f"a pose-age limit of {seconds} s is not a tracking budget")
        with self._lock:
            self.config = replace(self.config, max_pose_age_s=float(seconds))
            self._version += 1

    def observe_joints(self, q_serial, q_parallel, timestamp: float | None = None) -> None:
        """The encoders' reading (at ``timestamp``, clock; default now)."""
        q, p = np.asarray(q_serial, dtype=float), np.asarray(q_parallel, dtype=float)
        self._joints = (q, p)
        self._joint_history.append(self.clock() if timestamp is None else timestamp, q, p)

    def _joints_at(self, t: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The joints at ``t``: linear between the readings around it, the newest after the last,
        the oldest kept before the first (a pose older than the history: judged as before)."""
        return self._joint_history.at(t) or self._joints

    def observe_handles(self, engaged: bool, timestamp: float | None = None) -> None:
        """A heartbeat of the surgeon's handles (engaged or not)."""
        self._handles = (bool(engaged), self.clock() if timestamp is None else float(timestamp))

    def observe_robot(self, last_reply: float | None, fault: str | None = None) -> None:
        """The robot controller's heartbeat: the time (clock) of its last good reply (None: none
        yet) and the fault it reports (None: none). :meth:`tick` latches ``fault`` when the reply
        is older than ``robot_heartbeat_timeout_s`` or a fault is reported."""
        self._robot = (None if last_reply is None else float(last_reply), fault)

    def robot_fault(self) -> str | None:
        """Why the robot's controller counts as lost now (the reason audited), or None."""
        if self._robot is None:
            return None
        last, fault = self._robot
        if fault:
            return fault
        limit = self.config.robot_heartbeat_timeout_s
        if last is None:
            return "the robot controller has not answered yet"
        age = self.clock() - last
        if age > limit:
            return f"the robot controller's heartbeat was lost: no reply for {age:.2f} s (limit {limit:g} s)"
        return None

    @property
    def regions(self) -> list[Region]:
        """The forbidden regions in force, in the camera frame: the camera-frame ones and the
        model-frame ones placed by the registration in force (replaced whole, never edited)."""
        return self._regions

    @property
    def unplaced_regions(self) -> tuple[str, ...]:
        """Names of the model-frame regions that cannot be placed (no registration in force):
        while there is one, the clearance is unknown and ``active`` is refused or left."""
        return self._unplaced

    @property
    def registration(self) -> RegistrationInForce | None:
        return self._registration

    def set_regions(self, regions: list[Region], model_regions: list[Region] = ()) -> None:
        """The forbidden regions: ``regions`` in the camera frame, ``model_regions`` in the bone
        model's frame (placed by the registration in force, or unplaceable without one)."""
        with self._lock:
            self._camera_regions, self._model_regions = list(regions), list(model_regions)
            self._place_regions()
            self._version += 1

    def _place_regions(self) -> None:
        """The regions in force from the camera-frame and model-frame ones (lock held)."""
        reg = self._registration
        if reg is None:
            placed, self._unplaced = [], tuple(r.name for r in self._model_regions)
        else:
            placed, self._unplaced = [r.transformed(reg.T_camera_model) for r in self._model_regions], ()
        self._regions = self._camera_regions + placed

    def set_registration(self, registration: RegistrationInForce | None, *, actor: str = "system") -> Outcome:
        """Put a registration of the anatomy in force (None withdraws it: the active mode, if any,
        is left, and model-frame regions become unplaceable). Audited as ``registration_accepted``
        or ``registration_withdrawn``."""
        if registration is not None:
            T = np.asarray(registration.T_camera_model, dtype=float)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError("T_camera_model must be a finite 4×4 transform")
            registration = replace(registration, T_camera_model=T)
        with self._lock:
            previous = self._registration
            self._registration = registration
            self._place_regions()
            self._version += 1
        if registration is None:
            what = "" if previous is None else f"registration {previous.id} "
            return self.handle(Event.REGISTRATION_WITHDRAWN, actor=actor, reason=f"{what}withdrawn")
        summary = f" ({registration.summary})" if registration.summary else ""
        return self.handle(
            Event.REGISTRATION_ACCEPTED, actor=actor, reason=f"registration {registration.id} in force{summary}"
        )

    def set_calibration(self, calibration: CalibrationInForce | None, *, actor: str = "system") -> Outcome:
        """Put a calibration in force (None withdraws it: the active mode, if any, is left)."""
        with self._lock:
            self._calibration = calibration
            self._version += 1
        if calibration is None:
            return self.handle(Event.CALIBRATION_INVALIDATED, actor=actor, reason="calibration withdrawn")
        return self.handle(Event.CALIBRATION_ACTIVATED, actor=actor, reason=f"calibration {calibration.id} in force")

    # ----------------------------------------------------------------------------- guards
    def tool_position(self) -> np.ndarray | None:
        """The tool point in the camera frame from the tracked pose (mm), or None."""
        if self._pose is None:
            return None
        T = self._pose[0]
        return T[:3, :3] @ np.asarray(self.config.tool_offset_mm) + T[:3, 3]

    def clearance(self) -> Clearance | None:
        """The tool's clearance from the regions in force, or None without a tracked tool. With a
        model-frame region that cannot be placed it is unknown: distance NaN, risk "unknown",
        speed limit 0, the nearest named as that region (it is never ignored)."""
        p = self.tool_position()
        if p is None:
            return None
        unplaced = self._unplaced
        if unplaced:
            return Clearance(float("nan"), unplaced[0], "unknown", 0.0)
        return clearance(self._regions, p, self.config.margins)

    def guard_values(self, *, entering: bool) -> dict:
        """Every guard of the table and the values behind it, now. ``entering``: use the enter margin."""
        now = self.clock()
        cfg = self.config
        v: dict = {}
        pose_age = None if self._pose is None else now - self._pose[1]
        v["pose_age_s"] = pose_age
        v["tracking_fresh"] = pose_age is not None and pose_age <= cfg.max_pose_age_s
        cal = self._calibration
        v["calibration_age_s"] = None if cal is None else now - cal.activated_at
        v["calibration_error_mm"] = None if cal is None else cal.error_mm
        v["calibration_in_force"] = (
            cal is not None
            and now - cal.activated_at <= cfg.max_calibration_age_s
            and cal.error_mm <= cfg.max_calibration_error_mm
        )
        cl = self.clearance()
        v["distance_mm"] = None if cl is None or np.isnan(cl.distance_mm) else cl.distance_mm
        v["unplaced_regions"] = list(self._unplaced)
        v["nearest_region"] = None if cl is None else cl.nearest
        v["risk"] = None if cl is None else cl.risk
        v["speed_limit_mm_s"] = None if cl is None else cl.speed_limit_mm_s
        margin = cfg.margins.enter_mm if entering else cfg.margins.exit_mm
        v["clearance_margin_mm"] = margin
        v["clear_of_regions"] = cl is not None and not np.isnan(cl.distance_mm) and cl.distance_mm >= margin
        v["consistency_error_mm"] = self._consistency_error()
        v["camera_agrees_with_kinematics"] = (
            v["consistency_error_mm"] is not None and v["consistency_error_mm"] <= cfg.consistency_tolerance_mm
        )
        handles = self._handles
        heartbeat_age = None if handles is None else now - handles[1]
        v["handles_engaged"] = handles is not None and handles[0]
        v["heartbeat_age_s"] = heartbeat_age
        v["handles_present"] = bool(
            handles is not None
            and handles[0]
            and heartbeat_age is not None
            and heartbeat_age <= cfg.heartbeat_timeout_s
        )
        v["handles_not_engaged"] = not v["handles_engaged"]
        v["no_unacknowledged_alarm"] = not any(a.priority == "high" and not a.acknowledged for a in self.alarms)
        v["evaluated_at"] = now
        # Plain Python values: numpy scalars (a computed mean error) would make np.bool_ verdicts
        # that the audit's JSON cannot hold.
        v = {k: (x.item() if isinstance(x, np.generic) else x) for k, x in v.items()}
        self._last_guards = v
        return v

    def _consistency_error(self) -> float | None:
        """|camera-measured − kinematically predicted platform position| (mm), or None if unknown."""
        if self.robot is None or self._pose is None or self._joints is None or self._calibration is None:
            return None
        cal = self._calibration
        T_pose, captured = self._pose
        q, p = self._joints_at(captured)
        try:
            predicted = self.robot.forward(q, p, cal.T_a, cal.T_b)
        except Exception:  # joint readings the model cannot place (off limits): not consistent
            return float("inf")
        return float(np.linalg.norm(predicted[:3, 3] - T_pose[:3, 3]))

    # ----------------------------------------------------------------------------- events
    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def since(self) -> float:
        """When the current mode was entered (the supervisor's clock): a new value means a transition."""
        return self._since

    @property
    def calibration(self) -> CalibrationInForce | None:
        return self._calibration

    @property
    def held(self) -> bool:
        """Motion held inside the mode (calibrating while tracking is stale, until it is fresh again)."""
        return self._held

    @property
    def hold_reason(self) -> str | None:
        """Why the motion is held (the holding event's reason), or None."""
        return self._hold_reason

    @property
    def motion_permitted(self) -> bool:
        """Whether the robot may move now: calibrating, active or tele-surgical, and not held."""
        return self._mode in MOTION_MODES and not self._held

    def command_motion(self, command: Callable[[], None], *, mode: Mode, since: float | None = None) -> bool:
        """Run ``command`` (a motion command to the robot) only if motion is permitted in ``mode``
        (entered at ``since``, if given) now; False, and nothing run, otherwise.

        Atomic with the supervisor's events: a hold or a transition comes either before (nothing is
        commanded) or after (the listeners' stop follows the command) — never between the check
        and the command. ``command`` must be quick and must not call the supervisor."""
        with self._lock:
            if self._mode is not mode or self._held or (since is not None and self._since != since):
                return False
            command()
            return True

    @property
    def last_guards(self) -> dict:
        """The guard values of the last evaluation (a tick's, at most one tick old), or ``{}``."""
        return self._last_guards

    def status(self) -> dict:
        return {
            "mode": self._mode.value,
            "since": self._since,
            "since_wall": self._since_wall,
            "reason": self._reason,
            "allowed": self.allowed(),
            "held": self._held,
            "hold_reason": self._hold_reason,
            "alarms": [a.__dict__.copy() for a in self.alarms if not a.acknowledged],
        }

    def allowed(self) -> list[str]:
        """Targets a request would reach now (guards evaluated)."""
        g = self.guard_values(entering=True)
        out = []
        for target, ev in REQUESTS.items():
            rule = TABLE[self._mode, ev]
            if rule.kind == "transition" and all(g[name] for name in rule.guards):
                out.append(target.value)
        return out

    def request(self, target: str, *, actor: str = "system", reason: str = "") -> Outcome:
        """``POST /mode``: a request to go to ``target``; unknown or ``fault`` targets are rejected."""
        if target == Mode.FAULT.value:
            return self._log_only(f"request {target}", actor, "fault is entered only by the emergency stop")
        if target not in {m.value for m in REQUESTS}:
            return self._log_only(f"request {target!r}", actor, f"unknown target mode {target!r}")
        return self.handle(REQUESTS[Mode(target)], actor=actor, reason=reason)

    def estop(self, *, actor: str = "system", reason: str = "") -> Outcome:
        """Always accepted: latches ``fault``. Logged with the guard values of the last evaluation
        (their own time inside), so no guard computation stands between the call and the fault."""
        return self.handle(Event.ESTOP, actor=actor, reason=reason, guards=self._last_guards)

    def takeover(self, *, actor: str = "surgeon", reason: str = "") -> Outcome:
        """Always accepted but in ``fault``: the surgeon's handles take the robot."""
        return self.handle(Event.TAKEOVER, actor=actor, reason=reason, guards=self._last_guards)

    def reset(self, *, actor: str = "system", reason: str = "") -> Outcome:
        return self.handle(Event.RESET, actor=actor, reason=reason)

    def acknowledge_alarms(self, *, actor: str = "system") -> Outcome:
        with self._lock:
            for a in self.alarms:
                a.acknowledged = True
            self._version += 1
        return self.handle(Event.ALARM_ACKNOWLEDGED, actor=actor)

    GUARD_RETRIES = 5

    def handle(self, event: Event, *, actor: str = "system", reason: str = "", guards: dict | None = None) -> Outcome:
        """Judge ``event`` against the table and the guards, apply it, log it.

        ``guards`` given (ticks, e-stop, takeover): applied as they are — those events only ever
        lower the robot's capability, so a slightly older snapshot cannot make them unsafe.
        Otherwise the guards are computed outside the lock and re-computed if the state they
        depend on changed before the lock was taken.
        """
        event = Event(event)
        if guards is not None:
            with self._lock:
                return self._apply(event, actor, reason, guards)
        for _ in range(self.GUARD_RETRIES):
            version, mode = self._version, self._mode
            guards = self.guard_values(entering=mode is not Mode.ACTIVE)  # may take time: no lock
            with self._lock:
                rule = TABLE[self._mode, event]
                # Guards judged in this very state, or a rule that judges none (standby, stays):
                # nothing could have gone stale, so it is taken like an e-stop.
                if (version == self._version and mode is self._mode) or not (rule.guards or rule.on_guard_failure):
                    return self._apply(event, actor, reason, guards)
        with self._lock:  # the state kept changing under the guards: refuse rather than guess
            return self._refuse(
                event.value, actor, "the state changed while the guards were evaluated; try again", guards
            )

    def _apply(self, event: Event, actor: str, reason: str, guards: dict) -> Outcome:
        before = self._mode
        rule = TABLE[before, event]
        failed = [g for g in rule.guards if not guards.get(g, False)]
        now, wall = self.clock(), self.wall_clock()
        if rule.kind == "reject":
            accepted, after, why = False, before, rule.reason
        elif rule.kind == "transition" and failed:
            accepted, after, why = False, before, f"refused: {', '.join(failed)} not satisfied"
        elif rule.kind == "transition":
            accepted, after, why = True, rule.target, rule.reason
        elif failed and rule.on_guard_failure is not None:  # a stay that no longer holds (active)
            accepted, after, why = True, rule.on_guard_failure, f"the robot holds: {', '.join(failed)} lost"
        else:
            accepted, after, why = True, before, rule.reason
        if reason:
            why = f"{why} ({reason})" if why else reason
        changed = after is not before
        held = False if changed else self._held  # a new mode starts released
        if not changed and accepted and rule.hold is not None:
            held = rule.hold
        alarm = None
        if changed:
            alarm = rule.alarm if rule.kind == "transition" else (rule.alarm if failed else None)
        elif held and not self._held:  # a hold begins
            alarm = rule.alarm
        if alarm:
            self._raise_alarm(alarm, now, why, wall)
        if changed:
            self._mode, self._since, self._since_wall, self._reason = after, now, wall, why
        if changed or held != self._held:
            self._held, self._hold_reason = held, (why if held else None)
            self._version += 1
            change = Change(before, after, held, event, why, now)
            for listener in self._listeners:
                try:
                    listener(change)
                except Exception:  # the change stands whatever a listener does
                    log.exception("listener %r failed on %s", listener, change)
        self.audit.append(
            time=datetime.fromtimestamp(wall, UTC).isoformat(),
            clock=now,
            actor=actor,
            event=event.value,
            **{"from": before.value, "to": after.value},
            accepted=accepted,
            reason=why,
            guards=guards,
        )
        return Outcome(accepted, after, before, why, guards)

    def _raise_alarm(self, name: str, now: float, why: str, wall: float | None = None) -> None:
        """Raise alarm ``name`` (lock held): an unacknowledged one of that kind counts the new
        occurrence and moves to the end; acknowledged ones of that kind are dropped (the audit keeps
        them), so the list holds at most one line per kind."""
        for i, a in enumerate(self.alarms):
            if a.name == name and not a.acknowledged:
                a.count, a.time, a.wall_time, a.reason = a.count + 1, now, wall, why
                self.alarms.append(self.alarms.pop(i))
                return
        priority = "high" if name in HIGH_PRIORITY_ALARMS else "medium"
        self.alarms = [a for a in self.alarms if a.name != name] + [Alarm(name, priority, now, why, wall_time=wall)]

    def note(self, event_label: str, *, actor: str, reason: str) -> Outcome:
        """Record something the robot did that is not a mode event (a task started, paused,
        aborted, done) in the audit log, accepted and mode unchanged, with the last guards."""
        with self._lock:
            return self._log_unchanged(event_label, actor, reason, self._last_guards, accepted=True)

    def _log_only(self, event_label: str, actor: str, why: str) -> Outcome:
        """Log a request that is not an event of the table (unknown target, ``fault``) as refused."""
        guards = self.guard_values(entering=self._mode is not Mode.ACTIVE)
        with self._lock:
            return self._refuse(event_label, actor, why, guards)

    def _refuse(self, event_label: str, actor: str, why: str, guards: dict) -> Outcome:
        """Append a refused event (lock held); the mode does not change."""
        return self._log_unchanged(event_label, actor, why, guards, accepted=False)

    def _log_unchanged(self, event_label: str, actor: str, why: str, guards: dict, *, accepted: bool) -> Outcome:
        """Append an entry that leaves the mode as it is (lock held): a refusal or a note."""
        mode = self._mode
        self.audit.append(
            time=datetime.fromtimestamp(self.wall_clock(), UTC).isoformat(),
            clock=self.clock(),
            actor=actor,
            event=event_label,
            **{"from": mode.value, "to": mode.value},
            accepted=accepted,
            reason=why,
            guards=guards,
        )
        return Outcome(accepted, mode, mode, why, guards)

    # ------------------------------------------------------------------------------- tick
    def tick(self) -> list[Outcome]:
        """Periodic re-check: heartbeat, tracking freshness, risk level, the active guards."""
        out: list[Outcome] = []
        # A lost robot first: latched like the e-stop (no guard stands between), and again after a
        # reset while the controller is still lost.
        lost = self.robot_fault()
        if lost is not None and self._mode is not Mode.FAULT:
            out.append(self.handle(Event.ROBOT_FAULT, actor="supervisor", reason=lost, guards=self._last_guards))
        # The mode before the guards: guards computed before a takeover must not be read as the
        # handles of the tele-surgical mode that began after them (they would release the surgeon).
        mode = self._mode
        g = self.guard_values(entering=False)
        if mode is Mode.TELE_SURGICAL and not g["handles_present"]:
            beating = g["heartbeat_age_s"] is not None and g["heartbeat_age_s"] <= self.config.heartbeat_timeout_s
            ev = Event.HANDLES_RELEASED if beating else Event.HEARTBEAT_LOST
            out.append(self.handle(ev, actor="supervisor", guards=g))
        # Tracking edges, with hysteresis on the way back: after a stale pose, fresh again only
        # once several valid poses have arrived (one late frame must not make the robot jerk).
        fresh = g["tracking_fresh"]
        if not fresh and self._tracking_ok is not False:
            self._tracking_ok, self._frames_since_stale = False, 0
            out.append(self.handle(Event.TRACKING_STALE, actor="supervisor", guards=g))
        elif fresh and self._tracking_ok is not True:
            if self._tracking_ok is None or self._frames_since_stale >= self.config.fresh_frames_to_resume:
                self._tracking_ok = True
                out.append(self.handle(Event.TRACKING_FRESH, actor="supervisor", guards=g))
        if g["risk"] != self._last_risk:
            self._last_risk = g["risk"]
            out.append(self.handle(Event.RISK_CHANGED, actor="supervisor", reason=f"risk {g['risk']}", guards=g))
        if self._mode is Mode.ACTIVE:
            failing = [name for name in TABLE[Mode.ACTIVE, Event.TICK].guards if not g[name]]
            if failing:  # only ticks that change something are logged
                out.append(self.handle(Event.TICK, actor="supervisor", guards=g))
        return out
