"""The 3D scene's drag gizmo as a teleoperation input (issue 12: "a drag gizmo in the viser scene").

The viewer shows a translation gizmo at the tool in ``tele_surgical``. Dragging it is the hand:
the deadman is held from the drag's start to its end, each move is a delta of the gizmo (scene
metres → mm, camera frame, as the scene's world is the camera frame) sent to the motion controller
like a ``POST /teleop`` message, and while the pointer is held still the viewer's loop keeps the
watchdog fed with zero deltas (a still hand is still a present operator). The drag's end releases
the deadman (the robot holds) and the gizmo goes back to the tool. Pure: the viewer calls it from
viser's callbacks and its loop; a refusal (not tele-surgical, a hand controller configured) is
kept as ``last_refusal`` for the panel, never raised into viser.
"""

from __future__ import annotations

import threading

import numpy as np

from app.errors import ServiceError
from calib_core.errors import HybridCalError

MM_PER_M = 1000.0


class GizmoTeleop:
    """Drag state and the messages it sends to ``motion`` (a :class:`MotionController`)."""

    HEARTBEAT_S = 0.05  # a still, held gizmo sends a zero delta this often (the watchdog is 200 ms)

    def __init__(self, motion, clock):
        self.motion, self.clock = motion, clock
        self._lock = threading.Lock()
        self._last_m: np.ndarray | None = None  # the gizmo's position at the last message (m), while dragging
        self._last_sent = -np.inf
        self._seq = 0
        self.last_refusal: str | None = None

    @property
    def dragging(self) -> bool:
        return self._last_m is not None

    def _send(self, delta_mm, *, deadman: bool) -> None:
        status = self.motion.teleop_status()
        self._seq = max(self._seq, (status.get("seq") or 0)) + 1  # after any other sender's messages
        try:
            self.motion.teleop_message(seq=self._seq, delta_mm=delta_mm, deadman=deadman, clutch=False)
            self.last_refusal = None
        except (ServiceError, HybridCalError) as exc:
            self.last_refusal = str(exc)
        self._last_sent = self.clock()

    def start(self, position_m) -> None:
        """The drag begins at ``position_m`` (3,) scene metres: the deadman is pressed (engages)."""
        with self._lock:
            self._last_m = np.asarray(position_m, float).copy()
            self._send([0.0, 0.0, 0.0], deadman=True)

    def moved(self, position_m) -> None:
        """The gizmo is at ``position_m``: the hand moved by the difference."""
        with self._lock:
            if self._last_m is None:
                return
            p = np.asarray(position_m, float)
            delta = np.clip((p - self._last_m) * MM_PER_M, -50.0, 50.0)
            self._last_m = p.copy()
            self._send(delta.tolist(), deadman=True)

    def heartbeat(self) -> None:
        """From the viewer's loop: a held, still gizmo keeps the operator present."""
        with self._lock:
            if self._last_m is not None and self.clock() - self._last_sent >= self.HEARTBEAT_S:
                self._send([0.0, 0.0, 0.0], deadman=True)

    def end(self) -> None:
        """The drag ends: the deadman is released, the robot holds."""
        with self._lock:
            if self._last_m is None:
                return
            self._last_m = None
            self._send([0.0, 0.0, 0.0], deadman=False)
