"""Random event sequences on an injected clock (hypothesis, stateful) keep the safety invariants.

Rules: every event type (requests to every target and to nonsense, e-stop, takeover, reset,
acknowledge, any table event fired directly, ticks), every observation (fresh, old or shifted
poses, lost tracking, handles engaged or not with fresh or old heartbeats, the region moved to
distances around both margins, calibrations good, too old, too inaccurate or withdrawn, any one
guard broken) and bounded clock advances (0–0.3 s; the calibration ages out after 3 s, so long
sequences see that too). Each example starts in a random mode.

The machine keeps its own model of what it fed the supervisor (pose time and shift, region
distance, calibration time and error, handles) and derives the guards from it (``model_guards``),
so the invariants do not trust the supervisor's guard computation. Checked after every step:

- the supervisor's guard values agree with the model;
- every outcome is the table's verdict for the mode before and the guard values it was judged with;
- active only with a calibration in force, fresh tracking and clearance (and the other guards):
  at every tick and every entry into active (with the enter margin); between ticks, observations
  may make a guard false, but the next tick leaves active ("within one tick of a guard failing");
- fault is left only by an accepted reset; an e-stop always ends in fault; a takeover always
  ends in tele_surgical unless in fault;
- the audit log has one entry per event (ticks: one per outcome), contiguous and verified, and it
  replays the mode history (each entry's ``from`` is the previous entry's ``to``).
"""

from __future__ import annotations

import itertools

from hypothesis import event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, rule

from app.supervisor import SupervisorConfig
from app.supervisor.table import ACTIVE_GUARDS, Event, Mode

from .test_supervisor import KNOBS, UNIT, Rig, expected

CONFIG = SupervisorConfig(max_calibration_age_s=3.0)
TARGETS = ["standby", "calibrating", "active", "tele_surgical", "fault", "bogus"]
DISTANCES = [-3.0, 2.0, 9.9, 10.1, 15.0, 19.9, 20.1, 35.0, 200.0]  # around exit (10) and enter (20)
NEAR_MARGIN = 1e-6  # model distances this close to a margin are not judged (float rounding decides)


