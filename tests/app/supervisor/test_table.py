"""The (mode × event) table as data: complete, safe by construction, exported, and obeyed.

The exhaustive test drives a real supervisor (``Rig``) into every mode, makes every guard
false in turn (or none), fires every event and compares the outcome, the alarm and the audit entry
with the table's verdict computed from the test's own model of which guards hold
(``Rig.intended_guards``) — 5 modes × 17 events × 9 guard states.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from app.supervisor import table_dot, table_json
from app.supervisor.supervisor import HIGH_PRIORITY_ALARMS
from app.supervisor.table import (
    ACTIVE_GUARDS,
    CALIBRATING_GUARDS,
    REQUESTS,
    TABLE,
    TELE_GUARDS,
    Event,
    Mode,
    Rule,
)

from .test_supervisor import KNOBS, Rig, expected

S, C, A, T, F = Mode.STANDBY, Mode.CALIBRATING, Mode.ACTIVE, Mode.TELE_SURGICAL, Mode.FAULT
GUARD_NAMES = {*ACTIVE_GUARDS, *TELE_GUARDS, *CALIBRATING_GUARDS}
REQUIRED_EVENTS = {
    "request_standby",
    "request_calibrating",
    "request_active",
    "request_tele_surgical",
    "estop",
    "takeover",
    "handles_released",
    "heartbeat_lost",
    "tracking_stale",
    "tracking_fresh",
    "risk_changed",
    "calibration_activated",
    "calibration_invalidated",
    "consistency_fault",
    "reset",
}


# ================================================================================ the data


def test_modes_and_events_are_the_issues():
    assert {m.value for m in Mode} == {"standby", "calibrating", "active", "tele_surgical", "fault"}
    assert REQUIRED_EVENTS <= {e.value for e in Event}
    assert set(REQUESTS) == {S, C, A, T}  # fault is not a request target


def test_the_table_is_complete_and_well_formed():
    assert set(TABLE) == {(m, e) for m in Mode for e in Event}
    for (m, e), r in TABLE.items():
        assert isinstance(r, Rule)
        assert r.kind in {"transition", "stay", "reject"}, (m, e)
        assert set(r.guards) <= GUARD_NAMES, (m, e)
        if r.kind == "transition":
            assert isinstance(r.target, Mode) and r.target is not m, (m, e)
        else:
            assert r.target is None, (m, e)
        if r.kind == "reject":
            assert r.reason and not r.guards and r.alarm is None, (m, e)
        if r.on_guard_failure is not None:
            assert r.kind == "stay" and r.guards, (m, e)


def test_estop_latches_fault_from_everywhere_unconditionally():
    for m in Mode:
        r = TABLE[m, Event.ESTOP]
        assert not r.guards
        if m is F:
            assert r.kind == "stay"
        else:
            assert (r.kind, r.target, r.alarm) == ("transition", F, "estop")
    assert "estop" in HIGH_PRIORITY_ALARMS


def test_a_robot_fault_latches_fault_unconditionally_from_every_mode():
    for m in (S, C, A, T):
        r = TABLE[m, Event.ROBOT_FAULT]
        assert (r.kind, r.target, r.guards, r.alarm) == ("transition", F, (), "robot_fault")
    assert TABLE[F, Event.ROBOT_FAULT].kind == "stay"
    assert "robot_fault" in HIGH_PRIORITY_ALARMS


def test_only_estop_and_a_robot_fault_enter_fault_and_only_reset_leaves_it():
    for (m, e), r in TABLE.items():
        lands = r.target if r.kind == "transition" else r.on_guard_failure
        if lands is F:  # never a request: the e-stop, or the supervisor on a lost robot controller
            assert e in (Event.ESTOP, Event.ROBOT_FAULT), (m, e)
        if m is F and e is not Event.RESET:
            assert r.kind != "transition" and r.on_guard_failure is None, e
    assert TABLE[F, Event.RESET] == Rule("transition", S, (), None, None, TABLE[F, Event.RESET].reason)
    for m in (S, C, A, T):
        assert TABLE[m, Event.RESET].kind == "reject"


def test_takeover_is_unconditional_from_every_mode_but_fault():
    for m in (S, C, A):
        r = TABLE[m, Event.TAKEOVER]
        assert (r.kind, r.target, r.guards) == ("transition", T, ())
    assert TABLE[T, Event.TAKEOVER].kind == "stay"
    assert TABLE[F, Event.TAKEOVER].kind == "reject"


@pytest.mark.parametrize("event", [Event.HANDLES_RELEASED, Event.HEARTBEAT_LOST])
def test_losing_the_handles_in_tele_surgical_holds_in_standby_with_an_alarm(event):
    r = TABLE[T, event]
    assert (r.kind, r.target, r.guards, r.alarm) == ("transition", S, (), event.value)
    for m in (S, C, A, F):
        assert TABLE[m, event].kind == "stay"


@pytest.mark.parametrize("event", [Event.TRACKING_STALE, Event.CALIBRATION_INVALIDATED, Event.CONSISTENCY_FAULT])
def test_losing_a_guard_in_active_holds_in_standby_with_an_alarm(event):
    r = TABLE[A, event]
    assert (r.kind, r.target, r.guards) == ("transition", S, ())
    assert r.alarm


@pytest.mark.parametrize("event", [Event.TICK, Event.RISK_CHANGED])
def test_active_rechecks_every_guard_on_ticks_and_risk_changes(event):
    r = TABLE[A, event]
    assert r.kind == "stay" and set(r.guards) == set(ACTIVE_GUARDS)
    assert r.on_guard_failure is S and r.alarm == "guard_lost"


def test_entering_a_capable_mode_is_guarded():
    for (m, e), r in TABLE.items():
        if r.kind != "transition":
            continue
        if r.target is A:
            assert set(ACTIVE_GUARDS) <= set(r.guards), (m, e)
        if r.target is C:
            assert set(CALIBRATING_GUARDS) <= set(r.guards), (m, e)
        if r.target is T and e is not Event.TAKEOVER:
            assert set(TELE_GUARDS) <= set(r.guards), (m, e)
        if r.target in (S, F) or e is Event.TAKEOVER:
            assert r.guards == (), (m, e)  # safety-reducing: never guarded


def test_the_active_guards_are_the_issues():
    assert set(ACTIVE_GUARDS) == {
        "calibration_in_force",
        "tracking_fresh",
        "clear_of_regions",
        "camera_agrees_with_kinematics",
        "handles_not_engaged",
        "no_unacknowledged_alarm",
    }


# ================================================================================ exports


def test_table_json_has_one_rule_per_pair_and_round_trips():
    data = table_json()
    text = json.dumps(data, allow_nan=False)
    assert json.loads(text) == data
    assert data["modes"] == [m.value for m in Mode] and data["events"] == [e.value for e in Event]
    pairs = [(r["mode"], r["event"]) for r in data["rules"]]
    assert len(pairs) == len(set(pairs)) == len(Mode) * len(Event)
    for row in json.loads(text)["rules"]:
        rule = Rule(
            row["kind"],
            Mode(row["target"]) if row["target"] else None,
            tuple(row["guards"]),
            Mode(row["on_guard_failure"]) if row["on_guard_failure"] else None,
            row["alarm"],
            row["reason"],
            row["hold"],
        )
        assert rule == TABLE[Mode(row["mode"]), Event(row["event"])]


EDGE = re.compile(r'^\s+(\w+) -> (\w+) \[label=("(?:[^"\\]|\\.)*")\];$')


def _parse_dot(text: str) -> dict[tuple[str, str], list[str]]:
    lines = text.strip().splitlines()
    assert lines[0] == "digraph modes {" and lines[-1] == "}"
    assert text.count("{") == text.count("}") == 1
    edges = {}
    for line in lines[1:-1]:
        m = EDGE.match(line)
        if m is None:  # graph/node attributes only
            assert re.match(r"^\s+(\w+ )?\[?[\w=, \"]*\]?;$|^\s+\w+=\w+;$", line), line
            continue
        key = (m.group(1), m.group(2))
        assert key not in edges, f"duplicate edge {key}"
        edges[key] = json.loads(m.group(3)).split("\n")
    return edges


def test_table_dot_edges_are_exactly_the_transitions():
    edges = _parse_dot(table_dot())
    want: dict[tuple[str, str], set[str]] = {}
    for (m, e), r in TABLE.items():
        if r.kind == "transition":
            want.setdefault((m.value, r.target.value), set()).add(e.value)
        elif r.on_guard_failure is not None:
            want.setdefault((m.value, r.on_guard_failure.value), set()).add(e.value)
    assert set(edges) == set(want)
    for key, labels in edges.items():
        assert {lab.split(" ")[0] for lab in labels} == want[key], key
        for lab in labels:
            r = TABLE[Mode(key[0]), Event(lab.split(" ")[0])]
            if r.kind == "transition":  # guarded transitions show their guards
                assert all(g in lab for g in r.guards), lab
            else:  # a guarded stay's edge is its guard failure
                assert lab.endswith("(guard lost)"), lab
    assert {a for a, _ in edges} | {b for _, b in edges} == {m.value for m in Mode}


@pytest.mark.skipif(shutil.which("dot") is None, reason="Graphviz `dot` is not installed (the parse above still ran)")
def test_table_dot_renders_with_graphviz():
    out = subprocess.run(["dot", "-Tsvg"], input=table_dot(), capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert "<svg" in out.stdout


# ===================================================================== exhaustive, live


def _raised(rig) -> int:
    """Alarm occurrences so far (coalesced alarms count theirs)."""
    return sum(a.count for a in rig.sup.alarms)


@pytest.mark.parametrize(("mode", "event"), sorted(TABLE, key=lambda k: (k[0].value, k[1].value)))
def test_every_pair_with_guards_true_and_false(mode, event):
    for knob in (None, *KNOBS):
        rig = Rig().enter(mode)
        if knob:
            rig.break_guard(knob)
        intended = rig.intended_guards(mode, knob)
        g = rig.sup.guard_values(entering=mode is not A)
        assert {n: g[n] for n in intended} == intended, knob
        n_raised, n_entries, held_before = _raised(rig), len(rig.sup.audit), rig.sup.held

        out = rig.sup.handle(event, actor="test")

        ok, after, failed = expected(mode, event, intended)
        where = f"{mode}/{event}/{knob}: {out.reason}"
        assert (out.accepted, out.mode, out.previous) == (ok, after, mode), where
        assert rig.sup.mode is after, where
        rule = TABLE[mode, event]
        if rule.kind == "reject":
            assert out.reason.startswith(rule.reason), where
        elif rule.kind == "transition" and failed:
            assert out.reason.startswith("refused") and all(f in out.reason for f in failed), where
        # An alarm exactly when a transition with an alarm is taken, a guarded stay fails, or a hold begins.
        raised = (
            (rule.kind == "transition" and ok and rule.alarm)
            or (rule.on_guard_failure and failed and rule.alarm)
            or (rule.hold and not held_before and rule.alarm)
        )
        assert _raised(rig) == n_raised + (1 if raised else 0), where
        if raised:
            a = rig.sup.alarms[-1]
            assert a.name == rule.alarm and a.priority == ("high" if a.name in HIGH_PRIORITY_ALARMS else "medium")
        if rule.hold is not None and ok and after is mode:
            assert rig.sup.held is rule.hold, where
        # One audit entry, saying the same.
        entries = rig.sup.audit.entries()
        assert len(entries) == n_entries + 1, where
        e = entries[-1]
        assert (e["event"], e["from"], e["to"], e["accepted"], e["actor"]) == (
            event.value,
            mode.value,
            after.value,
            ok,
            "test",
        ), where
        assert e["reason"] == out.reason
        for name, value in intended.items():
            assert e["guards"][name] is value, (where, name)


def test_the_documented_table_is_the_table():
    """``docs/state-table.md`` is generated from the table (``python -m app.supervisor``):
    a change to the rules must regenerate the document that reviewers and users read."""
    from pathlib import Path

    from app.supervisor.table import table_markdown

    doc = Path(__file__).resolve().parents[3] / "docs" / "state-table.md"
    assert doc.read_text() == table_markdown(), "regenerate: python -m app.supervisor > docs/state-table.md"
