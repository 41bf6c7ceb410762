"""The event stream's handler ends when its client goes away, even when no event comes
(docs/service.md, "Stopping": an idle handler once sat in ``queue.get()`` for ever).

A real uvicorn server in a thread (the TestClient cancels the handler when its client leaves,
which would hide the bug); the runtime is stopped, so no tool events keep the stream busy.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import uvicorn
from websockets.sync.client import connect

from app.auth import create_token
from app.db import open_database
from app.main import create_app
from app.settings import Settings


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_idle_stream_ends_when_the_client_goes_away(tmp_path):
    settings = Settings(data_dir=tmp_path, sim=True, viewer_port=0)
    db = open_database(settings.url)
    token = create_token(db, "observer", label="idle stream")
    db.close()
    app = create_app(settings)
    port = _free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)  # no signal handlers off the main thread
    thread.start()
    try:
        deadline = time.monotonic() + 90
        while not server.started:
            assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
            time.sleep(0.05)
        app.state.runtime.stop()  # no ticks, no tool events: after its hello the stream is idle
        hub = app.state.hub
        with connect(f"ws://127.0.0.1:{port}/api/v1/events?token={token}", open_timeout=30) as ws:
            assert json.loads(ws.recv(timeout=30))["type"] == "hello"
            assert hub.subscribers == 1
        deadline = time.monotonic() + 5.0
        while hub.subscribers and time.monotonic() < deadline:
            time.sleep(0.02)
        assert hub.subscribers == 0, "the handler did not notice its client leave"
    finally:
        server.should_exit = True
        thread.join(30)
