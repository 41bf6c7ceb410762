"""``hybridcal serve --sim --igtl-port P``: the OpenIGTLink bridge in the real process streams to a
real client (pyigtl's), and a SIGTERM to the process group still ends everything within the 5 s
the service promises (docs/service.md, "Stopping"), with the client connected."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from tests.app.igtl.igtl_support import RecordingClient

from .process_support import HYBRIDCAL, Server, free_port, wait_until
from .test_process_signals import _check_stopped

pytestmark = pytest.mark.xdist_group("tests/e2e/process/test_process_signals.py")  # one heavy group, not two


class IgtlServer(Server):
    def start(self) -> IgtlServer:
        self.igtl_port = free_port()
        args = ["serve", "--sim", "--port", str(self.port), "--viewer-port", str(self.viewer_port)]
        args += ["--data-dir", str(self.data_dir), "--igtl-port", str(self.igtl_port)]
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [*HYBRIDCAL, *args], env=self.env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True
        )
        return self


def test_serve_with_the_bridge_streams_and_stops_on_sigterm_within_its_budget(tmp_path):
    srv = IgtlServer(tmp_path / "data", log=tmp_path / "server.log").start()
    try:
        srv.wait_ready()
        client = RecordingClient("127.0.0.1", srv.igtl_port)
        try:
            assert wait_until(lambda: len(client.messages("TRANSFORM", "ToolTipToCamera")) >= 5, 60.0), srv.log_text()
            t0 = time.monotonic()
            os.killpg(srv.proc.pid, signal.SIGTERM)
            _check_stopped(srv, "SIGTERM", "group", t0)
        finally:
            client.stop()
        assert "Traceback" not in srv.log_text(), srv.log_text()[-3000:]
    finally:
        srv.kill_group()
