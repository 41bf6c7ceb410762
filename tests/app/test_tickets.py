"""Tickets and viewer sessions (app/tickets.py) on a driven clock: single use, expiry, revocation,
bounds. The service's use of them (``/events?ticket=``, ``/viewer/``) is tested in tests/app/api and
tests/app/viewer."""

from __future__ import annotations

import pytest

from app.auth import Principal
from app.tickets import TicketStore, ViewerSessions


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


SURGEON = Principal(7, "surgeon", "s")


@pytest.fixture
def revoked() -> set[int]:
    return set()


@pytest.fixture
def check(revoked):
    """The database's answer, as ``authenticate_id`` gives it: the principal unless revoked."""
    return lambda token_id: None if token_id in revoked else Principal(token_id, "surgeon", "s")


def test_a_ticket_opens_once(check):
    store = TicketStore(check, clock=Clock())
    t = store.issue(SURGEON, "events")
    assert t.ticket.startswith("hct_") and t.expires_in_s == TicketStore.TTL_S
    assert store.redeem(t.ticket, "events") == SURGEON
    assert store.redeem(t.ticket, "events") is None  # the second use


def test_a_ticket_expires_on_the_clock(check):
    clock = Clock()
    store = TicketStore(check, ttl_s=30.0, clock=clock)
    early, late = store.issue(SURGEON, "viewer"), store.issue(SURGEON, "viewer")
    clock.t += 29.9
    assert store.redeem(early.ticket, "viewer") == SURGEON
    clock.t += 0.2  # 30.1 s after issue
    assert store.redeem(late.ticket, "viewer") is None


def test_a_ticket_opens_only_its_purpose_and_is_gone_after_a_wrong_try(check):
    store = TicketStore(check, clock=Clock())
    t = store.issue(SURGEON, "viewer")
    assert store.redeem(t.ticket, "events") is None
    assert store.redeem(t.ticket, "viewer") is None  # consumed by the wrong try (no guessing twice)
    with pytest.raises(ValueError, match="purpose"):
        store.issue(SURGEON, "mode")


def test_a_revoked_tokens_ticket_is_refused(check, revoked):
    store = TicketStore(check, clock=Clock())
    t = store.issue(SURGEON, "events")
    revoked.add(SURGEON.token_id)
    assert store.redeem(t.ticket, "events") is None


def test_tickets_are_bounded_and_stored_hashed(check):
    store = TicketStore(check, max_entries=3, clock=Clock())
    tickets = [store.issue(SURGEON, "events").ticket for _ in range(4)]
    assert len(store) == 3
    assert not any(t in key for key in store._entries for t in tickets)  # only hashes are kept
    assert store.redeem(tickets[0], "events") is None  # the oldest made room
    assert all(store.redeem(t, "events") == SURGEON for t in tickets[1:])


def test_a_viewer_session_lives_while_used_and_dies_idle_old_or_revoked(check, revoked):
    clock = Clock()
    sessions = ViewerSessions(check, idle_s=600.0, max_age_s=3600.0, clock=clock)
    s = sessions.open(SURGEON)
    for _ in range(5):  # used every 9 minutes: alive
        clock.t += 540.0
        assert sessions.principal(s) == SURGEON
    clock.t += 900.0  # 15 min idle
    assert sessions.principal(s) is None

    old = sessions.open(SURGEON)
    for _ in range(7):  # used every 9 minutes, but past its maximum age (1 h) at the 7th
        clock.t += 540.0
        alive = sessions.principal(old)
    assert alive is None

    gone = sessions.open(SURGEON)
    revoked.add(SURGEON.token_id)
    assert sessions.principal(gone) is None
    revoked.clear()
    assert sessions.principal(gone) is None  # forgotten, not just refused once
