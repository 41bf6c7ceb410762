"""A real OpenIGTLink peer for the bridge's tests: pyigtl's own client, keeping every message.

pyigtl's ``OpenIGTLinkClient`` keeps only the latest message per device name, so a STATUS would
hide the TRANSFORM of the same name sent just before it: :class:`RecordingClient` moves each
message it receives into a list as it arrives (the protocol stays pyigtl's). pyigtl 0.3.x knows
no STATUS and cannot unpack POLYDATA (its parser indexes a ``struct.Struct``): both are decoded
here for the test's client only.
"""

from __future__ import annotations

import struct
import threading

import numpy as np
import pyigtl
from pyigtl import MessageBase
from pyigtl.messages import message_type_to_class_constructor

from app.igtl.messages import StatusMessage


class PolyDataIn(MessageBase):
    """``POLYDATA`` as the bridge sends it: points and polygons (no vertices, lines, strips, attributes)."""

    def __init__(self):
        super().__init__()
        self._message_type = "POLYDATA"
        self.points, self.polygons = np.zeros((0, 3)), np.zeros(0, int)
        self._valid_message = True

    def _unpack_content(self, content: bytes) -> None:
        n_points, _, size_v, _, size_l, _, size_p = struct.unpack("> 7I", content[:28])
        offset = 40 + 12 * n_points
        self.points = np.frombuffer(content[40:offset], dtype=">f4").reshape(-1, 3).astype(float)
        offset += size_v + size_l
        self.polygons = np.frombuffer(content[offset : offset + size_p], dtype=">u4").astype(int)

    def triangles(self) -> np.ndarray:
        """(F, 3) vertex indices (every cell of the bridge's meshes is a triangle)."""
        cells = self.polygons.reshape(-1, 4)
        assert np.all(cells[:, 0] == 3), "non-triangle cells"
        return cells[:, 1:]


message_type_to_class_constructor.setdefault("STATUS", StatusMessage)
message_type_to_class_constructor.setdefault("POLYDATA", PolyDataIn)


class RecordingClient(pyigtl.OpenIGTLinkClient):
    """pyigtl's client, every received message kept in order in :attr:`log`."""

    def __init__(self, host: str, port: int):
        self.log: list[MessageBase] = []
        self.log_lock = threading.Lock()
        super().__init__(host=host, port=port)

    def _receive_message_from_socket(self, ssocket):
        got = super()._receive_message_from_socket(ssocket)
        if got:
            with self.lock_incoming_messages:
                messages = list(self.incoming_messages.values())
                self.incoming_messages.clear()
            with self.log_lock:
                self.log.extend(messages)
        return got

    def messages(self, kind: str | None = None, name: str | None = None) -> list[MessageBase]:
        with self.log_lock:
            return [
                m
                for m in self.log
                if (kind is None or m.message_type == kind) and (name is None or m.device_name == name)
            ]

    def latest(self, kind: str, name: str) -> MessageBase | None:
        found = self.messages(kind, name)
        return found[-1] if found else None
