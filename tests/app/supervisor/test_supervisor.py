"""The safety supervisor: guards one by one, their values, alarms, ticks, e-stop, takeover, requests.

Also home of :class:`Rig`, the fully green supervisor the other files of this folder import
(``from .test_supervisor import Rig``):

- the shipped robot with the seed's identified ``T_a``, ``T_b`` (Table 1), serial arm at
  ``Q_SERIAL`` (within limits), triglide at ``P_PARALLEL`` = [30, 30, 30] mm (mid-stroke);
- the tracked pose ``T = robot.forward(q, p, T_a, T_b)``, so camera and kinematics agree exactly
  (consistency error 0 mm);
- one forbidden sphere (r = 20 mm) ``clear_mm`` from the tool along +x of the camera frame;
- a calibration in force activated now with error 0.03 mm; handles reporting "not engaged";
- an injected clock (``FakeClock``), also behind the wall clock the audit stamps.

Every guard can be made false on its own (``Rig.break_guard``); the tolerances used are the
configuration's, and every boundary is probed on both sides by more than float rounding.
"""

from __future__ import annotations

import math
from datetime import datetime

import numpy as np
import pytest

from app.supervisor import CalibrationInForce, Margins, Sphere, Supervisor, SupervisorConfig
from app.supervisor.supervisor import HIGH_PRIORITY_ALARMS, Alarm
from app.supervisor.table import ACTIVE_GUARDS, TABLE, Event, Mode
from calib_core.formats import default_robot
from calib_core.se3 import exp_se3
from calib_core.simulate import TABLE1_IDENTIFIED_XI_A, TABLE1_IDENTIFIED_XI_B

Q_SERIAL = np.array([0.1, 0.5, -0.5, 0.2, 0.0])  # rad, within every joint limit
P_PARALLEL = np.array([30.0, 30.0, 30.0])  # mm, mid-stroke of [0, 60]
T0 = 1000.0  # the fake clock's start (s)
WALL0 = 1_765_000_000.0  # the fake wall clock at T0 (2025-12-06)
RADIUS = 20.0  # mm, the forbidden sphere
UNIT = np.array([1.0, 0.0, 0.0])  # where the sphere sits, seen from the tool
REQUEST_TARGETS = ("standby", "calibrating", "active", "tele_surgical")

_ROBOT = default_robot()
_T_A = exp_se3(TABLE1_IDENTIFIED_XI_A)
_T_B = exp_se3(TABLE1_IDENTIFIED_XI_B)

# Ways to make exactly one guard false (``Rig.break_guard``) and the guards they falsify.
KNOBS = {
    "stale_pose": {"tracking_fresh"},
    "near_region": {"clear_of_regions"},
    "old_calibration": {"calibration_in_force"},
    "calibration_error": {"calibration_in_force"},
    "inconsistent": {"camera_agrees_with_kinematics"},
    "handles_engaged": {"handles_not_engaged"},
    "alarm": {"no_unacknowledged_alarm"},
    "heartbeat_lost": set(),  # only matters where handles are engaged: handles_present
}


