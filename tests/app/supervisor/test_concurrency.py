"""Threads: events serialised, no e-stop lost or delayed by a slow guard, guards judged in the state
they are applied to, the audit chain intact.

The TOCTOU tests make one interleaving deterministic: a subclass pauses *after* guard values were
computed for a request (outside the lock, as designed) until the main thread has changed the state
through the supervisor's own public calls. Nothing is patched in the app; the same interleaving
happens with plain threads whenever a request's guard computation (meshes, kinematics) is
preempted — the pause only removes the luck.
"""

from __future__ import annotations

import itertools
import random
import threading
import time

import numpy as np

from app.supervisor import CalibrationInForce, Mesh, Supervisor, SupervisorConfig
from app.supervisor.table import TABLE, Event, Mode

from .test_regions import icosphere
from .test_supervisor import P_PARALLEL, Q_SERIAL, Rig

THREADS, EVENTS_PER_THREAD = 8, 500
ESTOP_CALLS = 300


class RealClock:
    """``time.monotonic`` with the ``t`` attribute the rig reads (the fake clock is not for threads)."""

    def __call__(self) -> float:
        return time.monotonic()

    @property
    def t(self) -> float:
        return time.monotonic()


def test_many_threads_no_estop_lost_and_the_chain_verifies():
    """8 threads × 500 random events (requests to every target and to nonsense, ticks, pose, joint,
    handle and region observations, takeovers, acknowledgements, calibrations) while one thread
    fires 300 e-stops and another 300 reset + acknowledge pairs."""
    rig = Rig(SupervisorConfig(max_pose_age_s=5.0), clock=RealClock())
    sup, clock = rig.sup, rig.clock
    errors: list[BaseException] = []
    counts = {"handled": 0, "tick_outcomes": 0}
    count_lock = threading.Lock()
    estop_outcomes = []
    start = threading.Barrier(THREADS + 2)

    def worker(seed: int):
        rnd = random.Random(seed)
        handled = ticks = 0
        try:
            start.wait()
            for _ in range(EVENTS_PER_THREAD):
                r = rnd.random()
                if r < 0.25:
                    sup.request(rnd.choice(["active", "standby", "calibrating", "tele_surgical", "fault", "x"]))
                    handled += 1
                elif r < 0.5:
                    ticks += len(sup.tick())
                elif r < 0.6:
                    sup.observe_pose(rig.T, clock())
                    sup.observe_joints(Q_SERIAL, P_PARALLEL)
                elif r < 0.7:
                    sup.observe_handles(rnd.random() < 0.2, clock())
                elif r < 0.8:
                    sup.set_regions([rig.sphere_at(rnd.choice([5.0, 15.0, 50.0]))])
                elif r < 0.85:
                    sup.takeover()
                    handled += 1
                elif r < 0.9:
                    sup.acknowledge_alarms()
                    handled += 1
                else:
                    sup.set_calibration(CalibrationInForce(rig.T_a, rig.T_b, clock(), 0.03, f"c{seed}"))
                    handled += 1
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)
        with count_lock:
            counts["handled"] += handled
            counts["tick_outcomes"] += ticks

    def estopper():
        start.wait()
        for _ in range(ESTOP_CALLS):
            out = sup.estop(actor="estop-thread")
            estop_outcomes.append(out)

    def resetter():
        start.wait()
        for _ in range(ESTOP_CALLS):
            sup.reset(actor="reset-thread")
            sup.acknowledge_alarms(actor="reset-thread")

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(THREADS)]
    threads += [threading.Thread(target=estopper), threading.Thread(target=resetter)]
    n0 = len(sup.audit)
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    assert errors == []

    # No e-stop lost: each call saw fault at its own instant, and each is in the log as such.
    assert len(estop_outcomes) == ESTOP_CALLS
    assert all(o.accepted and o.mode is Mode.FAULT for o in estop_outcomes)
    entries = sup.audit.entries()
    estops = [e for e in entries if e["event"] == "estop"]
    assert len(estops) == ESTOP_CALLS
    assert all(e["to"] == "fault" and e["accepted"] and e["actor"] == "estop-thread" for e in estops)
    # The chain: verified, contiguous, and a consistent mode history (mode change and append are atomic).
    v = sup.audit.verify()
    assert v.ok, v
    assert [e["seq"] for e in entries] == list(range(len(entries)))
    for a, b in itertools.pairwise(entries):
        assert b["from"] == a["to"], (a["seq"], a["to"], b["from"])
    assert entries[-1]["to"] == sup.mode.value
    # One entry per event: nothing dropped, nothing doubled.
    assert len(entries) - n0 == counts["handled"] + counts["tick_outcomes"] + 3 * ESTOP_CALLS


