"""Short-lived credentials derived from a bearer token, for what a browser cannot send a header on.

- :class:`TicketStore`: single-use tickets (≈30 s) for a WebSocket (``/api/v1/events?ticket=``)
  or an iframe's first load (``/viewer/?ticket=``). ``POST /api/v1/tickets`` issues them from a
  bearer header, so no token ends up in a URL (and in every proxy's access log). A ticket opens one
  connection, once; a used, expired or unknown one is refused, and so is the ticket of a token
  revoked since (checked in the database when it is redeemed).
- :class:`ViewerSessions`: what a ``/viewer/`` ticket is exchanged for: an HttpOnly cookie scoped to
  ``/viewer`` (the viser page's WebSocket and any asset it loads carry no ticket). A session dies
  after :attr:`ViewerSessions.IDLE_S` without use (an open viewer WebSocket keeps it in use), after
  :attr:`ViewerSessions.MAX_AGE_S` in any case, and with its token (checked on every use).

Both keep only the SHA-256 of what they hand out (a memory dump leaks nothing usable), are bounded
in number (a flood of requests cannot grow them: the oldest entries go first) and live in memory:
a restart of the service invalidates them (the dashboard fetches new ones). Times are on an
injected monotonic ``clock`` (tests drive it); ``expires_at`` is reported in wall-clock time.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from .auth import Principal

PURPOSES = ("events", "viewer")  # what a ticket may open: the event stream, or the 3D viewer's page

#: ``check(token_id)``: the principal of that token if it is still valid (not revoked), else None.
TokenCheck = Callable[[int], Principal | None]


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


@dataclass(frozen=True)
class Ticket:
    """A ticket as issued: the secret (shown once), what it opens, when it expires."""

    ticket: str
    purpose: str
    expires_at: datetime  # UTC, wall clock
    expires_in_s: float


@dataclass
class _Entry:
    principal: Principal
    purpose: str
    expires: float  # on the store's clock
    last_used: float = 0.0


class _Bounded:
    """Entries by hash, oldest first, at most ``max_entries`` (the oldest is evicted)."""

    def __init__(self, max_entries: int, clock: Callable[[], float]):
        self.max_entries, self.clock = max_entries, clock
        self._entries: OrderedDict[str, _Entry] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    def _put(self, key: str, entry: _Entry) -> None:
        with self._lock:
            now = self.clock()
            for k in [k for k, e in self._entries.items() if e.expires <= now]:
                del self._entries[k]
            while len(self._entries) >= self.max_entries:
                self._entries.popitem(last=False)
            self._entries[key] = entry


class TicketStore(_Bounded):
    """Single-use tickets bound to a token (its id and role), valid ``ttl_s`` seconds."""

    TTL_S = 30.0  # enough for a page to open its WebSocket or load its iframe, on a slow machine
    MAX_ENTRIES = 1024

    def __init__(
        self,
        check: TokenCheck,
        *,
        ttl_s: float = TTL_S,
        max_entries: int = MAX_ENTRIES,
        clock: Callable[[], float] = time.monotonic,
    ):
        super().__init__(max_entries, clock)
        self.check, self.ttl_s = check, ttl_s

    def issue(self, principal: Principal, purpose: str) -> Ticket:
        """A new ticket for ``principal`` that opens ``purpose`` (one of :data:`PURPOSES`) once."""
        if purpose not in PURPOSES:
            raise ValueError(f"unknown ticket purpose {purpose!r}: one of {', '.join(PURPOSES)}")
        secret = "hct_" + secrets.token_urlsafe(24)
        self._put(_hash(secret), _Entry(principal, purpose, self.clock() + self.ttl_s))
        expires_at = datetime.now(UTC).replace(microsecond=0) + timedelta(seconds=self.ttl_s)
        return Ticket(secret, purpose, expires_at, self.ttl_s)

    def redeem(self, ticket: str, purpose: str) -> Principal | None:
        """The principal of a valid ticket for ``purpose``, consumed (a second use gets None); None
        for an unknown, used, expired or other-purpose ticket, or one whose token was revoked since.
        Blocking (the revocation check queries the database): call it off the event loop."""
        if not ticket or len(ticket) > 256:
            return None
        with self._lock:
            entry = self._entries.pop(_hash(ticket), None)  # used or not, it is gone now
        if entry is None or entry.purpose != purpose or entry.expires <= self.clock():
            return None
        return self.check(entry.principal.token_id)


class ViewerSessions(_Bounded):
    """The ``/viewer`` cookie's sessions: bound to a token, ended by idleness, age or revocation."""

    COOKIE = "hybridcal_viewer"
    PATH = "/viewer"  # matches /viewer (the page's WebSocket: viser drops the trailing slash) and /viewer/…
    IDLE_S = 600.0  # no request and no open WebSocket for 10 min: the session ends
    MAX_AGE_S = 12 * 3600.0  # a shift, at most: the cookie's Max-Age too
    MAX_ENTRIES = 256

    def __init__(
        self,
        check: TokenCheck,
        *,
        idle_s: float = IDLE_S,
        max_age_s: float = MAX_AGE_S,
        max_entries: int = MAX_ENTRIES,
        clock: Callable[[], float] = time.monotonic,
    ):
        super().__init__(max_entries, clock)
        self.check, self.idle_s, self.max_age_s = check, idle_s, max_age_s

    def open(self, principal: Principal) -> str:
        """A new session for ``principal``: the cookie's value (shown once)."""
        secret = secrets.token_urlsafe(32)
        now = self.clock()
        self._put(_hash(secret), _Entry(principal, "viewer", now + self.max_age_s, last_used=now))
        return secret

    def principal(self, secret: str) -> Principal | None:
        """The principal of a live session (its use renews it), else None (and an ended session is
        forgotten). Blocking (the token's check queries the database): off the event loop."""
        if not secret or len(secret) > 256:
            return None
        key, now = _hash(secret), self.clock()
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None and (entry.expires <= now or now - entry.last_used > self.idle_s):
                del self._entries[key]
                entry = None
        if entry is None:
            return None
        principal = self.check(entry.principal.token_id)
        with self._lock:
            if principal is None:
                self._entries.pop(key, None)
            else:
                entry.last_used = now
        return principal
