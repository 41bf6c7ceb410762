"""The append-only, hash-chained audit log: what an entry holds, and that tampering is detected.

Tampering is done on deep copies of the entries (the log itself is never touched), then
:func:`verify` is called on the copy; it must fail, at the index where the chain first breaks.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
from datetime import datetime

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.supervisor import AuditLog, verify
from app.supervisor.audit import GENESIS, entry_hash
from app.supervisor.table import Mode

from .test_supervisor import T0, UNIT, WALL0, Rig

FIELDS = {"time", "clock", "actor", "from", "to", "event", "accepted", "reason", "guards", "seq", "prev_hash", "hash"}
GUARD_VALUES = ("distance_mm", "pose_age_s", "calibration_age_s", "consistency_error_mm", "calibration_error_mm")


def a_session() -> Rig:
    """A short operating session with accepted and rejected events and known guard values."""
    rig = Rig()
    rig.clock.advance(0.04)  # pose 40 ms old, calibration 40 ms old
    rig.sup.request("active", actor="ui")  # accepted
    rig.sup.request("calibrating", actor="ui")  # rejected by the table
    rig.sup.tick()
    rig.observe(shift_mm=UNIT * 5.0)  # the camera sees the platform 5 mm from the kinematic prediction
    rig.sup.tick()  # leaves active: guard lost
    rig.sup.request("active", actor="ui")  # refused: guards
    rig.sup.estop(actor="nurse", reason="button 2")
    rig.sup.takeover()  # rejected in fault
    rig.sup.reset(actor="engineer")
    rig.sup.acknowledge_alarms(actor="engineer")
    return rig


def test_every_entry_has_the_fields_and_the_chain_verifies():
    rig = a_session()
    entries = rig.sup.audit.entries()
    assert len(entries) >= 10
    assert rig.sup.audit.verify().ok and verify(entries).entries == len(entries)
    for i, e in enumerate(entries):
        assert set(e) == FIELDS, set(e) ^ FIELDS
        assert e["seq"] == i and e["hash"] == entry_hash(e)
        assert e["prev_hash"] == (entries[i - 1]["hash"] if i else GENESIS)
        assert datetime.fromisoformat(e["time"]).tzinfo is not None
        assert e["from"] in {m.value for m in Mode} and e["to"] in {m.value for m in Mode}
        assert isinstance(e["accepted"], bool) and isinstance(e["reason"], str) and e["reason"]
        json.dumps(e, allow_nan=False)  # stored as strict JSON
    for a, b in itertools.pairwise(entries):
        assert b["from"] == a["to"]  # the log replays the mode history without a gap
        assert b["clock"] >= a["clock"]


def test_entries_carry_the_actual_guard_values():
    rig = a_session()
    by_event = {}
    for e in rig.sup.audit.entries():
        by_event.setdefault(e["event"], []).append(e)
    enter = by_event["request_active"][0]
    assert (enter["from"], enter["to"], enter["accepted"], enter["actor"]) == ("standby", "active", True, "ui")
    g = enter["guards"]
    assert g["pose_age_s"] == pytest.approx(0.04)
    assert g["calibration_age_s"] == pytest.approx(0.04)
    assert g["calibration_error_mm"] == 0.03
    assert g["distance_mm"] == pytest.approx(100.0)
    assert g["consistency_error_mm"] == pytest.approx(0.0, abs=1e-9)
    assert g["clearance_margin_mm"] == 20.0 and g["risk"] == "low" and g["nearest_region"] == "obstacle"
    assert all(g[n] is True for n in ("tracking_fresh", "calibration_in_force", "clear_of_regions"))
    lost = next(e for e in by_event["tick"] if e["to"] == "standby")
    assert lost["guards"]["consistency_error_mm"] == pytest.approx(5.0)
    assert lost["guards"]["camera_agrees_with_kinematics"] is False
    assert lost["guards"]["distance_mm"] == pytest.approx(95.0)  # the measured tool moved 5 mm toward it
    assert "camera_agrees_with_kinematics" in lost["reason"] and lost["actor"] == "supervisor"
    refused = by_event["request_active"][1]
    assert refused["accepted"] is False and refused["from"] == refused["to"] == "standby"
    assert "camera_agrees_with_kinematics" in refused["reason"]
    rejected = by_event["request_calibrating"][0]
    assert rejected["accepted"] is False and "stop the operation first" in rejected["reason"]
    assert rejected["guards"]["distance_mm"] == pytest.approx(100.0)
    estop = by_event["estop"][0]
    assert (estop["actor"], estop["to"]) == ("nurse", "fault") and "button 2" in estop["reason"]
    # The e-stop carries the last evaluation's values, stamped with when they were taken.
    assert estop["guards"]["evaluated_at"] <= estop["clock"]
    for name in GUARD_VALUES:
        assert name in estop["guards"]


def test_rejected_fault_and_unknown_requests_carry_the_guard_values_too():
    """'Every accepted or rejected event goes to the audit log: … and the guard values at that moment.'"""
    rig = Rig()
    rig.clock.advance(0.03)
    rig.sup.request("fault", actor="ui")
    rig.sup.request("warp", actor="ui")
    for e in rig.sup.audit.entries()[-2:]:
        assert e["accepted"] is False
        for name in GUARD_VALUES:
            assert name in e["guards"], (e["event"], name, e["guards"])
        assert e["guards"]["pose_age_s"] == pytest.approx(0.03)


def test_non_finite_values_are_stored_as_strict_json_and_still_verify():
    rig = Rig()
    rig.sup.set_regions([])  # distance inf
    rig.sup.observe_joints([0.1, 0.5, -0.5, 0.2, 0.0], [30.0, 30.0, 90.0])  # off the stroke: consistency inf
    rig.sup.request("active")
    e = rig.sup.audit.entries()[-1]
    assert e["guards"]["distance_mm"] == "inf" and e["guards"]["consistency_error_mm"] == "inf"
    json.dumps(e, allow_nan=False)
    assert rig.sup.audit.verify().ok


def test_the_supervisor_writes_to_the_log_it_is_given_and_its_sink_gets_every_entry_in_order():
    """The service hands in a fresh (empty) log whose sink stores entries in its database."""
    got = []
    log = AuditLog(sink=got.append)
    rig = Rig(audit=log)
    assert rig.sup.audit is log, "the supervisor replaced the audit log it was given"
    rig.sup.request("active")
    rig.sup.estop()
    assert got == rig.sup.audit.entries() and [e["seq"] for e in got] == list(range(len(got)))


def test_a_log_resumed_from_stored_entries_keeps_the_chain():
    first = a_session().sup.audit.entries()
    log = AuditLog(entries=copy.deepcopy(first))
    log.append(time="t", clock=1.0, actor="a", event="e", **{"from": "standby", "to": "standby"}, reason="r")
    assert log.verify().ok and log.entries()[-1]["prev_hash"] == first[-1]["hash"]


# =================================================================================== tamper


@pytest.fixture(scope="module")
def entries():
    return a_session().sup.audit.entries()


def tampered(entries):
    return copy.deepcopy(entries)


EDITS = {
    "reason": lambda v: "nothing happened",
    "to": lambda v: "active" if v != "active" else "standby",
    "from": lambda v: "active" if v != "active" else "standby",
    "event": lambda v: "tick" if v != "tick" else "estop",
    "accepted": lambda v: not v,
    "actor": lambda v: v + " (forged)",
    "time": lambda v: "2020-01-01T00:00:00+00:00",
    "clock": lambda v: v - 1.0,
}


@pytest.mark.parametrize("field", list(EDITS))
def test_an_edited_entry_is_detected_where_it_was_edited(entries, field):
    for i in (0, len(entries) // 2, len(entries) - 1):
        log = tampered(entries)
        log[i][field] = EDITS[field](log[i][field])
        assert log[i][field] != entries[i][field]
        v = verify(log)
        assert not v.ok and v.first_bad == i and "altered" in v.reason


def test_an_edited_guard_value_is_detected(entries):
    log = tampered(entries)
    i = next(k for k, e in enumerate(log) if e["guards"].get("distance_mm") is not None)
    log[i]["guards"]["distance_mm"] = 1e6
    assert verify(log).first_bad == i


def test_an_edited_entry_with_its_hash_recomputed_breaks_the_next_link(entries):
    log = tampered(entries)
    i = 3
    log[i]["reason"] = "forged"
    log[i]["hash"] = entry_hash(log[i])
    v = verify(log)
    assert not v.ok and v.first_bad == i + 1 and "link" in v.reason


@pytest.mark.parametrize("where", ["first", "middle", "second_last"])
def test_a_removed_entry_is_detected(entries, where):
    i = {"first": 0, "middle": len(entries) // 2, "second_last": len(entries) - 2}[where]
    log = tampered(entries)
    del log[i]
    v = verify(log)
    assert not v.ok and v.first_bad == i


def test_a_removed_entry_with_sequence_numbers_rewritten_is_still_detected(entries):
    log = tampered(entries)
    del log[4]
    for k, e in enumerate(log):
        e["seq"] = k
    assert not verify(log).ok


def test_a_reordered_pair_is_detected(entries):
    for i in range(len(entries) - 1):
        log = tampered(entries)
        log[i], log[i + 1] = log[i + 1], log[i]
        v = verify(log)
        assert not v.ok and v.first_bad == i


def test_an_inserted_entry_is_detected(entries):
    # A copy of an existing entry, and a forged one made to look right on its own (seq, link, hash).
    for i in (1, len(entries) // 2, len(entries) - 1):
        log = tampered(entries)
        log.insert(i, copy.deepcopy(log[i]))
        assert not verify(log).ok
        log = tampered(entries)
        forged = copy.deepcopy(log[i - 1])
        forged.update(seq=i, prev_hash=log[i - 1]["hash"], reason="forged", accepted=True)
        forged["hash"] = entry_hash(forged)
        log.insert(i, forged)
        for k, e in enumerate(log):  # renumber everything after it, as a forger would
            e["seq"] = k
        v = verify(log)
        assert not v.ok and v.first_bad == i + 1  # the entry after it no longer links


@given(data=st.data())
@settings(max_examples=60, deadline=None)
def test_any_single_edit_is_detected(entries, data):
    i = data.draw(st.integers(0, len(entries) - 1))
    field = data.draw(st.sampled_from(["reason", "actor", "event", "from", "to", "clock", "time", "seq", "prev_hash"]))
    log = tampered(entries)
    old = log[i][field]
    new = data.draw(
        st.one_of(st.text(max_size=8), st.integers(), st.floats(allow_nan=False, allow_infinity=False)).filter(
            lambda x: x != old or type(x) is not type(old)
        )
    )
    log[i][field] = new
    v = verify(log)
    assert not v.ok and v.first_bad == i


def test_verify_an_empty_log():
    v = verify([])
    assert v.ok and v.entries == 0


def test_hashes_are_canonical_json_sha256():
    e = {"b": 1, "a": [1.5, "x"], "hash": "ignored"}
    assert entry_hash(e) == entry_hash({"a": [1.5, "x"], "b": 1})
    assert len(entry_hash(e)) == 64 and entry_hash(e) != entry_hash({"a": [1.5, "x"], "b": 2})


def test_times_in_the_log_are_the_injected_clocks():
    rig = Rig()
    rig.clock.advance(7.0)
    rig.sup.request("active")
    e = rig.sup.audit.entries()[-1]
    assert e["clock"] == T0 + 7.0
    assert math.isclose(datetime.fromisoformat(e["time"]).timestamp(), WALL0 + 7.0)
    assert np.isfinite(e["guards"]["evaluated_at"])