# ================================================================================ slow guards


class GatedGuards(Supervisor):
    """Guard values that are not returned until the test opens the gate (as many large meshes would
    take long): a snapshot of the start of the computation, whose length is the test's, not the
    machine's."""

    gate: threading.Event
    inside: threading.Event

    def guard_values(self, *, entering: bool) -> dict:
        values = super().guard_values(entering=entering)
        if threading.current_thread().name == "slow-guards":
            self.inside.set()
            assert self.gate.wait(30), "the test never opened the gate"
        return values


def _returns_while_the_guards_are_computed(rig: Rig, slow_call, quick_call):
    """Start ``slow_call`` in a thread and wait until it is inside the guard computation; then
    ``quick_call`` must return while that computation is still blocked (it would wait forever
    for a lock the computation held). Returns (quick's outcome, slow's outcome)."""
    rig.sup.gate, rig.sup.inside = threading.Event(), threading.Event()
    slow: dict = {}
    t = threading.Thread(target=lambda: slow.setdefault("out", slow_call()), name="slow-guards")
    t.start()
    assert rig.sup.inside.wait(30), "the slow call never reached its guards"
    quick: dict = {}
    q = threading.Thread(target=lambda: quick.setdefault("out", quick_call()))
    q.start()
    q.join(10)  # generous: the call is microseconds; what fails here is a wait on the gate
    done_while_blocked = not q.is_alive()
    rig.sup.gate.set()
    t.join(30)
    q.join(30)
    assert done_while_blocked, "the call waited for the guard computation"
    return quick["out"], slow["out"]


def test_estop_and_takeover_are_not_delayed_by_a_slow_guard():
    rig = Rig(cls=GatedGuards)
    out, request = _returns_while_the_guards_are_computed(
        rig, lambda: rig.sup.request("active"), lambda: rig.sup.estop(actor="nurse")
    )
    assert out.mode is Mode.FAULT
    # The request whose guards were computed before the e-stop is applied after it: in fault, rejected.
    assert request.accepted is False and rig.sup.mode is Mode.FAULT
    rig.sup.reset()

    def engage_and_take_over():
        rig.handles(True)
        return rig.sup.takeover()

    out, _ = _returns_while_the_guards_are_computed(rig, rig.sup.tick, engage_and_take_over)
    # The tick's guards predate the takeover (no handles then): it must not read them as the
    # handles of the tele-surgical mode that began after them and release the surgeon.
    assert out.mode is Mode.TELE_SURGICAL and rig.sup.mode is Mode.TELE_SURGICAL, rig.sup.status()


def test_estop_is_not_delayed_by_many_large_meshes():
    """Real slow guards: 10 meshes of 20 480 triangles (four nested icosphere shells each) around the
    tool, which is inside their bounding boxes, so the winding number is computed too. The thread
    computing them holds the GIL in numpy between releases, so the e-stop waits for a GIL switch —
    milliseconds at most, not the guard's time."""
    rig = Rig()
    rng = np.random.default_rng(0)
    meshes = []
    base = icosphere(np.zeros(3), 1.0, 4)  # 5 120 faces, unit sphere
    faces = np.concatenate([base.faces + k * len(base.vertices) for k in range(4)])  # 4 copies: 20 480
    for _ in range(10):
        centre = rig.tool + rng.normal(0, 1, 3) * 10 + np.array([80.0, 0, 0])
        verts = np.concatenate([base.vertices * (70.0 + k) + centre for k in range(4)])  # nested shells
        meshes.append(Mesh(verts, faces))
    rig.sup.set_regions(meshes)
    t0 = time.perf_counter()
    rig.sup.guard_values(entering=True)
    guard_s = time.perf_counter() - t0
    results = {}
    t = threading.Thread(target=lambda: results.setdefault("out", rig.sup.request("active")))
    t.start()
    time.sleep(guard_s * 0.3)
    assert t.is_alive()
    t0 = time.perf_counter()
    out = rig.sup.estop()
    dt = time.perf_counter() - t0
    t.join()
    assert out.mode is Mode.FAULT and results["out"].accepted is False
    # The e-stop came first although the request's guards were being computed: the request is
    # refused for the fault, not for its guards (the tool is inside the meshes, so judged before
    # the e-stop it would be refused as not clear of regions). How long the e-stop took is the
    # supervisor benchmark's, not a test's.
    assert results["out"].reason == TABLE[Mode.FAULT, Event.REQUEST_ACTIVE].reason, results["out"].reason
    print(f"\nguard values with 10 × 20 480-face meshes: {guard_s * 1e3:.0f} ms; estop returned in {dt * 1e3:.2f} ms")


