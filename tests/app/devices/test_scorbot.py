"""The SCORBOT adapter against the ACL simulator on a pseudo-terminal: real bytes through pyserial.

No timed assertions: every wait is for a condition (generous timeouts); the heartbeat's age is
judged on a driven clock (``FakeClock``) that the test advances itself.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from app.devices.acl_sim import AclSimulator
from app.devices.scorbot import AclTimeout, ScorbotConfig, ScorbotRobot, parse_encoders
from app.supervisor import Supervisor
from app.supervisor.table import Event, Mode
from calib_core.errors import InputError
from calib_core.formats import default_robot

from ...e2e.process.process_support import start_acl_simulator
from ...e2e.process.process_support import wait_until as _wait_until

WAIT_S = 30.0  # for conditions on a shared machine: generous, never a measured duration
ROBOT = default_robot()
CONFIG = ScorbotConfig.load()  # the shipped ER-4u defaults
ROOT = Path(__file__).resolve().parents[3]


def wait_until(predicate, timeout: float = WAIT_S) -> bool:
    return _wait_until(predicate, timeout, 0.02)


class FakeClock:
    def __init__(self, t: float = 1000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def sim():
    s = AclSimulator().start()
    yield s
    s.close()


@pytest.fixture
def robot(sim):
    r = ScorbotRobot(sim.path, ROBOT, CONFIG).start()
    yield r
    r.close()


# --------------------------------------------------------------------------- units
def test_counts_and_joints_convert_both_ways_with_the_wrist_differential():
    # Independently: axis k reads zero + sign · counts_per_unit · value; the wrist's motors 4, 5
    # read pitch + roll and pitch − roll (ER-4u), each times its own counts per rad and sign.
    q = np.array([0.3, 0.5, -0.4, 0.2, -0.1])
    p = np.array([10.0, 25.0, 40.0])
    c = CONFIG.to_counts(q, p)
    s, k = [a.sign for a in CONFIG.serial], [a.counts_per_unit for a in CONFIG.serial]
    expected = [s[0] * k[0] * 0.3, s[1] * k[1] * 0.5, s[2] * k[2] * -0.4, s[3] * k[3] * 0.1, s[4] * k[4] * 0.3]
    expected += [a.sign * a.counts_per_unit * v for a, v in zip(CONFIG.sliders, p, strict=True)]
    np.testing.assert_allclose(c, expected, rtol=1e-12)
    q2, p2 = CONFIG.from_counts(c)
    np.testing.assert_allclose(q2, q, atol=1e-12)
    np.testing.assert_allclose(p2, p, atol=1e-12)


def test_a_config_with_an_axis_twice_is_refused(tmp_path):
    bad = tmp_path / "robot.json"
    text = (ROOT / "app/devices/scorbot_er4u.json").read_text().replace('"axis": 8', '"axis": 7')
    bad.write_text(text)
    with pytest.raises(InputError, match=r"axes 1\.\.8"):
        ScorbotConfig.load(bad)


def test_the_encoders_read_over_the_wire_are_converted_to_rad_and_mm(sim, robot):
    counts = np.array([8079, -6474, 3237, 3667, 0, 1500, 2500, 3500], float)
    sim._counts[:] = counts  # the controller's encoders, as a homed arm would have them
    assert wait_until(lambda: np.allclose(robot.config.to_counts(*robot.joints()), counts))
    q, p = robot.joints()
    # 8079 counts at 8079 counts/rad = 1 rad; −6474 at sign −1 = +1 rad; 3237 at −1: −0.5 rad; the
    # wrist's 3667 and 0 are pitch + roll = 1, pitch − roll = 0: pitch 0.5, roll 0.5 rad.
    np.testing.assert_allclose(q, [1.0, 1.0, -0.5, 0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(p, [15.0, 25.0, 35.0], atol=1e-12)  # 100 counts/mm
    answer = b" 1:  5  2: -6  3: 7  4: 8  5: 9  6: 10  7: 11  8: 12"
    assert parse_encoders(answer).tolist() == [5, -6, 7, 8, 9, 10, 11, 12]


# --------------------------------------------------------------------------- motion
def test_a_move_reaches_its_target(sim, robot):
    q = np.array([0.2, 0.15, -0.2, 0.1, 0.2])
    p = np.array([2.0, 3.0, 4.0])
    assert not robot.at(q, p)
    robot.command(q, p)
    assert wait_until(lambda: robot.at(q, p) and not robot.moving)
    np.testing.assert_allclose(sim.counts(), np.rint(CONFIG.to_counts(q, p)), atol=1)
    assert any(c.startswith("MOVE HCA") for c in sim.received) and any(c.startswith("MOVE HCB") for c in sim.received)


def test_a_target_off_the_limits_is_refused_before_anything_is_sent(sim, robot):
    sent = len(sim.received)
    with pytest.raises(InputError):
        robot.command(np.array([3.0, 0.4, -0.3, 0.1, 0.3]), np.array([10.0, 20.0, 30.0]))  # base beyond 155°
    time.sleep(0.3)  # a few polls: none of them may carry a SETPV
    assert not any(c.startswith("SETPV") for c in sim.received[sent:])


def test_stop_halts_the_arm_short_of_its_target(sim, robot):
    sim.max_counts_s = 500.0  # a slow arm: the move takes many seconds
    q = np.array([1.0, 0.4, -0.3, 0.1, 0.3])
    p = np.array([10.0, 20.0, 30.0])
    robot.command(q, p)
    start = sim.counts()
    assert wait_until(lambda: np.abs(sim.counts() - start).max() > 200)  # it is on its way
    robot.stop()
    assert wait_until(lambda: not sim.moving)
    halted = sim.counts()
    assert not robot.at(q, p) and not robot.moving
    time.sleep(0.3)  # and stays halted (a few polls later)
    np.testing.assert_array_equal(sim.counts(), halted)
    assert "ABORT" in sim.received


# --------------------------------------------------------------------------- failures
def test_a_controller_that_does_not_answer_is_a_clear_timeout(sim, robot):
    sim.answering = False
    with pytest.raises(AclTimeout, match=rf"did not answer 'SHOW ENCO' within 0.5 s \(port {sim.path}\)"):
        robot.query("SHOW ENCO")


def test_a_lost_heartbeat_latches_fault_with_its_reason(sim):
    clock = FakeClock()
    robot = ScorbotRobot(sim.path, ROBOT, CONFIG, clock=clock).start()
    try:
        sup = Supervisor(robot=ROBOT, clock=clock)

        def feed_and_tick():
            sup.observe_robot(robot.heartbeat(), robot.fault())
            sup.tick()

        # Answering: time passes, the adapter's next reading is stamped then, nothing happens.
        clock.t += 5.0
        assert wait_until(lambda: robot.heartbeat() == clock.t)
        feed_and_tick()
        assert sup.mode is Mode.STANDBY
        # Silent: the readings stop; once the timeout has passed on the clock, fault is latched.
        sim.answering = False
        assert wait_until(lambda: "did not answer" in (robot.status().last_error or ""))
        clock.t += 0.9  # within the 1 s heartbeat timeout
        feed_and_tick()
        assert sup.mode is Mode.STANDBY
        clock.t += 0.2
        feed_and_tick()
        assert sup.mode is Mode.FAULT
        entry = sup.audit.entries()[-1]
        assert (entry["event"], entry["from"], entry["to"], entry["actor"]) == (
            Event.ROBOT_FAULT.value, "standby", "fault", "supervisor",
        )  # fmt: skip
        assert "heartbeat was lost: no reply for 1.10 s" in entry["reason"]
        assert [a.name for a in sup.alarms] == ["robot_fault"]
        # A reset while the controller is still silent: standby, and fault again at the next tick.
        assert sup.reset(actor="technician").accepted
        feed_and_tick()
        assert sup.mode is Mode.FAULT
    finally:
        robot.close()


def test_the_adapter_reconnects_after_the_controller_is_killed_and_restarted(tmp_path):
    link = tmp_path / "scorbot"
    proc = start_acl_simulator(link, WAIT_S)
    robot = ScorbotRobot(str(link), ROBOT, CONFIG).start()
    try:
        assert robot.fault() is None
        os.kill(proc.pid, signal.SIGKILL)  # the controller (and its pty) gone at once
        proc.wait(WAIT_S)
        assert wait_until(lambda: robot.fault() is not None)
        assert str(link) in robot.fault()
        before = robot.heartbeat()
        proc = start_acl_simulator(link, WAIT_S)  # a new pty behind the same path
        assert wait_until(lambda: robot.fault() is None and robot.heartbeat() > before)
        q, p = np.array([0.1, 0.2, -0.1, 0.0, 0.1]), np.array([5.0, 5.0, 5.0])
        robot.command(q, p)  # and it drives the arm again
        assert wait_until(lambda: robot.at(q, p))
    finally:
        robot.close()
        proc.kill()
        proc.wait(WAIT_S)
