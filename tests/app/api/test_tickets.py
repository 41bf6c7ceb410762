"""``POST /api/v1/tickets`` and the event stream opened with one (``/events?ticket=``): single use,
expiry on a driven clock, a revoked token's ticket refused; ``?token=`` keeps working."""

from __future__ import annotations

import pytest
from starlette.websockets import WebSocketDisconnect

from app.auth import create_token
from app.db import ApiToken

from .service_support import API

EVENTS = API + "/events"


def _ticket(service, role: str = "observer", purpose: str = "events") -> str:
    r = service.post("/tickets", role=role, json={"purpose": purpose})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["purpose"] == purpose and 0 < body["expires_in_s"] <= 60 and body["expires_at"].endswith("+00:00")
    return body["ticket"]


def _refused(service, url: str) -> int:
    with pytest.raises(WebSocketDisconnect) as e, service.client.websocket_connect(url) as ws:
        ws.receive_json()
    return e.value.code


def test_a_ticket_opens_the_event_stream_once_with_its_tokens_role(service):
    ticket = _ticket(service, "surgeon")
    with service.client.websocket_connect(f"{EVENTS}?ticket={ticket}") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["role"] == "surgeon"
    assert _refused(service, f"{EVENTS}?ticket={ticket}") == 4401  # the second use


def test_a_ticket_expires(service):
    """The store's clock is driven: 29 s after issue a ticket opens, 31 s after it does not."""
    store = service.app.state.tickets
    real = store.clock
    now = [real()]
    store.clock = lambda: now[0]
    try:
        early, late = _ticket(service), _ticket(service)
        now[0] += store.ttl_s - 1.0
        with service.client.websocket_connect(f"{EVENTS}?ticket={early}") as ws:
            assert ws.receive_json()["type"] == "hello"
        now[0] += 2.0
        assert _refused(service, f"{EVENTS}?ticket={late}") == 4401
    finally:
        store.clock = real


def test_a_revoked_tokens_ticket_is_refused(service):
    db = service.app.state.db
    token = create_token(db, "surgeon", "soon revoked")
    r = service.client.post(API + "/tickets", headers={"Authorization": f"Bearer {token}"}, json={"purpose": "events"})
    assert r.status_code == 201
    with db.session() as s:
        s.query(ApiToken).filter(ApiToken.label == "soon revoked").one().revoked = True
    assert _refused(service, f"{EVENTS}?ticket={r.json()['ticket']}") == 4401


def test_a_viewer_ticket_does_not_open_the_event_stream(service):
    assert _refused(service, f"{EVENTS}?ticket={_ticket(service, purpose='viewer')}") == 4401


@pytest.mark.parametrize(
    ("headers", "url", "body", "status"),
    [
        ({}, "/tickets", {"purpose": "events"}, 401),
        ({}, "/tickets?token=TOKEN", {"purpose": "events"}, 401),  # only the header issues tickets
        (None, "/tickets", {"purpose": "mode"}, 422),
        (None, "/tickets", {}, 422),
    ],
    ids=["no-token", "token-in-url", "bad-purpose", "no-purpose"],
)
def test_issuing_needs_the_header_and_a_purpose(service, headers, url, body, status):
    headers = service.auth("observer") if headers is None else headers
    r = service.client.post(API + url.replace("TOKEN", service.tokens["observer"]), headers=headers, json=body)
    assert r.status_code == status, r.text


def test_the_token_in_the_url_still_opens_the_stream(service):
    """Documented behaviour others may use (docs/service.md): kept, though the dashboard uses tickets."""
    with service.client.websocket_connect(f"{EVENTS}?token={service.tokens['technician']}") as ws:
        assert ws.receive_json()["role"] == "technician"