# ======================================================= TOCTOU: guards judged in the applied state


class PausedAfterGuards(Supervisor):
    """Pauses the thread named ``paused`` right after its guard values were computed."""

    paused: threading.Thread | None = None

    def guard_values(self, *, entering: bool) -> dict:
        v = super().guard_values(entering=entering)
        if threading.current_thread() is self.paused:
            self.computed.set()
            assert self.go.wait(5)
        return v


def _interleave(rig: Rig, request_target: str, meanwhile) -> object:
    """``request(target)`` in a thread; ``meanwhile()`` runs between its guards and its apply."""
    sup = rig.sup
    sup.computed, sup.go = threading.Event(), threading.Event()
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("out", sup.request(request_target)))
    sup.paused = t
    t.start()
    assert sup.computed.wait(5)
    sup.paused = None
    meanwhile()
    sup.go.set()
    t.join(5)
    return result["out"]


def test_a_request_cannot_enter_active_on_a_calibration_withdrawn_meanwhile():
    rig = Rig(cls=PausedAfterGuards)
    out = _interleave(rig, "active", lambda: rig.sup.set_calibration(None))
    entries = rig.sup.audit.entries()
    assert entries[-2]["event"] == "calibration_invalidated"  # logged before the request was applied
    g = rig.sup.guard_values(entering=False)
    assert not (rig.sup.mode is Mode.ACTIVE and not g["calibration_in_force"]), (
        f"active without a calibration in force: request accepted={out.accepted}, "
        f"logged with calibration_in_force={entries[-1]['guards']['calibration_in_force']}"
    )


def test_a_request_cannot_enter_active_past_an_estop_and_reset_meanwhile():
    rig = Rig(cls=PausedAfterGuards)

    def estop_and_reset():
        rig.sup.estop(actor="nurse")
        rig.sup.reset(actor="engineer")  # the e-stop alarm is not acknowledged

    out = _interleave(rig, "active", estop_and_reset)
    assert [e["event"] for e in rig.sup.audit.entries()[-3:-1]] == ["estop", "reset"]
    assert rig.sup.mode is not Mode.ACTIVE, (
        f"active right after an e-stop with its alarm unacknowledged (request accepted={out.accepted})"
    )


def test_a_request_cannot_enter_active_with_the_exit_margin():
    """Active at 15 mm (between exit 10 and enter 20: allowed to stay). A second request('active')
    computes its guards while active — with the exit margin — then the operator requests standby;
    the request is applied in standby and must be judged with the enter margin."""
    rig = Rig(cls=PausedAfterGuards)
    rig.sup.request("active")
    rig.set_distance(15.0)
    rig.sup.tick()
    assert rig.sup.mode is Mode.ACTIVE
    out = _interleave(rig, "active", lambda: rig.sup.request("standby"))
    e = rig.sup.audit.entries()[-1]
    assert rig.sup.mode is not Mode.ACTIVE, (
        f"standby -> active at {e['guards']['distance_mm']:.1f} mm, under the enter margin 20 mm "
        f"(judged with clearance_margin_mm={e['guards']['clearance_margin_mm']}, accepted={out.accepted})"
    )
