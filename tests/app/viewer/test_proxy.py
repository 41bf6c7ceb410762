"""``/viewer/``: the real viser server of a running service, reached only through the service's
proxy and its authentication (contract §11; app/viewer/proxy.py).

One in-process service (the real lifespan, a real viser server on a loopback port, the stepped
simulator) started with ``host="0.0.0.0"``: viser must still listen on loopback only. The client
side speaks viser's own protocol (its subprotocol, msgpack messages) through the proxy.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import viser
from starlette.websockets import WebSocketDisconnect

from app.auth import create_token
from app.db import ApiToken
from app.tickets import ViewerSessions
from app.viewer import proxy

from ..api.service_support import API, Service, free_port, running_service

SUBPROTOCOL = f"viser-v{viser.__version__}"
INDEX = Path(viser.__file__).parent / "client" / "build" / "index.html"
GIZMO = "/camera/teleop_gizmo"


@pytest.fixture(scope="module")
def svc(tmp_path_factory) -> Iterator[Service]:
    with running_service(tmp_path_factory.mktemp("proxy"), viewer_port=free_port(), host="0.0.0.0") as s:
        yield s


def _listening(port: int) -> list[str]:
    """Local addresses of the sockets listening on ``port`` (Linux: /proc/net/tcp and tcp6)."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, _, hex_port = local.partition(":")
            if state == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                found.append(address)
    return found


def test_viser_listens_on_loopback_only_whatever_the_host(svc):
    assert svc.settings.host == "0.0.0.0"
    port = svc.app.state.viewer.port
    assert _listening(port) == ["0100007F"], f"viser's port {port} listens on {_listening(port)}"  # 127.0.0.1


def test_get_viewer_reports_the_proxied_path(svc):
    body = svc.get("/viewer").json()
    assert body["path"] == "/viewer/" and body["port"] == svc.app.state.viewer.port


def test_401_without_credentials(svc):
    for url in ("/viewer/", "/viewer/index.html", "/viewer/?ticket=hct_forged", "/viewer/?token=x"):
        r = svc.client.get(url)
        assert r.status_code == 401 and r.json()["code"] == "unauthorized", (url, r.text)
    svc.client.cookies.set(ViewerSessions.COOKIE, "forged", path=ViewerSessions.PATH)
    try:
        assert svc.client.get("/viewer/").status_code == 401
    finally:
        svc.client.cookies.clear()
    for url in ("/viewer", f"/viewer?token={svc.tokens['admin']}"):  # no token in a URL, here
        with pytest.raises(WebSocketDisconnect) as e, svc.client.websocket_connect(url, subprotocols=[SUBPROTOCOL]):
            pass
        assert e.value.code == 4401


