"""The live event stream ``WS /api/v1/events`` (docs/service.md, "Events")."""

from __future__ import annotations

import time

import pytest
from starlette.websockets import WebSocketDisconnect

from app.supervisor import TABLE, Event, Mode

from .service_support import API, simulated_poses

pytestmark = pytest.mark.usefixtures("restore")

URL = API + "/events"


def _until(ws, type_: str, *, timeout_s: float = 5.0, **match) -> dict:
    """The first message of ``type_`` (with the ``match`` fields) within ``timeout_s``; tool events
    arrive at 10 Hz, so ``receive_json`` never blocks for long."""
    deadline = time.monotonic() + timeout_s
    seen = []
    while time.monotonic() < deadline:
        msg = ws.receive_json()
        if msg["type"] == type_ and all(msg.get(k) == v for k, v in match.items()):
            return msg
        seen.append(msg["type"])
    pytest.fail(f"no {type_} event {match} within {timeout_s} s; saw {sorted(set(seen))}")


@pytest.mark.parametrize(
    "query", ["", "?token=", "?token=hc_wrong", "?token=Bearer%20x"], ids=["none", "empty", "wrong", "scheme"]
)
def test_rejected_without_a_valid_token(service, query):
    with pytest.raises(WebSocketDisconnect) as e, service.client.websocket_connect(URL + query) as ws:
        ws.receive_json()
    assert e.value.code == 4401


def test_rejected_with_a_wrong_header(service):
    with (
        pytest.raises(WebSocketDisconnect) as e,
        service.client.websocket_connect(URL, headers={"Authorization": "Bearer hc_wrong"}) as ws,
    ):
        ws.receive_json()
    assert e.value.code == 4401


def test_hello_with_the_mode_then_a_mode_event_after_estop(service):
    with service.client.websocket_connect(f"{URL}?token={service.tokens['observer']}") as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and hello["role"] == "observer"
        assert hello["mode"]["mode"] == service.mode() == "standby"
        assert set(hello["mode"]) >= {"mode", "since", "reason", "allowed"}
        tool = _until(ws, "tool")
        assert tool["tracking_fresh"] is True and len(tool["position_mm"]) == 3

        r = service.post("/mode/estop", role="observer", json={"reason": "ws test"})
        assert r.status_code == 200
        msg = _until(ws, "mode")
        assert msg["mode"] == "fault" and msg["previous"] == "standby" and msg["event"] == "estop"
        assert msg["reason"] == f"{TABLE[Mode.STANDBY, Event.ESTOP].reason} (ws test)"
        assert isinstance(msg["seq"], int) and isinstance(msg["time"], float)

        service.to_standby()
        msg = _until(ws, "mode")
        assert msg["mode"] == "standby" and msg["previous"] == "fault" and msg["event"] == "reset"


def test_header_token_and_region_and_pose_events(service):
    with service.client.websocket_connect(URL, headers=service.auth("surgeon")) as ws:
        assert ws.receive_json()["type"] == "hello"
        r = service.post(
            "/regions",
            role="surgeon",
            json={"name": "w", "kind": "sphere", "params": {"centre": [0, 0, 9e3], "radius": 1}},
        )
        assert r.status_code == 201
        rid = r.json()["id"]
        assert _until(ws, "regions", change="created")["id"] == rid
        assert service.delete(f"/regions/{rid}", role="surgeon").status_code == 204
        assert _until(ws, "regions", change="deleted")["id"] == rid

        sid = service.new_session()
        assert service.post(f"/calibrations/{sid}/poses", json=simulated_poses(3)[0]).status_code == 201
        msg = _until(ws, "pose", session=sid)
        assert msg["index"] == 0 and msg["source"] == "api"


def test_a_revoked_tokens_open_stream_is_closed_and_its_teleop_refused(service, monkeypatch):
    """A token revoked while its stream is open (a surgeon's, which could teleoperate over it)
    loses the stream at the next re-check: closed with 4401, as the viewer's socket is."""
    from app.api.routes import events
    from app.auth import create_token
    from app.db import ApiToken

    monkeypatch.setattr(events, "RECHECK_S", 0.2)  # the service's own knob, shortened for the test
    db = service.app.state.db
    token = create_token(db, "surgeon", label="revoked while streaming")
    with service.client.websocket_connect(URL, headers={"Authorization": f"Bearer {token}"}) as ws:
        assert ws.receive_json()["type"] == "hello"
        _until(ws, "tool")  # the stream runs (tool events at 10 Hz)
        with db.session() as s:
            s.query(ApiToken).filter(ApiToken.label == "revoked while streaming").update({"revoked": True})
        deadline = time.monotonic() + 10
        with pytest.raises(WebSocketDisconnect) as e:
            while time.monotonic() < deadline:
                ws.receive_json()
        assert e.value.code == 4401, e.value