class FakeClock:
    def __init__(self, t: float = T0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


class Rig:
    """A supervisor with every guard true, in standby, and knobs to change what it observes."""

    def __init__(
        self, config: SupervisorConfig | None = None, *, clear_mm: float = 100.0, cls=Supervisor, clock=None, **kw
    ):
        self.robot, self.T_a, self.T_b = _ROBOT, _T_A, _T_B
        self.clock = clock or FakeClock()  # anything callable with a ``t`` attribute (the time now)
        self.config = config or SupervisorConfig()
        self.T = self.robot.forward(Q_SERIAL, P_PARALLEL, self.T_a, self.T_b)
        self.tool = self.T[:3, :3] @ np.asarray(self.config.tool_offset_mm) + self.T[:3, 3]
        self.engaged = False
        self.sup = cls(
            self.config,
            robot=self.robot,
            regions=[self.sphere_at(clear_mm)],
            clock=self.clock,
            wall_clock=lambda: WALL0 + (self.clock.t - T0),
            **kw,
        )
        self.observe()
        self.calibrate()
        self.handles(False)

    # ---------------------------------------------------------------------------- observations
    def sphere_at(self, distance_mm: float, name: str = "obstacle") -> Sphere:
        """A sphere whose surface is ``distance_mm`` from the tool (negative: the tool is inside)."""
        return Sphere(self.tool + UNIT * (RADIUS + distance_mm), RADIUS, name)

    def set_distance(self, distance_mm: float) -> None:
        self.sup.set_regions([self.sphere_at(distance_mm)])

    def calibrate(self, *, error_mm: float = 0.03, age_s: float = 0.0, id: str = "c1"):
        cal = CalibrationInForce(self.T_a, self.T_b, activated_at=self.clock.t - age_s, error_mm=error_mm, id=id)
        return self.sup.set_calibration(cal)

    def observe(self, *, shift_mm=(0.0, 0.0, 0.0), age_s: float = 0.0) -> None:
        """Joint readings and a tracked pose taken ``age_s`` ago, the pose shifted by ``shift_mm``."""
        T = self.T.copy()
        T[:3, 3] += np.asarray(shift_mm, dtype=float)
        self.sup.observe_joints(Q_SERIAL, P_PARALLEL)
        self.sup.observe_pose(T, self.clock.t - age_s)

    def handles(self, engaged: bool, *, age_s: float = 0.0) -> None:
        self.engaged = engaged
        self.sup.observe_handles(engaged, self.clock.t - age_s)

    def raise_high_alarm(self) -> None:
        self.sup.alarms.append(Alarm("consistency_fault", "high", self.clock.t, "raised by the test"))

    # ----------------------------------------------------------------------------------- modes
    def enter(self, mode: Mode | str) -> Rig:
        """From green standby into ``mode`` by the supervisor's own events (asserted)."""
        mode = Mode(mode)
        if mode is Mode.ACTIVE:
            self.sup.request("active")
        elif mode is Mode.CALIBRATING:
            self.sup.request("calibrating")
        elif mode is Mode.TELE_SURGICAL:
            self.handles(True)
            self.sup.takeover()
        elif mode is Mode.FAULT:
            self.sup.estop()
            self.sup.acknowledge_alarms()  # fault with every guard green again
        assert self.sup.mode is mode, self.sup.status()
        return self

    def break_guard(self, knob: str) -> None:
        """Make the guards of ``KNOBS[knob]`` false (only those), by observations alone: no mode change."""
        cfg = self.config
        if knob == "stale_pose":
            self.clock.advance(cfg.max_pose_age_s * 1.5)
            self.handles(self.engaged)  # keep the heartbeat fresh
        elif knob == "near_region":
            self.set_distance(cfg.margins.exit_mm / 2)
        elif knob == "old_calibration":
            self.calibrate(age_s=cfg.max_calibration_age_s * 1.01)
        elif knob == "calibration_error":
            self.calibrate(error_mm=cfg.max_calibration_error_mm * 1.2)
        elif knob == "inconsistent":
            self.observe(shift_mm=UNIT * cfg.consistency_tolerance_mm * 2.5)  # 5 mm with the default 2 mm
        elif knob == "handles_engaged":
            self.handles(True)
        elif knob == "alarm":
            self.raise_high_alarm()
        elif knob == "heartbeat_lost":
            self.handles(self.engaged, age_s=cfg.heartbeat_timeout_s * 2)
        else:
            raise ValueError(knob)

    def intended_guards(self, mode: Mode, knob: str | None) -> dict[str, bool]:
        """What every guard must be after ``enter(mode)`` and ``break_guard(knob)``: the test's own model."""
        engaged = mode is Mode.TELE_SURGICAL or knob == "handles_engaged"
        g = {name: True for name in ACTIVE_GUARDS}
        for name in KNOBS.get(knob, ()):
            g[name] = False
        g["handles_not_engaged"] = not engaged
        g["handles_present"] = engaged and knob != "heartbeat_lost"
        return g


def expected(before: Mode, event: Event, guards: dict) -> tuple[bool, Mode, list[str]]:
    """The table's verdict for ``event`` in ``before`` with ``guards``: (accepted, after, failed guards)."""
    rule = TABLE[before, event]
    failed = [g for g in rule.guards if not guards[g]]
    if rule.kind == "reject":
        return False, before, failed
    if rule.kind == "transition":
        return (not failed), (before if failed else rule.target), failed
    if failed and rule.on_guard_failure is not None:
        return True, rule.on_guard_failure, failed
    return True, before, failed


# ===================================================================================== green


def test_the_green_rig_has_every_guard_true_with_the_actual_values():
    rig = Rig()
    g = rig.sup.guard_values(entering=True)
    for name in (*ACTIVE_GUARDS, "handles_not_engaged"):
        assert g[name] is True, name
    assert g["pose_age_s"] == 0.0
    assert g["calibration_age_s"] == 0.0
    assert g["calibration_error_mm"] == 0.03
    assert g["distance_mm"] == pytest.approx(100.0, abs=1e-9)
    assert g["nearest_region"] == "obstacle"
    assert g["risk"] == "low"
    assert g["clearance_margin_mm"] == rig.config.margins.enter_mm
    assert g["consistency_error_mm"] == pytest.approx(0.0, abs=1e-9)
    assert g["handles_present"] is False  # reporting, but not engaged
    assert rig.sup.status()["allowed"] == ["calibrating", "active"]


def test_a_new_supervisor_starts_in_standby_and_green_request_enters_active():
    rig = Rig()
    assert rig.sup.mode is Mode.STANDBY
    out = rig.sup.request("active", actor="ui", reason="start")
    assert out.accepted and out.mode is Mode.ACTIVE and out.previous is Mode.STANDBY
    assert rig.sup.status()["mode"] == "active"
    assert "start" in out.reason


def test_without_any_observation_nothing_can_be_entered():
    clock = FakeClock()
    sup = Supervisor(SupervisorConfig(), robot=_ROBOT, clock=clock, wall_clock=clock)
    g = sup.guard_values(entering=True)
    for name in ("calibration_in_force", "tracking_fresh", "clear_of_regions", "camera_agrees_with_kinematics"):
        assert g[name] is False, name
    assert sup.request("active").accepted is False
    assert sup.request("calibrating").accepted is False
    assert sup.mode is Mode.STANDBY


# =========================================================================== guards, one by one


@pytest.mark.parametrize("knob", [k for k, v in KNOBS.items() if v])
def test_each_guard_alone_refuses_entering_active_and_names_itself(knob):
    rig = Rig()
    rig.break_guard(knob)
    g = rig.sup.guard_values(entering=True)
    intended = rig.intended_guards(Mode.STANDBY, knob)
    assert {n: g[n] for n in intended} == intended
    assert "active" not in rig.sup.status()["allowed"]
    out = rig.sup.request("active")
    assert not out.accepted and rig.sup.mode is Mode.STANDBY
    for name in KNOBS[knob]:
        assert name in out.reason
    assert set(ACTIVE_GUARDS) - KNOBS[knob] == {n for n in ACTIVE_GUARDS if n not in out.reason}


@pytest.mark.parametrize("knob", [k for k, v in KNOBS.items() if v])
def test_each_guard_failing_in_active_leaves_it_on_the_next_tick_with_an_alarm(knob):
    rig = Rig().enter(Mode.ACTIVE)
    rig.sup.tick()  # first tick records freshness and risk; still active
    assert rig.sup.mode is Mode.ACTIVE
    rig.break_guard(knob)
    n_alarms = len(rig.sup.alarms)  # after the knob: "alarm" injects one itself
    assert rig.sup.mode is Mode.ACTIVE  # observations alone do not move the mode ...
    outs = rig.sup.tick()  # ... the next tick does
    assert rig.sup.mode is Mode.STANDBY
    assert [o.mode for o in outs][-1] is Mode.STANDBY
    new = [a.name for a in rig.sup.alarms[n_alarms:]]
    # Stale tracking has its own event (medium alarm); every other lost guard is "guard_lost" (high).
    assert new == (["tracking_stale"] if knob == "stale_pose" else ["guard_lost"])
    leaving = [o for o in outs if o.previous is Mode.ACTIVE and o.mode is Mode.STANDBY]
    assert len(leaving) == 1 and "the robot holds" in leaving[0].reason
    entry = rig.sup.audit.entries()[-1]
    assert (entry["from"], entry["to"], entry["accepted"]) == ("active", "standby", True)


def test_alarm_priorities():
    high = {"estop", "robot_fault", "consistency_fault", "calibration_invalidated", "guard_lost"}
    assert high == HIGH_PRIORITY_ALARMS
    rig = Rig().enter(Mode.ACTIVE)
    rig.break_guard("near_region")
    rig.sup.tick()
    assert rig.sup.alarms[-1].priority == "high"
    assert rig.sup.status()["alarms"][-1]["name"] == "guard_lost"
    # A high alarm blocks active even after the cause is gone, until acknowledged.
    rig.set_distance(100.0)
    assert not rig.sup.request("active").accepted
    out = rig.sup.acknowledge_alarms(actor="nurse")
    assert out.accepted and rig.sup.status()["alarms"] == []
    assert rig.sup.request("active").accepted


def test_a_medium_alarm_does_not_block_active():
    rig = Rig().enter(Mode.ACTIVE)
    rig.break_guard("stale_pose")
    rig.sup.tick()
    assert rig.sup.alarms[-1].name == "tracking_stale" and rig.sup.alarms[-1].priority == "medium"
    rig.observe()
    assert rig.sup.request("active").accepted


# ------------------------------------------------------------------------------- thresholds
# Each threshold probed just inside and just outside, by 1 % or 1 ms — far above float rounding,
# far below anything that would hide an off-by-a-unit error.


@pytest.mark.parametrize(("age_s", "fresh"), [(0.0, True), (0.099, True), (0.101, False), (1.0, False)])
def test_pose_age_limit(age_s, fresh):
    rig = Rig(SupervisorConfig(max_pose_age_s=0.1))
    rig.observe(age_s=age_s)
    g = rig.sup.guard_values(entering=True)
    assert g["pose_age_s"] == pytest.approx(age_s, abs=1e-9)
    assert g["tracking_fresh"] is fresh
    assert rig.sup.request("active").accepted is fresh


def test_pose_age_is_measured_on_the_injected_clock():
    rig = Rig(SupervisorConfig(max_pose_age_s=0.05)).enter(Mode.ACTIVE)
    rig.sup.tick()
    rig.clock.advance(0.049)
    assert rig.sup.tick() == [] and rig.sup.mode is Mode.ACTIVE
    rig.clock.advance(0.002)
    rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY


def test_a_lost_track_keeps_the_old_pose_which_then_goes_stale():
    rig = Rig().enter(Mode.ACTIVE)
    rig.sup.tick()
    rig.sup.observe_pose(None, rig.clock.t)  # the tracker lost the board
    assert rig.sup.guard_values(entering=False)["pose_age_s"] == 0.0
    rig.clock.advance(0.2)
    rig.handles(False)
    rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY


@pytest.mark.parametrize(("age_factor", "ok"), [(0.99, True), (1.01, False)])
def test_calibration_age_limit(age_factor, ok):
    cfg = SupervisorConfig(max_calibration_age_s=3600.0)
    rig = Rig(cfg)
    rig.calibrate(age_s=3600.0 * age_factor)
    g = rig.sup.guard_values(entering=True)
    assert g["calibration_age_s"] == pytest.approx(3600.0 * age_factor)
    assert g["calibration_in_force"] is ok
    assert rig.sup.request("active").accepted is ok


def test_a_calibration_ageing_out_while_active_leaves_active():
    rig = Rig(SupervisorConfig(max_calibration_age_s=10.0)).enter(Mode.ACTIVE)
    for _ in range(9):  # 9 s: the pose and heartbeat are refreshed every second
        rig.clock.advance(1.0)
        rig.observe()
        rig.sup.tick()
        assert rig.sup.mode is Mode.ACTIVE
    rig.clock.advance(1.5)
    rig.observe()
    rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY
    assert rig.sup.audit.entries()[-1]["guards"]["calibration_age_s"] == pytest.approx(10.5)


@pytest.mark.parametrize(("error_mm", "ok"), [(0.0, True), (0.495, True), (0.505, False), (3.0, False)])
def test_calibration_error_limit(error_mm, ok):
    rig = Rig(SupervisorConfig(max_calibration_error_mm=0.5))
    rig.calibrate(error_mm=error_mm)
    assert rig.sup.guard_values(entering=True)["calibration_in_force"] is ok
    assert rig.sup.request("active").accepted is ok


def test_withdrawing_the_calibration_leaves_active_with_a_high_alarm():
    rig = Rig().enter(Mode.ACTIVE)
    out = rig.sup.set_calibration(None, actor="engineer")
    assert out.accepted and out.mode is Mode.STANDBY
    assert rig.sup.alarms[-1].name == "calibration_invalidated" and rig.sup.alarms[-1].priority == "high"
    g = rig.sup.guard_values(entering=True)
    assert g["calibration_in_force"] is False and g["calibration_age_s"] is None
    assert g["consistency_error_mm"] is None and g["camera_agrees_with_kinematics"] is False
    rig.sup.acknowledge_alarms()
    assert not rig.sup.request("active").accepted


@pytest.mark.parametrize(("shift_mm", "ok"), [(0.0, True), (1.98, True), (2.02, False), (5.0, False)])
def test_camera_and_kinematics_must_agree_within_the_tolerance(shift_mm, ok):
    rig = Rig(SupervisorConfig(consistency_tolerance_mm=2.0))
    direction = np.array([1.0, -2.0, 2.0]) / 3.0  # a unit vector off the axes
    rig.observe(shift_mm=direction * shift_mm)
    g = rig.sup.guard_values(entering=True)
    assert g["consistency_error_mm"] == pytest.approx(shift_mm, abs=1e-6)
    assert g["camera_agrees_with_kinematics"] is ok
    assert rig.sup.request("active").accepted is ok


def test_consistency_uses_the_calibration_in_force():
    # The same joints and pose, but a calibration whose T_b is 3 mm off: the prediction disagrees.
    rig = Rig()
    T_b = rig.T_b.copy()
    T_b[:3, 3] += [3.0, 0.0, 0.0]
    rig.sup.set_calibration(CalibrationInForce(rig.T_a, T_b, rig.clock.t, 0.03, "shifted"))
    assert rig.sup.guard_values(entering=True)["consistency_error_mm"] > 2.0
    assert not rig.sup.request("active").accepted


def test_a_moving_arm_is_judged_against_the_joints_of_the_frames_capture_time():
    # The arm moves at 1 rad/s in its shoulder; the camera's pose comes 63 ms after its capture.
    # Against the joints now it would be ~30 mm off; against those of its capture time, exact.
    rig = Rig()
    t0 = rig.clock.t
    for k in range(10):
        rig.clock.advance(0.02)
        q = Q_SERIAL + np.array([0.0, 1.0, 0.0, 0.0, 0.0]) * (rig.clock.t - t0)
        rig.sup.observe_joints(q, P_PARALLEL)
    captured = rig.clock.t - 0.063  # between two readings: the joints there are interpolated
    q_then = Q_SERIAL + np.array([0.0, 1.0, 0.0, 0.0, 0.0]) * (captured - t0)
    rig.sup.observe_pose(rig.robot.forward(q_then, P_PARALLEL, rig.T_a, rig.T_b), captured)
    g = rig.sup.guard_values(entering=True)
    assert g["consistency_error_mm"] == pytest.approx(0.0, abs=1e-6)
    # The same pose stamped now (a frame that is really that old) is the motion's distance off.
    rig.sup.observe_pose(rig.robot.forward(q_then, P_PARALLEL, rig.T_a, rig.T_b), rig.clock.t)
    assert rig.sup.guard_values(entering=True)["consistency_error_mm"] > 10.0


def test_joint_readings_off_limits_are_inconsistent():
    rig = Rig()
    rig.sup.observe_joints(Q_SERIAL, [30.0, 30.0, 90.0])  # off the triglide's stroke
    g = rig.sup.guard_values(entering=True)
    assert g["consistency_error_mm"] == math.inf and g["camera_agrees_with_kinematics"] is False


def test_the_tool_offset_is_the_point_kept_clear():
    # The platform origin is 100 mm from the sphere but the tool tip, 90 mm along +x of the
    # platform frame (within 13° of the camera's x), is ~18 mm from it: under the enter margin.
    cfg = SupervisorConfig(tool_offset_mm=(90.0, 0.0, 0.0))
    rig = Rig(cfg)
    tool = rig.sup.tool_position()
    assert np.allclose(tool, rig.T[:3, :3] @ [90.0, 0, 0] + rig.T[:3, 3])
    rig.sup.set_regions([Sphere(rig.T[:3, 3] + UNIT * (RADIUS + 100.0), RADIUS)])
    d = rig.sup.guard_values(entering=True)["distance_mm"]
    assert d == pytest.approx(np.linalg.norm(tool - (rig.T[:3, 3] + UNIT * 120.0)) - RADIUS)
    assert d < 20.0 and not rig.sup.request("active").accepted


def test_no_regions_means_clear():
    rig = Rig()
    rig.sup.set_regions([])
    g = rig.sup.guard_values(entering=True)
    assert g["distance_mm"] == math.inf and g["clear_of_regions"] and g["risk"] == "low"
    assert rig.sup.request("active").accepted


@pytest.mark.parametrize("distance_mm", [-5.0, 0.0, 9.9])
def test_inside_or_touching_a_region_is_never_clear(distance_mm):
    rig = Rig()
    rig.set_distance(distance_mm)
    g = rig.sup.guard_values(entering=False)
    assert g["distance_mm"] == pytest.approx(distance_mm, abs=1e-9)
    assert g["clear_of_regions"] is False and g["risk"] == "high"


def test_numpy_scalars_from_a_computation_do_not_break_the_supervisor():
    """A calibration's error is a computed mean: numpy hands it over as ``np.float64``.

    ``np.float64 <= float`` is an ``np.bool_``, which the audit's JSON cannot encode; the event
    must still be judged, applied and logged.
    """
    rig = Rig()
    cal = CalibrationInForce(rig.T_a, rig.T_b, np.float64(rig.clock.t), np.float64(0.03), "numpy")
    n = len(rig.sup.audit)
    rig.sup.set_calibration(cal)
    assert len(rig.sup.audit) == n + 1
    out = rig.sup.request("active")
    assert out.accepted and rig.sup.mode is Mode.ACTIVE
    assert rig.sup.audit.entries()[-1]["to"] == "active"
    assert rig.sup.estop().mode is Mode.FAULT
    assert rig.sup.audit.entries()[-1]["event"] == "estop"
    assert rig.sup.audit.verify().ok


# ===================================================================== hysteresis at a region


def test_hysteresis_leave_below_exit_reenter_only_beyond_enter():
    """Approach a sphere in 0.5 mm steps with a tick each, then retreat, requesting active at every step.

    Distances are on the grid 40.25, 39.75, … so that no step lands exactly on a margin: the
    first step under exit (10) is 9.75 and the first at or beyond enter (20) on the way back is 20.25.
    """
    margins = Margins(enter_mm=20.0, exit_mm=10.0)
    rig = Rig(SupervisorConfig(margins=margins), clear_mm=40.25).enter(Mode.ACTIVE)
    approach = np.arange(40.25, 0.0, -0.5)
    modes = []
    for d in approach:
        rig.clock.advance(0.01)
        rig.observe()
        rig.set_distance(d)
        rig.sup.tick()
        modes.append((d, rig.sup.mode))
    left = [d for d, m in modes if m is Mode.STANDBY]
    assert left[0] == 9.75 and all(m is Mode.ACTIVE for d, m in modes if d >= 10.0)
    assert all(m is Mode.STANDBY for d, m in modes if d < 10.0)
    rig.sup.acknowledge_alarms()
    retreat = []
    for d in approach[::-1]:
        rig.clock.advance(0.01)
        rig.observe()
        rig.set_distance(d)
        rig.sup.tick()
        out = rig.sup.request("active")
        retreat.append((d, out.accepted))
        if out.accepted:
            break
    assert retreat[-1] == (20.25, True)
    assert not any(acc for d, acc in retreat[:-1])
    assert all(d < 20.0 for d, _ in retreat[:-1])


@pytest.mark.parametrize("seed", range(2))
def test_no_chatter_with_noise_even_when_the_operator_keeps_requesting_active(seed):
    """Sweep in and out with ±0.2 mm uniform noise on the distance (a jittery tracker), several noisy
    ticks per 0.5 mm step (3 here), and a request for active after every tick. Without hysteresis the mode
    would flip at every noisy sample near 10 mm; with it, it changes exactly once per crossing:
    out of active once on the way in (near the exit margin), back in once on the way out (near the
    enter margin). Noise (0.2) < half the gap (5 mm), so every change is attributable to one margin.
    """
    rng = np.random.default_rng(seed)
    rig = Rig(SupervisorConfig(margins=Margins(20.0, 10.0)), clear_mm=40.0).enter(Mode.ACTIVE)
    path = np.concatenate([np.arange(40.0, 0.0, -0.5), np.arange(0.0, 40.5, 0.5)])
    changes = []
    last = rig.sup.mode
    for d in path:
        for _ in range(3):
            noisy = d + rng.uniform(-0.2, 0.2)
            rig.clock.advance(0.005)
            rig.observe()
            rig.set_distance(noisy)
            rig.sup.tick()
            rig.sup.acknowledge_alarms()
            rig.sup.request("active")
            if rig.sup.mode is not last:
                changes.append((last, rig.sup.mode, noisy))
                last = rig.sup.mode
    assert [(a, b) for a, b, _ in changes] == [(Mode.ACTIVE, Mode.STANDBY), (Mode.STANDBY, Mode.ACTIVE)]
    (_, _, out_at), (_, _, in_at) = changes
    assert out_at < 10.0 and in_at >= 20.0


def test_hysteresis_with_the_tool_really_moving_on_the_triglide():
    """The same crossing, but the triglide moves the tool (joints and pose observed together, so
    camera and kinematics keep agreeing) toward a fixed sphere: left exactly at the first sample
    whose measured distance is under the exit margin."""
    rig = Rig()
    start = rig.robot.tool_in_camera(Q_SERIAL, P_PARALLEL, rig.T_a, rig.T_b)
    end = rig.robot.tool_in_camera(Q_SERIAL, [60.0, 60.0, 60.0], rig.T_a, rig.T_b)  # ~31 mm away
    u = (end - start) / np.linalg.norm(end - start)
    sphere = Sphere(end + u * (15.0 + 2.0), 15.0)  # its surface 2 mm beyond the end of the stroke
    rig.sup.set_regions([sphere])
    assert sphere.distance(start) > 30.0
    rig.sup.request("active")
    assert rig.sup.mode is Mode.ACTIVE
    seen = []
    for s in np.linspace(30.0, 60.0, 121):
        p = np.array([s, s, s])
        T = rig.robot.forward(Q_SERIAL, p, rig.T_a, rig.T_b)
        rig.clock.advance(0.01)
        rig.sup.observe_joints(Q_SERIAL, p)
        rig.sup.observe_pose(T, rig.clock.t)
        rig.sup.tick()
        seen.append((sphere.distance(T[:3, 3]), rig.sup.mode))
    first_out = next(i for i, (_, m) in enumerate(seen) if m is Mode.STANDBY)
    assert seen[first_out][0] < 10.0 <= seen[first_out - 1][0]
    assert all(m is Mode.STANDBY for _, m in seen[first_out:])


# ========================================================================= e-stop, fault, reset


@pytest.mark.parametrize("mode", list(Mode))
def test_estop_latches_fault_from_every_mode(mode):
    rig = Rig().enter(mode)
    out = rig.sup.estop(actor="nurse", reason="button")
    assert out.accepted and out.mode is Mode.FAULT and rig.sup.mode is Mode.FAULT
    if mode is not Mode.FAULT:
        assert rig.sup.alarms[-1].name == "estop" and rig.sup.alarms[-1].priority == "high"
    # Nothing but reset leaves fault.
    for target in (*REQUEST_TARGETS, "fault"):
        assert not rig.sup.request(target).accepted
    assert not rig.sup.takeover().accepted
    rig.sup.tick()
    for ev in Event:
        if ev is not Event.RESET:
            assert rig.sup.handle(ev).mode is Mode.FAULT, ev
    assert rig.sup.mode is Mode.FAULT
    out = rig.sup.reset(actor="engineer")
    assert out.accepted and out.mode is Mode.STANDBY


def test_after_estop_and_reset_active_needs_the_alarm_acknowledged():
    rig = Rig().enter(Mode.ACTIVE)
    rig.sup.estop()
    rig.sup.reset()
    out = rig.sup.request("active")
    assert not out.accepted and "no_unacknowledged_alarm" in out.reason
    assert not rig.sup.request("calibrating").accepted
    rig.sup.acknowledge_alarms()
    assert rig.sup.request("active").accepted


@pytest.mark.parametrize("mode", [m for m in Mode if m is not Mode.FAULT])
def test_reset_is_rejected_outside_fault(mode):
    rig = Rig().enter(mode)
    out = rig.sup.reset()
    assert not out.accepted and rig.sup.mode is mode and "nothing to reset" in out.reason


def test_estop_and_takeover_are_not_delayed_by_computing_guards():
    """They are logged with the guard values of the last evaluation: no guard is computed for them."""
    rig = Rig()
    calls = []
    original = rig.sup.guard_values
    rig.sup.guard_values = lambda **kw: calls.append(kw) or original(**kw)
    rig.sup.takeover()
    rig.sup.estop()
    assert calls == []
    assert rig.sup.audit.entries()[-1]["guards"]["evaluated_at"] == T0


# ================================================================================ takeover


@pytest.mark.parametrize("mode", [Mode.STANDBY, Mode.CALIBRATING, Mode.ACTIVE, Mode.TELE_SURGICAL])
@pytest.mark.parametrize("knob", [None, *KNOBS])
def test_takeover_wins_from_every_mode_but_fault_whatever_the_guards(mode, knob):
    rig = Rig().enter(mode)
    if knob:
        rig.break_guard(knob)
    out = rig.sup.takeover(actor="surgeon")
    assert out.accepted and out.mode is Mode.TELE_SURGICAL and rig.sup.mode is Mode.TELE_SURGICAL


def test_tele_surgical_keeps_while_the_handles_beat_and_holds_when_they_stop():
    rig = Rig().enter(Mode.TELE_SURGICAL)
    for _ in range(10):
        rig.clock.advance(0.1)
        rig.handles(True)
        rig.sup.tick()
        assert rig.sup.mode is Mode.TELE_SURGICAL
    rig.clock.advance(0.19)  # heartbeat 190 ms old: within 200 ms
    rig.sup.tick()
    assert rig.sup.mode is Mode.TELE_SURGICAL
    rig.clock.advance(0.02)  # 210 ms
    outs = rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY
    assert outs[0].guards["heartbeat_age_s"] == pytest.approx(0.21)
    assert rig.sup.alarms[-1].name == "heartbeat_lost"
    assert rig.sup.audit.entries()[-len(outs)]["event"] == "heartbeat_lost"


@pytest.mark.parametrize("mode", [Mode.CALIBRATING, Mode.ACTIVE, Mode.TELE_SURGICAL])
def test_a_robot_controller_that_reports_a_fault_latches_fault_at_the_next_tick_from_a_moving_mode(mode):
    rig = Rig().enter(mode)
    rig.sup.observe_robot(rig.clock.t, None)
    rig.sup.tick()
    assert rig.sup.mode is mode  # a fresh heartbeat and no fault: nothing happens
    rig.sup.observe_robot(rig.clock.t, "the robot's serial port /dev/ttyUSB0 failed")
    assert rig.sup.mode is mode  # the observation alone does not move the mode ...
    outs = rig.sup.tick()  # ... the next tick does, before any guard is computed
    assert rig.sup.mode is Mode.FAULT and outs[0].mode is Mode.FAULT
    entry = [e for e in rig.sup.audit.entries() if e["event"] == "robot_fault"][-1]
    assert (entry["from"], entry["to"], entry["actor"]) == (mode.value, "fault", "supervisor")
    assert entry["reason"] == "robot fault (the robot's serial port /dev/ttyUSB0 failed)"
    assert rig.sup.alarms[-1].name == "robot_fault" and rig.sup.alarms[-1].priority == "high"
    assert rig.sup.takeover().accepted is False  # latched: only reset leaves fault


def test_no_robot_heartbeat_observed_is_not_judged():
    rig = Rig()  # a supervisor on its own (the other tests): no robot reports
    rig.clock.advance(100.0)
    rig.observe()
    rig.handles(False)
    rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY and rig.sup.robot_fault() is None


def test_releasing_the_handles_holds_in_standby_with_an_alarm():
    rig = Rig().enter(Mode.TELE_SURGICAL)
    rig.handles(False)  # still beating, released
    outs = rig.sup.tick()
    assert rig.sup.mode is Mode.STANDBY and outs[0].mode is Mode.STANDBY
    assert rig.sup.alarms[-1].name == "handles_released"
    assert rig.sup.audit.entries()[-len(outs)]["event"] == "handles_released"


def test_request_tele_surgical_needs_the_handles_present():
    rig = Rig()
    assert not rig.sup.request("tele_surgical").accepted  # reporting, not engaged
    rig.handles(True, age_s=0.5)  # engaged, but the heartbeat is old
    assert not rig.sup.request("tele_surgical").accepted
    rig.handles(True)
    assert rig.sup.request("tele_surgical").accepted


def test_active_is_refused_while_the_surgeon_holds_the_handles():
    rig = Rig().enter(Mode.TELE_SURGICAL)
    out = rig.sup.request("active")
    assert not out.accepted and "handles_not_engaged" in out.reason
    rig.handles(False)
    rig.sup.tick()  # released: standby, with a medium alarm
    assert rig.sup.mode is Mode.STANDBY
    assert rig.sup.request("active").accepted


# ================================================================================ requests


@pytest.mark.parametrize("target", ["fault", "FAULT", "Active", "warp", "", "request_active"])
def test_fault_and_unknown_targets_are_rejected_and_logged(target):
    rig = Rig()
    n = len(rig.sup.audit)
    out = rig.sup.request(target, actor="ui")
    assert not out.accepted and rig.sup.mode is Mode.STANDBY
    entries = rig.sup.audit.entries()
    assert len(entries) == n + 1
    e = entries[-1]
    assert e["accepted"] is False and e["actor"] == "ui" and e["from"] == e["to"] == "standby"
    assert repr(target) in e["event"] or target in e["event"]
    assert ("emergency stop" if target == "fault" else "unknown target") in e["reason"]


MODES_AND_KNOBS = [(m, k) for m in Mode for k in (None, *KNOBS, "between_margins")]


@pytest.mark.parametrize(("mode", "knob"), MODES_AND_KNOBS)
def test_allowed_lists_exactly_the_targets_a_request_would_reach(mode, knob):
    def prepared() -> Rig:
        rig = Rig().enter(mode)
        if knob == "between_margins":  # 15 mm: enough to stay active (exit 10), not to enter (20)
            rig.set_distance(15.0)
        elif knob:
            rig.break_guard(knob)
        return rig

    allowed = prepared().sup.status()["allowed"]
    reached = []
    for target in REQUEST_TARGETS:
        rig = prepared()
        out = rig.sup.request(target)
        if out.accepted and out.mode is Mode(target) and out.previous is not Mode(target):
            reached.append(target)
    assert allowed == reached
    assert mode.value not in allowed


def test_requests_follow_the_table_from_every_mode():
    for mode in Mode:
        for target in REQUEST_TARGETS:
            rig = Rig().enter(mode)
            before = rig.sup.guard_values(entering=mode is not Mode.ACTIVE)
            out = rig.sup.request(target)
            ev = {"standby": Event.REQUEST_STANDBY, "calibrating": Event.REQUEST_CALIBRATING}.get(
                target, Event.REQUEST_ACTIVE if target == "active" else Event.REQUEST_TELE_SURGICAL
            )
            acc, after, _ = expected(mode, ev, before)
            assert (out.accepted, out.mode) == (acc, after), (mode, target, out.reason)


# ==================================================================================== ticks


def test_ticks_log_edges_not_levels():
    rig = Rig().enter(Mode.ACTIVE)
    first = rig.sup.tick()
    assert [o.reason.split(" (")[0] for o in first] == ["tracking is fresh", "risk level re-checked"]
    n = len(rig.sup.audit)
    for _ in range(20):
        rig.clock.advance(0.01)
        rig.observe()
        assert rig.sup.tick() == []
    assert len(rig.sup.audit) == n
    rig.set_distance(15.0)  # low → medium risk: logged, still active (exit margin 10)
    outs = rig.sup.tick()
    assert [o.guards["risk"] for o in outs] == ["medium"] and rig.sup.mode is Mode.ACTIVE
    assert len(rig.sup.audit) == n + 1


def test_stale_tracking_holds_a_calibration_inside_the_mode_until_it_is_fresh_for_several_frames():
    """A late frame pauses the robot's own motion; the procedure goes on by itself once tracking
    is fresh again for ``fresh_frames_to_resume`` frames (one fresh frame is not enough)."""
    rig = Rig().enter(Mode.CALIBRATING)
    stops = []
    rig.sup.add_listener(lambda c: stops.append(c) if not c.motion_permitted else None)
    rig.sup.tick()
    assert rig.sup.motion_permitted
    rig.break_guard("stale_pose")
    rig.sup.tick()
    assert rig.sup.mode is Mode.CALIBRATING and rig.sup.held and not rig.sup.motion_permitted
    assert rig.sup.alarms[-1].name == "tracking_stale" and rig.sup.alarms[-1].priority == "medium"
    assert len(stops) == 1 and stops[0].event is Event.TRACKING_STALE  # the robot is stopped at once
    assert stops[0].hold_reason == rig.sup.hold_reason and stops[0].hold_reason  # the listener sees why
    n = rig.config.fresh_frames_to_resume
    for k in range(n):
        rig.clock.advance(1 / 30)
        rig.observe()  # a fresh frame
        rig.handles(False)
        rig.sup.tick()
        assert rig.sup.held is (k < n - 1), k
    assert rig.sup.mode is Mode.CALIBRATING and rig.sup.motion_permitted
    entries = [(e["event"], e["from"], e["to"]) for e in rig.sup.audit.entries()[-2:]]
    assert entries == [
        ("tracking_stale", "calibrating", "calibrating"),
        ("tracking_fresh", "calibrating", "calibrating"),
    ]


def test_a_hold_ends_with_the_mode():
    rig = Rig().enter(Mode.CALIBRATING)
    rig.sup.tick()
    rig.break_guard("stale_pose")
    rig.sup.tick()
    assert rig.sup.held
    assert rig.sup.request("standby").accepted and not rig.sup.held  # standby: nothing moves anyway
    rig.observe()
    assert rig.sup.request("calibrating").accepted and not rig.sup.held and rig.sup.motion_permitted


def test_motion_is_commanded_only_while_permitted_and_atomically_with_the_events():
    rig = Rig().enter(Mode.CALIBRATING)
    sent = []
    since = rig.sup.since
    assert rig.sup.command_motion(lambda: sent.append("move"), mode=Mode.CALIBRATING, since=since)
    assert not rig.sup.command_motion(lambda: sent.append("wrong mode"), mode=Mode.ACTIVE)
    rig.sup.tick()
    rig.break_guard("stale_pose")
    rig.sup.tick()  # held
    assert not rig.sup.command_motion(lambda: sent.append("held"), mode=Mode.CALIBRATING, since=since)
    assert rig.sup.request("standby").accepted
    rig.observe()
    assert rig.sup.request("calibrating").accepted  # back, but a new entry: an old capture does not go on
    assert not rig.sup.command_motion(lambda: sent.append("old entry"), mode=Mode.CALIBRATING, since=since)
    assert sent == ["move"]
    # The command runs under the event lock: an e-stop from another thread waits for it.
    import threading

    started, release = threading.Event(), threading.Event()

    def slow_command():
        started.set()
        release.wait(5)
        sent.append("slow")

    t = threading.Thread(target=rig.sup.command_motion, args=(slow_command,), kwargs={"mode": Mode.CALIBRATING})
    t.start()
    started.wait(5)
    stopper = threading.Thread(target=rig.sup.estop)
    stopper.start()
    stopper.join(0.2)
    assert stopper.is_alive() and rig.sup.mode is Mode.CALIBRATING  # the e-stop comes after the command ...
    release.set()
    t.join(5)
    stopper.join(5)
    assert rig.sup.mode is Mode.FAULT and sent[-1] == "slow"  # ... and its stop follows it


def test_alarms_of_one_kind_coalesce_into_one_line_with_a_count():
    rig = Rig().enter(Mode.CALIBRATING)
    rig.sup.tick()
    t_first = None
    for k in range(40):  # the measured case: a stale event after nearly every capture
        rig.break_guard("stale_pose")
        rig.sup.tick()
        t_first = t_first or rig.sup.alarms[-1].first_time
        for _ in range(rig.config.fresh_frames_to_resume):
            rig.clock.advance(0.02)
            rig.observe()
            rig.handles(False)
            rig.sup.tick()
        assert rig.sup.motion_permitted, k
    alarms = rig.sup.status()["alarms"]
    assert [(a["name"], a["count"]) for a in alarms] == [("tracking_stale", 40)]
    assert alarms[0]["first_time"] == t_first < alarms[0]["time"]
    rig.sup.estop()
    assert [a["name"] for a in rig.sup.status()["alarms"]] == ["tracking_stale", "estop"]  # latest last
    rig.sup.acknowledge_alarms()
    assert rig.sup.status()["alarms"] == []
    rig.sup.reset()
    rig.observe()
    rig.enter(Mode.CALIBRATING)
    rig.break_guard("stale_pose")
    rig.sup.tick()
    again = rig.sup.status()["alarms"]
    assert [(a["name"], a["count"]) for a in again] == [("tracking_stale", 1)]  # a new one after acknowledging
    assert len(rig.sup.alarms) == 2  # one line per kind: the acknowledged estop and the new stale


def test_ticks_in_standby_never_change_the_mode():
    rig = Rig()
    for knob in KNOBS:
        rig.break_guard(knob)
        rig.sup.tick()
        assert rig.sup.mode is Mode.STANDBY


def test_status_reports_mode_since_reason_and_unacknowledged_alarms():
    rig = Rig()
    rig.clock.advance(0.05)
    rig.observe()
    rig.sup.request("active", reason="ticket 7")
    st = rig.sup.status()
    assert st["mode"] == "active" and st["since"] == pytest.approx(T0 + 0.05)
    assert "ticket 7" in st["reason"] and st["alarms"] == []
    rig.sup.estop()
    st = rig.sup.status()
    assert st["mode"] == "fault" and [a["name"] for a in st["alarms"]] == ["estop"]
    assert st["allowed"] == []


def test_the_audit_time_is_the_wall_clock_iso_8601():
    rig = Rig()
    rig.clock.advance(2.5)
    rig.sup.request("standby")
    e = rig.sup.audit.entries()[-1]
    assert datetime.fromisoformat(e["time"]).timestamp() == pytest.approx(WALL0 + 2.5)
    assert e["clock"] == pytest.approx(T0 + 2.5)


# ========================================================================= transition listeners
def test_listeners_see_every_change_of_mode_before_it_is_audited():
    """What must follow a mode at once (holding the robot on standby and fault) hangs on these."""
    rig = Rig()
    seen: list[tuple] = []
    rig.sup.add_listener(lambda t: seen.append((t.previous, t.mode, t.event, len(rig.sup.audit))))
    rig.enter(Mode.ACTIVE)
    rig.sup.request("active")  # a stay: no transition
    rig.sup.estop(actor="nurse")
    rig.sup.reset()
    assert [s[:3] for s in seen] == [
        (Mode.STANDBY, Mode.ACTIVE, Event.REQUEST_ACTIVE),
        (Mode.ACTIVE, Mode.FAULT, Event.ESTOP),
        (Mode.FAULT, Mode.STANDBY, Event.RESET),
    ]
    audited = [e["event"] for e in rig.sup.audit.entries()]
    for _, _, event, n_before in seen:  # called inside the event, before its entry was appended
        assert audited[n_before] == event.value


def test_a_failing_listener_neither_blocks_the_transition_nor_the_others(caplog):
    rig = Rig()
    calls = []

    def broken(_t):
        raise RuntimeError("listener bug")

    rig.sup.add_listener(broken)
    rig.sup.add_listener(lambda t: calls.append(t.mode))
    out = rig.sup.estop()
    assert out.accepted and rig.sup.mode is Mode.FAULT and calls == [Mode.FAULT]
    assert any("listener" in r.getMessage() and r.exc_info for r in caplog.records)
