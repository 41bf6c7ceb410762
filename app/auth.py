"""Bearer tokens and roles (contract §6).

Tokens are random (256 bits, URL-safe), shown once, and stored as their SHA-256: a leaked
database does not leak a usable token. Roles: ``observer`` (read only), ``technician``
(calibration), ``surgeon`` (modes), ``admin`` (everything). Any authenticated role may trigger
the emergency stop.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from sqlalchemy import select

from calib_core.errors import InputError

from .db import ApiToken, Database
from .db.models import storable_text

ROLES = ("observer", "technician", "surgeon", "admin")
#: A token's label is how the audit log and the stored rows name who acted (``role:label``, in
#: 64-character columns that PostgreSQL holds to their length): at most this long, so the longest
#: role's actor fits.
MAX_LABEL = 64 - len(max(ROLES, key=len)) - 1

#: Which roles may do what. "read" covers every GET; the rest are the mutating actions.
PERMISSIONS: dict[str, frozenset[str]] = {
    "read": frozenset(ROLES),
    "estop": frozenset(ROLES),
    "calibrate": frozenset({"technician", "admin"}),  # sessions, poses, capture, solve, activate
    "mode": frozenset({"surgeon", "admin"}),  # POST /mode
    "takeover": frozenset({"surgeon", "admin"}),  # the handles, and releasing them
    "reset": frozenset({"technician", "admin"}),
    "acknowledge": frozenset({"technician", "surgeon", "admin"}),
    "regions": frozenset({"surgeon", "admin"}),  # the forbidden regions are part of the surgical plan
    "view": frozenset(ROLES),  # what the shared 3D scene shows (the selected pose)
    "register": frozenset({"surgeon", "admin"}),  # bone models, registrations of the anatomy and their decision
    "sim_truth": frozenset({"admin"}),  # the simulator's ground truth (GET /sim/truth, --sim only)
    "pointer": frozenset({"surgeon", "technician", "admin"}),  # pivot-calibrate and digitise with the pointer
    "tasks": frozenset({"surgeon", "admin"}),  # plan, start, pause and abort tasks in active
}


@dataclass(frozen=True)
class Principal:
    token_id: int
    role: str
    label: str

    @property
    def actor(self) -> str:
        """Who acted, as written to the audit log."""
        return f"{self.role}:{self.label or self.token_id}"

    def may(self, action: str) -> bool:
        return self.role in PERMISSIONS[action]


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create_token(db: Database, role: str, label: str = "") -> str:
    """A new token for ``role``; only its hash is stored. Returns the token (show it once)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}: choose one of {', '.join(ROLES)}")
    if len(label) > MAX_LABEL or not storable_text(label):
        raise InputError(f"a token's label is at most {MAX_LABEL} characters, without NUL: {label[:80]!r}")
    token = "hc_" + secrets.token_urlsafe(32)
    with db.session() as s:
        s.add(ApiToken(token_hash=token_hash(token), role=role, label=label))
    return token


def authenticate(db: Database, token: str) -> Principal | None:
    """The principal of a valid, unrevoked token, else None."""
    if not token or len(token) > 256:
        return None
    with db.session() as s:
        row = s.scalar(select(ApiToken).where(ApiToken.token_hash == token_hash(token), ApiToken.revoked.is_(False)))
        return None if row is None else Principal(row.id, row.role, row.label)


def authenticate_id(db: Database, token_id: int) -> Principal | None:
    """The principal of token ``token_id`` if it is still valid (unrevoked), else None: what a
    ticket or a viewer session derived from it checks on each use."""
    with db.session() as s:
        row = s.scalar(select(ApiToken).where(ApiToken.id == token_id, ApiToken.revoked.is_(False)))
        return None if row is None else Principal(row.id, row.role, row.label)


class TokenCache:
    """Valid tokens seen in the last ``ttl_s`` seconds, so a request costs a dict lookup instead of
    a database query (~0.5 ms on SQLite). A revoked token stops working within ``ttl_s``; unknown
    tokens are never cached (a flood of random tokens cannot grow it)."""

    def __init__(
        self, db: Database, ttl_s: float = 5.0, max_entries: int = 1024, *, clock: Callable[[], float] = time.monotonic
    ):
        self.db, self.ttl_s, self.max_entries, self.clock = db, ttl_s, max_entries, clock
        self._hits: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def cached(self, token: str) -> Principal | None:
        """The principal of a token validated within ``ttl_s``, without the database; else None."""
        if not token or len(token) > 256:
            return None
        hit = self._hits.get(token_hash(token))
        return hit[0] if hit is not None and hit[1] > self.clock() else None

    def authenticate(self, token: str) -> Principal | None:
        """The token's principal: from the cache, else from the database (a blocking query)."""
        if not token or len(token) > 256:
            return None
        hit = self.cached(token)
        if hit is not None:
            return hit
        key, now = token_hash(token), self.clock()
        principal = authenticate(self.db, token)
        with self._lock:
            if principal is None:
                self._hits.pop(key, None)
            else:
                if len(self._hits) >= self.max_entries:
                    self._hits.clear()
                self._hits[key] = (principal, now + self.ttl_s)
        return principal
