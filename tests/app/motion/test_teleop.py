"""Teleoperation on stepped time: no jump on engage, clutch re-indexing, deadman, the watchdog at
its exact boundary, latched holds, and the conditioning's limits over random message streams.

Time is passed explicitly (ticks of 10 ms as integers × DT, so boundaries are exact up to float
rounding, which the watchdog's inclusive boundary absorbs: 1e-9 s). Tolerances: 1e-9 relative on
the limits (they are enforced by scaling, exact to rounding).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.errors import Conflict
from app.motion.constraints import ConstraintConfig, VelocityFilter
from app.motion.teleop import Teleop, TeleopConfig
from app.supervisor.regions import Sphere

DT = 0.01
CFG = TeleopConfig()
START = np.array([10.0, 20.0, 30.0])


def run(tele: Teleop, t0: float, ticks: int, **kw):
    out = []
    for k in range(1, ticks + 1):
        out.append(tele.tick(t0 + k * DT, **kw))
    return out


def engaged_teleop() -> Teleop:
    tele = Teleop(START, 0.0)
    assert tele.message(0.0, seq=1, deadman=True, clutch=False, delta_mm=[5.0, 0, 0])  # engages; delta unapplied
    return tele


def test_engaging_never_jumps_and_the_motion_is_scaled():
    tele = engaged_teleop()
    first = tele.tick(DT)
    assert first.engaged and first.position == pytest.approx(START)  # the engaging delta is not applied
    t = DT
    for k in range(2, 12):  # 10 messages of 1 mm each, every 10 ms: 10 mm of hand
        t = k * DT
        tele.message(t, seq=k, deadman=True, clutch=False, delta_mm=[1.0, 0, 0])
        tele.tick(t)
    for k in range(12, 100):  # keep the link alive, no motion: the tool settles
        t = k * DT
        tele.message(t, seq=k, deadman=True, clutch=False, delta_mm=[0, 0, 0])
        cmd = tele.tick(t)
    assert cmd.position == pytest.approx(START + [0.2 * 10.0, 0, 0], abs=1e-3)


def test_clutch_reindexes_and_the_scale_changes_only_while_clutched():
    tele = engaged_teleop()
    with pytest.raises(Conflict):
        tele.set_scale(0.5)
    t, seq = 0.0, 1

    def send(delta, *, clutch=False, deadman=True, ticks=1):
        nonlocal t, seq
        out = None
        for _ in range(ticks):
            t += DT
            seq += 1
            tele.message(t, seq=seq, deadman=deadman, clutch=clutch, delta_mm=delta)
            out = tele.tick(t)
            delta = [0.0, 0.0, 0.0]
        return out

    send([20.0, 0, 0])
    at = send([0, 0, 0], ticks=80).position  # 4 mm along x
    assert at == pytest.approx(START + [4.0, 0, 0], abs=1e-3)
    held = send([-20.0, 0, 0], clutch=True, ticks=5)  # hand back while clutched: the tool stays
    assert not held.engaged and held.hold_reason == "clutched" and held.position == pytest.approx(at)
    tele.set_scale(0.5)
    again = send([0, 0, 0])  # clutch released: re-engaged at the new hand position, no jump
    assert again.engaged and again.position == pytest.approx(at)
    end = send([10.0, 0, 0], ticks=100).position
    assert end == pytest.approx(at + [5.0, 0, 0], abs=1e-3)  # the new scale


def test_deadman_release_holds_at_once():
    tele = engaged_teleop()
    tele.message(DT, seq=2, deadman=True, clutch=False, delta_mm=[50.0, 0, 0])
    moving = run(tele, 0.0, 5)[-1]
    assert np.linalg.norm(moving.velocity) > 0
    tele.message(6 * DT, seq=3, deadman=False, clutch=False, delta_mm=[50.0, 0, 0])
    held = tele.tick(6 * DT)
    assert not held.engaged and held.hold_reason == "deadman released"
    assert held.velocity == pytest.approx(np.zeros(3)) and held.position == pytest.approx(moving.position)
    assert tele.tick(7 * DT).position == pytest.approx(moving.position)


def test_the_watchdog_holds_at_exactly_200_ms_and_latches():
    tele = engaged_teleop()
    tele.message(0.1, seq=2, deadman=True, clutch=False, delta_mm=[0, 0, 0])
    assert tele.tick(0.1 + 0.2 - 1e-6).engaged  # just inside
    cmd = tele.tick(0.1 + 0.2)  # exactly at the boundary (0.3 - 0.1 < 0.2 in floats: absorbed)
    assert not cmd.engaged and "no teleop message for 200 ms" in cmd.hold_reason
    # The messages come back, deadman still down: no automatic resume.
    tele.message(0.35, seq=3, deadman=True, clutch=False, delta_mm=[10.0, 0, 0])
    assert not tele.tick(0.36).engaged
    # Release and press: a fresh engage, snapshotted where the tool is.
    tele.message(0.37, seq=4, deadman=False, clutch=False)
    tele.message(0.38, seq=5, deadman=True, clutch=False, delta_mm=[10.0, 0, 0])
    cmd = tele.tick(0.39)
    assert cmd.engaged and cmd.position == pytest.approx(START)


def test_a_fault_holds_and_never_resumes_by_itself():
    tele = engaged_teleop()
    tele.fault(0.01, "tracking stale (120 ms)")
    for k in range(2, 10):
        tele.message(k * DT, seq=k, deadman=True, clutch=False, delta_mm=[1.0, 0, 0])
        cmd = tele.tick(k * DT)
        assert not cmd.engaged and cmd.hold_reason.startswith("tracking stale")
    assert cmd.position == pytest.approx(START)


def test_stale_and_repeated_messages_are_ignored():
    tele = engaged_teleop()
    assert not tele.message(0.05, seq=1, deadman=True, clutch=False, delta_mm=[100.0, 0, 0])
    assert not tele.message(0.05, seq=0, deadman=True, clutch=False, delta_mm=[100.0, 0, 0])
    # ... and do not feed the watchdog.
    assert not tele.tick(0.2).engaged


def test_the_region_filter_has_the_last_word():
    region = Sphere(START + [20.0, 0, 0], 10.0, "nerve")
    f = VelocityFilter([region], ConstraintConfig(d_safe_mm=3.0, eta_per_s=20.0))
    tele = engaged_teleop()
    t = 0.0
    for k in range(2, 300):  # the hand pushes the goal 40 mm into the nerve's direction
        t = k * DT
        tele.message(t, seq=k, deadman=True, clutch=False, delta_mm=[1.0 if k < 200 else 0.0, 0, 0])
        cmd = tele.tick(
            t,
            project=lambda g: f.project_goal(g)[0],
            constrain=lambda p, v, dt: f.filter(p, v, dt).velocity,
        )
        assert region.distance(cmd.position) >= 3.0 - 1e-6
    assert region.distance(cmd.position) == pytest.approx(3.0, abs=0.05)  # it went as close as allowed


# Random streams: per 10 ms tick, maybe a message (random deadman, clutch, delta), maybe a gap.
message = st.one_of(
    st.none(),
    st.tuples(st.booleans(), st.booleans(), st.tuples(*(st.floats(-30, 30),) * 3)),
)


@settings(max_examples=40, deadline=None)
@given(stream=st.lists(message, min_size=10, max_size=120), deadman_bias=st.booleans())
def test_limits_are_never_exceeded_over_random_message_streams(stream, deadman_bias):
    tele = Teleop(START, 0.0)
    prev = tele.tick(0.0)
    for k, m in enumerate(stream, start=1):
        t = k * DT
        if m is not None:
            deadman, clutch, delta = m
            tele.message(t, seq=k, deadman=deadman or deadman_bias, clutch=clutch and not deadman_bias, delta_mm=delta)
        cmd = tele.tick(t)
        speed = np.linalg.norm(cmd.velocity)
        assert speed <= CFG.max_speed_mm_s * (1 + 1e-9)
        assert np.linalg.norm(cmd.position - prev.position) <= CFG.max_step_mm * (1 + 1e-9)
        if cmd.engaged and prev.engaged:  # holds stop at once; otherwise the acceleration limit holds
            assert np.linalg.norm(cmd.velocity - prev.velocity) <= CFG.max_accel_mm_s2 * DT * (1 + 1e-9)
        if not cmd.engaged:
            assert speed == 0 and cmd.position == pytest.approx(prev.position)
        if prev.engaged is False and cmd.engaged:  # engaging: from rest, where it was
            assert speed <= CFG.max_accel_mm_s2 * DT * (1 + 1e-9)
        prev = cmd