class SupervisorMachine(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        self.rig = Rig(CONFIG)
        self.sup = self.rig.sup
        t = self.rig.clock.t
        # The model: what the machine fed the supervisor.
        self.pose_time, self.shift, self.distance = t, 0.0, 100.0
        self.cal = (t, 0.03)  # (activated_at, error_mm) or None
        self.engaged, self.heartbeat = False, t
        self.expected_entries = len(self.sup.audit)
        self.changed_since_check = False  # observations or the clock moved since guards were last judged

    # -------------------------------------------------------------------------------- model
    def model_guards(self, *, entering: bool) -> dict[str, bool | None]:
        """The guards from the model alone (None: a distance too close to the margin to judge)."""
        now, cfg = self.rig.clock.t, CONFIG
        d = self.distance - self.shift  # the shift moves the measured tool toward the sphere (+x)
        margin = cfg.margins.enter_mm if entering else cfg.margins.exit_mm
        cal = self.cal
        return {
            "tracking_fresh": now - self.pose_time <= cfg.max_pose_age_s,
            "calibration_in_force": cal is not None
            and now - cal[0] <= cfg.max_calibration_age_s
            and cal[1] <= cfg.max_calibration_error_mm,
            "clear_of_regions": None if abs(d - margin) < NEAR_MARGIN else d >= margin,
            "camera_agrees_with_kinematics": cal is not None and self.shift <= cfg.consistency_tolerance_mm,
            "handles_not_engaged": not self.engaged,
            "handles_present": self.engaged and now - self.heartbeat <= cfg.heartbeat_timeout_s,
            "no_unacknowledged_alarm": not any(a.priority == "high" and not a.acknowledged for a in self.sup.alarms),
        }

    def active_allowed_by_model(self, *, entering: bool) -> bool | None:
        g = self.model_guards(entering=entering)
        values = [g[name] for name in ACTIVE_GUARDS]
        if all(v is not None for v in values):
            return all(values)
        return None if all(v is not False for v in values) else False

    def agree(self, guards: dict, *, entering: bool, model: dict | None = None) -> None:
        """``guards`` match the model (``model``: the model's guards when they were evaluated)."""
        for name, value in (model or self.model_guards(entering=entering)).items():
            if value is not None:
                assert guards[name] is value, (name, value, guards)

    # ------------------------------------------------------------------------------ helpers
    def judged(self, ev: Event, before: Mode, out) -> None:
        """One event handled: the table's verdict, one audit entry, fault left only by reset."""
        ok, after, _ = expected(before, ev, out.guards)
        assert (out.accepted, out.mode, out.previous) == (ok, after, before), (before, ev, out.reason)
        if before is not after:
            event(f"{before} -> {after}")  # coverage, shown by --hypothesis-show-statistics
        assert self.sup.mode is after
        self.expected_entries += 1
        if before is Mode.FAULT and after is not Mode.FAULT:
            assert ev is Event.RESET and out.accepted
        if after is Mode.ACTIVE and before is not Mode.ACTIVE:
            assert self.active_allowed_by_model(entering=True) is not False, self.model_guards(entering=True)
            assert out.guards["distance_mm"] >= CONFIG.margins.enter_mm
            self.changed_since_check = False

    def handled(self, ev: Event, call):
        before = self.sup.mode
        out = call()
        self.judged(ev, before, out)
        return out

    def set_calibration(self, *, age: float, error: float) -> None:
        before = self.sup.mode
        out = self.rig.calibrate(age_s=age, error_mm=error)
        self.cal = (self.rig.clock.t - age, error)
        self.judged(Event.CALIBRATION_ACTIVATED, before, out)
        self.changed_since_check = True

    @initialize(mode=st.sampled_from(list(Mode)))
    def start_in(self, mode):
        """Start in any mode, reached from green standby by the supervisor's own events."""
        n = len(self.sup.audit)
        self.rig.enter(mode)
        self.expected_entries += len(self.sup.audit) - n
        if mode is Mode.TELE_SURGICAL:
            self.engaged, self.heartbeat = True, self.rig.clock.t

    # ----------------------------------------------------------------------------- the clock
    @rule(dt=st.sampled_from([0.005, 0.02, 0.09, 0.11]) | st.floats(0.0, 0.3))
    def advance(self, dt):
        self.rig.clock.advance(dt)
        self.changed_since_check = True

    # -------------------------------------------------------------------------- observations
    @rule(age=st.sampled_from([0.0, 0.05, 0.2]), shift=st.sampled_from([0.0, 1.0, 5.0]))
    def observe(self, age, shift):
        self.rig.observe(shift_mm=UNIT * shift, age_s=age)
        self.pose_time, self.shift = self.rig.clock.t - age, shift
        self.changed_since_check = True

    @rule()
    def lose_tracking(self):
        self.sup.observe_pose(None, self.rig.clock.t)  # the model does not change: the old pose stays

    @rule(distance=st.sampled_from(DISTANCES) | st.floats(-5.0, 40.0))
    def move_region(self, distance):
        self.rig.set_distance(distance)
        self.distance = distance
        self.changed_since_check = True

    @rule(engaged=st.booleans(), age=st.sampled_from([0.0, 0.1, 0.3]))
    def handles(self, engaged, age):
        self.rig.handles(engaged, age_s=age)
        self.engaged, self.heartbeat = engaged, self.rig.clock.t - age
        self.changed_since_check = True

    @rule(kind=st.sampled_from(["good", "old", "inaccurate", "withdrawn"]))
    def calibration(self, kind):
        if kind == "withdrawn":
            before = self.sup.mode
            out = self.sup.set_calibration(None)
            self.cal = None
            self.judged(Event.CALIBRATION_INVALIDATED, before, out)
            self.changed_since_check = True
            return
        age = CONFIG.max_calibration_age_s * 1.5 if kind == "old" else 0.0
        error = CONFIG.max_calibration_error_mm * 2 if kind == "inaccurate" else 0.03
        self.set_calibration(age=age, error=error)

    @rule(knob=st.sampled_from(list(KNOBS)))
    def break_one_guard(self, knob):
        """One guard made false by observations alone (stale pose, region at 5 mm, old or inaccurate
        calibration, 5 mm camera/kinematics disagreement, handles engaged, a high alarm, no heartbeat)."""
        if knob == "old_calibration":
            return self.calibration("old")
        if knob == "calibration_error":
            return self.calibration("inaccurate")
        if knob == "near_region":
            return self.move_region(CONFIG.margins.exit_mm / 2)
        if knob == "inconsistent":
            return self.observe(0.0, CONFIG.consistency_tolerance_mm * 2.5)
        self.rig.break_guard(knob)  # stale_pose, handles_engaged, alarm, heartbeat_lost
        now = self.rig.clock.t
        if knob == "handles_engaged":
            self.engaged, self.heartbeat = True, now
        elif knob == "heartbeat_lost":
            self.heartbeat = now - CONFIG.heartbeat_timeout_s * 2
        elif knob == "stale_pose":
            self.heartbeat = now  # break_guard refreshes the heartbeat
        self.changed_since_check = True

    @rule(distance=st.sampled_from([12.0, 15.0, 20.1, 35.0, 100.0]))
    def all_green(self, distance):
        """Fresh pose and joints, a good calibration, handles released, alarms acknowledged: so that
        random walks reach active often (otherwise one of a dozen conditions is nearly always off).
        The region may be left between the margins: enough to stay active, not to enter it."""
        self.observe(0.0, 0.0)
        self.move_region(distance)
        self.handles(False, 0.0)
        self.set_calibration(age=0.0, error=0.03)
        self.handled(Event.ALARM_ACKNOWLEDGED, self.sup.acknowledge_alarms)

    # -------------------------------------------------------------------------------- events
    @rule()
    def request_active(self):
        out = self.handled(Event.REQUEST_ACTIVE, lambda: self.sup.request("active"))
        if out.previous in (Mode.STANDBY, Mode.TELE_SURGICAL):  # guarded transitions into active
            allowed = self.active_allowed_by_model(entering=True)
            if allowed is not None:
                assert out.accepted is allowed, (self.model_guards(entering=True), out.reason)

    @rule(goal=st.sampled_from(TARGETS))  # ("target" is reserved by hypothesis)
    def request(self, goal):
        before = self.sup.mode
        out = self.sup.request(goal)
        if goal in ("fault", "bogus"):
            assert not out.accepted and self.sup.mode is before
            self.expected_entries += 1
        else:
            self.judged(Event(f"request_{goal}"), before, out)
            self.agree(out.guards, entering=before is not Mode.ACTIVE)

    @rule()
    def estop(self):
        out = self.handled(Event.ESTOP, self.sup.estop)
        assert out.mode is Mode.FAULT and self.sup.mode is Mode.FAULT
        assert self.sup.alarms[-1].name == "estop" or out.previous is Mode.FAULT

    @rule()
    def takeover(self):
        before = self.sup.mode
        out = self.handled(Event.TAKEOVER, self.sup.takeover)
        assert self.sup.mode is (Mode.FAULT if before is Mode.FAULT else Mode.TELE_SURGICAL)
        assert out.accepted is (before is not Mode.FAULT)

    @rule()
    def reset(self):
        before = self.sup.mode
        self.handled(Event.RESET, self.sup.reset)
        assert self.sup.mode is (Mode.STANDBY if before is Mode.FAULT else before)

    @rule()
    def acknowledge(self):
        self.handled(Event.ALARM_ACKNOWLEDGED, self.sup.acknowledge_alarms)
        assert self.sup.status()["alarms"] == []

    @rule(ev=st.sampled_from(list(Event)))
    def fire(self, ev):
        self.handled(ev, lambda: self.sup.handle(ev))

    @rule(dt=st.sampled_from([0.01, 0.05, 0.12]))
    def tick_later(self, dt):
        """The service's loop: time passes, then the periodic tick."""
        self.advance(dt)
        self.tick()

    @rule()
    def tick(self):
        before = self.sup.mode
        model = self.model_guards(entering=False)  # a tick judges every edge on one snapshot, taken first
        outs = self.sup.tick()
        self.expected_entries += len(outs)
        for k, o in enumerate(outs):
            assert o.previous is (outs[k - 1].mode if k else before)
            self.agree(o.guards, entering=False, model=model)
        if outs and outs[-1].mode is not before:
            event(f"{before} -> {outs[-1].mode} (tick)")
        if before is Mode.FAULT:
            assert self.sup.mode is Mode.FAULT
        # Within one tick: if any guard of active fails now, the tick has left active.
        if self.sup.mode is Mode.ACTIVE:
            assert self.active_allowed_by_model(entering=False) is not False, self.model_guards(entering=False)
        if before is Mode.TELE_SURGICAL and self.model_guards(entering=False)["handles_present"] is False:
            assert self.sup.mode is Mode.STANDBY
        self.changed_since_check = False

    # ---------------------------------------------------------------------------- invariants
    @invariant()
    def guard_values_agree_with_the_model(self):
        for entering in (True, False):
            self.agree(self.sup.guard_values(entering=entering), entering=entering)

    @invariant()
    def active_only_with_its_guards(self):
        if self.sup.mode is Mode.ACTIVE and not self.changed_since_check:
            g = self.model_guards(entering=False)
            assert g["calibration_in_force"] and g["tracking_fresh"] and g["clear_of_regions"] is not False, g
            assert self.active_allowed_by_model(entering=False) is not False, g

    @invariant()
    def one_audit_entry_per_event(self):
        assert len(self.sup.audit) == self.expected_entries

    @invariant()
    def audit_chain_replays_the_modes(self):
        entries = self.sup.audit.entries()
        assert entries[-1]["to"] == self.sup.mode.value
        if len(entries) > 1:
            assert entries[-1]["from"] == entries[-2]["to"]

    def teardown(self):
        entries = self.sup.audit.entries()
        v = self.sup.audit.verify()
        assert v.ok, v
        assert [e["seq"] for e in entries] == list(range(len(entries)))
        for a, b in itertools.pairwise(entries):
            assert b["from"] == a["to"]


SupervisorMachine.TestCase.settings = settings(max_examples=50, stateful_step_count=30, deadline=None)
TestSupervisorStateful = SupervisorMachine.TestCase