def test_the_page_with_a_bearer_header_is_vipers_own(svc):
    r = svc.client.get("/viewer/", headers=svc.auth("observer"))
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert r.content == INDEX.read_bytes()  # streamed through, gzip on the wire (httpx decodes it)
    assert r.headers["cache-control"] == "no-store"
    assert svc.client.get("/viewer/missing.js", headers=svc.auth("observer")).status_code == 404  # viser's 404
    r = svc.client.get("/viewer?x=1", headers=svc.auth("observer"), follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "viewer/?x=1"


def test_a_ticket_is_exchanged_once_for_a_cookie_that_opens_page_and_websocket(svc):
    ticket = svc.post("/tickets", role="observer", json={"purpose": "viewer"}).json()["ticket"]
    try:
        r = svc.client.get(f"/viewer/?ticket={ticket}", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "./"  # the ticket leaves the URL
        cookie = r.headers["set-cookie"]
        for attribute in ("HttpOnly", "SameSite=strict", "Path=/viewer;"):
            assert attribute.lower() in cookie.lower() + ";", cookie
        page = svc.client.get("/viewer/")  # with the cookie only
        assert page.status_code == 200 and page.content == INDEX.read_bytes()
        before = len(svc.app.state.viewer.server.get_clients())
        with svc.client.websocket_connect("/viewer", subprotocols=[SUBPROTOCOL]) as ws:
            assert ws.accepted_subprotocol == SUBPROTOCOL
            assert len(ws.receive_bytes()) > 0  # the scene, from the real viser server
            _send(ws, CAMERA)
            svc.wait_for(lambda: len(svc.app.state.viewer.server.get_clients()) == before + 1, what="viser's client")
            _leave(svc, ws, before)
    finally:
        svc.client.cookies.clear()
    again = svc.client.get(f"/viewer/?ticket={ticket}", follow_redirects=False)
    assert again.status_code == 401  # single use
    events_ticket = svc.post("/tickets", role="observer", json={"purpose": "events"}).json()["ticket"]
    assert svc.client.get(f"/viewer/?ticket={events_ticket}").status_code == 401  # not for the viewer


def _send(ws, message: dict) -> None:
    ws.send_bytes(msgspec.msgpack.encode(message))


#: What viser's client sends first: viser counts a client as connected from its first camera.
CAMERA = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [0.0, 0.0, -1.0],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 600,
    "image_width": 800,
    "look_at": [0.0, 0.0, 0.0],
    "up_direction": [0.0, -1.0, 0.0],
}


def _leave(svc: Service, ws, clients_before: int) -> None:
    """Close from the client side and wait until the proxy has closed its connection to viser
    (viser's client count back): the test client cancels a handler still running at its exit."""
    ws.close()
    server = svc.app.state.viewer.server
    svc.wait_for(lambda: len(server.get_clients()) == clients_before, timeout_s=30, what="the proxy closing")


def test_an_observers_gizmo_drag_is_dropped_a_surgeons_passes(svc, caplog):
    """In tele_surgical (the gizmo is live): the observer's drag start never reaches it, the same
    message from a surgeon does; the observer's panel change (``view``) passes."""
    viewer = svc.app.state.viewer
    magnification = viewer.gui_magnification
    uuid = magnification._impl.uuid
    caplog.set_level(logging.WARNING, logger="hybridcal.viewer")
    assert svc.post("/mode/takeover", role="surgeon", json={"reason": "proxy test"}).status_code == 200
    before = len(viewer.server.get_clients())
    try:
        with svc.client.websocket_connect("/viewer", headers=svc.auth("observer"), subprotocols=[SUBPROTOCOL]) as ws:
            ws.receive_bytes()
            _send(ws, CAMERA)
            _send(ws, {"type": "TransformControlsDragStartMessage", "name": GIZMO, "owner": ""})
            _send(ws, {"type": "ShareUrlRequest"})
            _send(ws, {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": "10"}})  # view: passes
            svc.wait_for(lambda: magnification.value == "10", timeout_s=30, what="the observer's GUI update")
            assert not viewer.gizmo.dragging, "an observer's drag reached the teleoperation gizmo"
            _leave(svc, ws, before)
        dropped = [r.getMessage() for r in caplog.records if "dropped a message from observer" in r.getMessage()]
        assert any("TransformControlsDragStartMessage needs the takeover action" in m for m in dropped), dropped
        assert any("ShareUrlRequest is not accepted" in m for m in dropped), dropped

        with svc.client.websocket_connect("/viewer", headers=svc.auth("surgeon"), subprotocols=[SUBPROTOCOL]) as ws:
            ws.receive_bytes()
            _send(ws, CAMERA)
            _send(ws, {"type": "TransformControlsDragStartMessage", "name": GIZMO, "owner": ""})
            svc.wait_for(lambda: viewer.gizmo.dragging, timeout_s=30, what="the surgeon's drag start")
            _send(ws, {"type": "TransformControlsDragEndMessage", "name": GIZMO, "owner": ""})
            svc.wait_for(lambda: not viewer.gizmo.dragging, timeout_s=30, what="the surgeon's drag end")
            _leave(svc, ws, before)
    finally:
        magnification.value = "100"
        svc.to_standby()


def test_a_revoked_token_loses_its_open_viewer(svc, monkeypatch):
    monkeypatch.setattr(proxy, "RECHECK_S", 0.1)
    db = svc.app.state.db
    token = create_token(db, "surgeon", "viewer soon revoked")
    server = svc.app.state.viewer.server
    before = len(server.get_clients())
    headers = {"Authorization": f"Bearer {token}"}
    with svc.client.websocket_connect("/viewer", headers=headers, subprotocols=[SUBPROTOCOL]) as ws:
        ws.receive_bytes()
        _send(ws, CAMERA)  # a "read" message: passes, and viser counts the client from it
        svc.wait_for(lambda: len(server.get_clients()) == before + 1, timeout_s=30, what="the client at viser")
        with db.session() as s:
            s.query(ApiToken).filter(ApiToken.label == "viewer soon revoked").one().revoked = True
        svc.wait_for(lambda: len(server.get_clients()) == before, timeout_s=30, what="the revoked client gone")
        with pytest.raises(WebSocketDisconnect) as e:
            while True:  # what viser sent before the close, then the close
                ws.receive_bytes()
        assert e.value.code == 4401
    assert svc.client.get(f"{API}/viewer", headers=headers).status_code in (200, 401)  # the 5 s token cache
