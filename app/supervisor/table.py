"""The robot-mode state table: (mode × event) → rule, as data, complete, exportable.

Modes are the contract's (§6). Every (mode, event) pair has exactly one :class:`Rule`:

- ``transition`` to a target mode, unconditionally or behind the named guards;
- ``stay`` — accepted, the mode does not change (the event still updates what the supervisor knows);
- ``reject`` — refused with a reason (and logged, like everything else).

Safety-reducing rules (e-stop, takeover, leaving ``active`` or ``tele_surgical`` on a lost
guard or handle) carry no guard: they are taken whatever else is true. Raising capability
(``standby`` → ``active``, → ``tele_surgical``, → ``calibrating``) is guarded. The table is
written as :data:`ROWS`, one row per event with one rule per mode, and exported as JSON, dot and
markdown (``docs/state-table.md``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from enum import StrEnum


class Mode(StrEnum):
    STANDBY = "standby"
    CALIBRATING = "calibrating"
    ACTIVE = "active"
    TELE_SURGICAL = "tele_surgical"
    FAULT = "fault"


class Event(StrEnum):
    REQUEST_STANDBY = "request_standby"
    REQUEST_CALIBRATING = "request_calibrating"
    REQUEST_ACTIVE = "request_active"
    REQUEST_TELE_SURGICAL = "request_tele_surgical"
    ESTOP = "estop"
    TAKEOVER = "takeover"  # the surgeon engages the handles
    HANDLES_RELEASED = "handles_released"
    HEARTBEAT_LOST = "heartbeat_lost"  # the handles stopped reporting
    ROBOT_FAULT = "robot_fault"  # the robot's controller stopped answering or reports a fault
    TRACKING_STALE = "tracking_stale"
    TRACKING_FRESH = "tracking_fresh"
    RISK_CHANGED = "risk_changed"
    CALIBRATION_ACTIVATED = "calibration_activated"
    CALIBRATION_INVALIDATED = "calibration_invalidated"
    REGISTRATION_ACCEPTED = "registration_accepted"  # a registration of the anatomy put in force
    REGISTRATION_WITHDRAWN = "registration_withdrawn"  # the one in force rejected: none in force
    CONSISTENCY_FAULT = "consistency_fault"  # camera and kinematics disagree
    ALARM_ACKNOWLEDGED = "alarm_acknowledged"
    RESET = "reset"
    TICK = "tick"  # periodic re-check of the guards


REQUESTS = {
    Mode.STANDBY: Event.REQUEST_STANDBY,
    Mode.CALIBRATING: Event.REQUEST_CALIBRATING,
    Mode.ACTIVE: Event.REQUEST_ACTIVE,
    Mode.TELE_SURGICAL: Event.REQUEST_TELE_SURGICAL,
}
"""``POST /mode {"target": ...}`` maps to these events; ``fault`` is entered only by e-stop (and by
the supervisor itself on a robot fault: no request can ask for it)."""

ACTIVE_GUARDS = (
    "calibration_in_force",
    "tracking_fresh",
    "clear_of_regions",
    "camera_agrees_with_kinematics",
    "handles_not_engaged",
    "no_unacknowledged_alarm",
)
"""Everything that must hold to enter ``active`` and, re-checked every tick, to stay in it."""

TELE_GUARDS = ("handles_present",)
CALIBRATING_GUARDS = ("tracking_fresh", "handles_not_engaged", "no_unacknowledged_alarm")


@dataclass(frozen=True)
class Rule:
    kind: str  # "transition", "stay" or "reject"
    target: Mode | None = None  # for transitions
    guards: tuple[str, ...] = ()  # all must hold (transition: to take it)
    on_guard_failure: Mode | None = None  # "stay" rules that leave when a guard fails (active)
    alarm: str | None = None  # raised when the rule is taken (a hold: when it begins)
    reason: str = ""
    hold: bool | None = None  # "stay" rules that hold (True) or release (False) motion inside the mode


def _t(target: Mode, *, guards=(), alarm=None, reason="") -> Rule:
    return Rule("transition", target, tuple(guards), None, alarm, reason)


def _stay(reason: str = "", *, guards=(), on_guard_failure=None, alarm=None, hold=None) -> Rule:
    return Rule("stay", None, tuple(guards), on_guard_failure, alarm, reason, hold)


def _reject(reason: str) -> Rule:
    return Rule("reject", reason=reason)


S, C, A, T, F = Mode.STANDBY, Mode.CALIBRATING, Mode.ACTIVE, Mode.TELE_SURGICAL, Mode.FAULT
E = Event
IN_FAULT = "the robot is in fault: only reset (after the cause is cleared) leaves it"
HOLD = "the robot holds: "
ESTOP = _t(F, alarm="estop", reason="emergency stop")
ROBOT_FAULT = _t(F, alarm="robot_fault", reason="robot fault")
TAKEOVER = _t(T, reason="surgeon takeover through the handles")
TO_STANDBY = _t(S, reason="standby requested")
TO_TELE = _t(T, guards=TELE_GUARDS, reason="tele-surgical operation")
ACTIVE_RECHECK = {"guards": ACTIVE_GUARDS, "on_guard_failure": S, "alarm": "guard_lost"}


def _nothing_to_reset(m: Mode) -> Rule:
    return _reject(f"nothing to reset: the mode is {m}")


#: One row per (event, mode): read across a row for what an event does in every mode. No row is
#: written twice; the completeness assertion below checks that none is missing.
ROWS: dict[Event, dict[Mode, Rule]] = {
    E.REQUEST_STANDBY: {
        S: _stay("already in standby"),
        C: TO_STANDBY,
        A: TO_STANDBY,
        T: TO_STANDBY,
        F: _reject(IN_FAULT),
    },
    E.REQUEST_CALIBRATING: {
        S: _t(C, guards=CALIBRATING_GUARDS, reason="calibration procedure started"),
        C: _stay("already calibrating"),
        A: _reject("stop the operation first: request standby, then calibrating"),
        T: _reject("the surgeon has the robot: release the handles and request standby first"),
        F: _reject(IN_FAULT),
    },
    E.REQUEST_ACTIVE: {
        S: _t(A, guards=ACTIVE_GUARDS, reason="active operation started"),
        C: _reject("finish the calibration first: activate a result and request standby"),
        A: _stay("already active"),
        T: _t(A, guards=ACTIVE_GUARDS, reason="the surgeon hands control back to active operation"),
        F: _reject(IN_FAULT),
    },
    E.REQUEST_TELE_SURGICAL: {
        S: TO_TELE,
        C: TO_TELE,
        A: TO_TELE,
        T: _stay("already tele-surgical"),
        F: _reject(IN_FAULT),
    },
    # Safety-reducing, unconditional, from everywhere.
    E.ESTOP: {S: ESTOP, C: ESTOP, A: ESTOP, T: ESTOP, F: _stay("already in fault (e-stop latched again)")},
    # The robot's controller lost (no reply within the heartbeat timeout, port gone, a controller
    # error): latched like the e-stop, from everywhere; only reset leaves it.
    E.ROBOT_FAULT: {
        S: ROBOT_FAULT,
        C: ROBOT_FAULT,
        A: ROBOT_FAULT,
        T: ROBOT_FAULT,
        F: _stay("already in fault (robot fault)"),
    },
    E.TAKEOVER: {
        S: TAKEOVER,
        C: TAKEOVER,
        A: TAKEOVER,
        T: _stay("the surgeon already has the handles"),
        F: _reject(IN_FAULT),
    },
    # Losing the surgeon: tele-surgical holds in standby with an alarm; elsewhere recorded.
    E.HANDLES_RELEASED: {
        S: _stay("the handles were released"),
        C: _stay("the handles were released"),
        A: _stay("the handles were released"),
        T: _t(S, alarm="handles_released", reason=HOLD + "the handles were released"),
        F: _stay("the handles were released"),
    },
    E.HEARTBEAT_LOST: {
        S: _stay("the handles' heartbeat was lost"),
        C: _stay("the handles' heartbeat was lost"),
        A: _stay("the handles' heartbeat was lost"),
        T: _t(S, alarm="heartbeat_lost", reason=HOLD + "the handles' heartbeat was lost"),
        F: _stay("the handles' heartbeat was lost"),
    },
    # Losing a guard of active: standby with an alarm. During calibration the robot moves by
    # itself too: stale tracking holds it inside the mode, and fresh tracking (several frames)
    # lets the procedure go on by itself.
    E.TRACKING_STALE: {
        S: _stay("the tracked platform pose is stale"),
        C: _stay(
            HOLD + "the tracked platform pose is stale; the calibration goes on once tracking is fresh again",
            hold=True,
            alarm="tracking_stale",
        ),
        A: _t(S, alarm="tracking_stale", reason=HOLD + "the tracked platform pose is stale"),
        T: _stay("the tracked platform pose is stale"),
        F: _stay("the tracked platform pose is stale"),
    },
    E.TRACKING_FRESH: {
        S: _stay("tracking is fresh"),
        C: _stay("tracking is fresh: the calibration's motion may go on", hold=False),
        A: _stay("tracking is fresh"),
        T: _stay("tracking is fresh"),
        F: _stay("tracking is fresh"),
    },
    # While active, every tick and risk change re-checks all guards; elsewhere they only record.
    E.RISK_CHANGED: {
        S: _stay(),
        C: _stay(),
        A: _stay("risk level re-checked", **ACTIVE_RECHECK),
        T: _stay(),
        F: _stay(),
    },
    E.CALIBRATION_ACTIVATED: {m: _stay("calibration in force updated") for m in (S, C, A, T, F)},
    E.CALIBRATION_INVALIDATED: {
        S: _stay("the calibration in force was invalidated"),
        C: _stay("the calibration in force was invalidated"),
        A: _t(S, alarm="calibration_invalidated", reason=HOLD + "the calibration in force was invalidated"),
        T: _stay("the calibration in force was invalidated"),
        F: _stay("the calibration in force was invalidated"),
    },
    # The registration places the model-frame regions (and a model-frame task's path): a new one
    # moves them, which the active guards re-check at the next tick; withdrawing it leaves
    # ``active``, whose plan may depend on it.
    E.REGISTRATION_ACCEPTED: {m: _stay("registration in force updated") for m in (S, C, A, T, F)},
    E.REGISTRATION_WITHDRAWN: {
        S: _stay("the registration in force was withdrawn"),
        C: _stay("the registration in force was withdrawn"),
        A: _t(S, alarm="registration_withdrawn", reason=HOLD + "the registration in force was withdrawn"),
        T: _stay("the registration in force was withdrawn"),
        F: _stay("the registration in force was withdrawn"),
    },
    E.CONSISTENCY_FAULT: {
        S: _stay("camera and kinematics disagree"),
        C: _stay("camera and kinematics disagree"),
        A: _t(S, alarm="consistency_fault", reason=HOLD + "camera and kinematics disagree"),
        T: _stay("camera and kinematics disagree"),
        F: _stay("camera and kinematics disagree"),
    },
    E.ALARM_ACKNOWLEDGED: {m: _stay("alarm acknowledged") for m in (S, C, A, T, F)},
    E.RESET: {
        S: _nothing_to_reset(S),
        C: _nothing_to_reset(C),
        A: _nothing_to_reset(A),
        T: _nothing_to_reset(T),
        F: _t(S, reason="fault cleared by reset"),
    },
    E.TICK: {S: _stay(), C: _stay(), A: _stay("guards re-checked", **ACTIVE_RECHECK), T: _stay(), F: _stay()},
}

TABLE: dict[tuple[Mode, Event], Rule] = {(m, e): rule for e, row in ROWS.items() for m, rule in row.items()}
assert set(ROWS) == set(Event) and all(set(row) == set(Mode) for row in ROWS.values()), (
    "the state table must have one rule for every (mode, event)"
)


def table_json() -> dict:
    """The table as JSON: modes, events, and one entry per (mode, event)."""
    rows = []
    for (m, e), r in TABLE.items():
        d = asdict(r)
        d["target"] = r.target.value if r.target else None
        d["on_guard_failure"] = r.on_guard_failure.value if r.on_guard_failure else None
        d["guards"] = list(r.guards)
        rows.append({"mode": m.value, "event": e.value, **d})
    return {"modes": [m.value for m in Mode], "events": [e.value for e in Event], "rules": rows}


def _rule_text(r: Rule) -> str:
    if r.kind == "reject":
        return f"refused: {r.reason}"
    text = f"→ {r.target.value}" if r.kind == "transition" else "stays"
    if r.guards:
        text += f" if {' and '.join(r.guards)}"
    if r.on_guard_failure is not None:
        text += f", else → {r.on_guard_failure.value}"
    if r.hold is True:
        text += ", holds motion"
    elif r.hold is False:
        text += ", releases motion"
    if r.alarm:
        text += f" (alarm {r.alarm})"
    return text


def table_markdown() -> str:
    """The table as markdown (``docs/state-table.md``, kept equal to this by a test): one row per
    event, one column per mode; regenerate with ``python -m app.supervisor``."""
    lines = [
        "# The robot-mode state table",
        "",
        "Generated from `app/supervisor/table.py` (`python -m app.supervisor > docs/state-table.md`);",
        "a test keeps the two equal. A guarded rule is taken only if every named guard holds; a stay",
        "with an *else* leaves the mode when a guard fails. Every event, taken or refused, is audited.",
        "",
        "| event | " + " | ".join(m.value for m in Mode) + " |",
        "|---|" + "---|" * len(Mode),
    ]
    for e, row in ROWS.items():
        lines.append(f"| `{e.value}` | " + " | ".join(_rule_text(row[m]) for m in Mode) + " |")
    return "\n".join(lines) + "\n"


def table_dot() -> str:
    """The transitions as a Graphviz digraph (stays and rejections are left out of the picture)."""
    lines = ["digraph modes {", "  rankdir=LR;", '  node [shape=box, style=rounded, fontname="Helvetica"];']
    lines.append("  fault [color=red, fontcolor=red];")
    edges: dict[tuple[str, str], list[str]] = {}
    for (m, e), r in TABLE.items():
        if r.kind == "transition":
            label = e.value + (" [" + ", ".join(r.guards) + "]" if r.guards else "")
            edges.setdefault((m.value, r.target.value), []).append(label)
        elif r.on_guard_failure is not None:
            edges.setdefault((m.value, r.on_guard_failure.value), []).append(f"{e.value} (guard lost)")
    for (a, b), labels in sorted(edges.items()):
        lines.append(f"  {a} -> {b} [label={json.dumps(chr(10).join(labels))}];")  # \n: a line break in dot
    lines.append("}")
    return "\n".join(lines) + "\n"
