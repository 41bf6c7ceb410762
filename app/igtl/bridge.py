"""The OpenIGTLink bridge: the robot's state to 3D Slicer or PLUS, planned paths back as proposals.

One thread of its own (``hybridcal-igtl``) listens on ``Settings.igtl_host:igtl_port`` (loopback
by default) and serves one client at a time; a new connection replaces the one before (a Slicer
that reconnects after a crash must not wait for the dead connection's timeout). It *reads* the
runtime through its accessors — the last tracked frame, the calibration, registration and regions
in force, the mode and alarms — and never runs on, waits for, or locks out the supervisor's tick:
sends are non-blocking, into a bounded queue that drops its oldest message when the client does
not keep up (counted), and a client that accepts nothing for :data:`STALL_S` is disconnected.

Why not pyigtl's ``OpenIGTLinkServer``: it installs SIGINT/SIGTERM handlers when built (which
fails outside the main thread and would replace the service's own shutdown), its ``sendall``
blocks, and its receiver drops unknown or broken messages without saying so. The wire format is
pyigtl's (its message classes, header parser and CRC-64); only the socket loop is ours.

Sent (device names in :data:`app.igtl.messages.DEVICES`): on every tracked frame
``ToolTipToCamera`` and ``PlatformToCamera`` with a STATUS each; on connect and on change
``SerialBaseToCamera`` (T_a), ``ModelToCamera``, the mode and alarms (STRING + STATUS) and the
forbidden regions and bone model (POLYDATA). Received: ``POINT`` lists become *task proposals*
(:meth:`MotionController.create_task`, origin ``"igtl"``): planned, never started — only the
surgeon's Start in the dashboard runs one. Everything else is logged once per kind, dropped and
counted (``GET /api/v1/igtl``).
"""

from __future__ import annotations

import logging
import selectors
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pyigtl import MessageBase, PointMessage
from pyigtl.messages import CRC64

from app.errors import ServiceError
from app.igtl import messages as m
from calib_core.errors import HybridCalError

log = logging.getLogger("hybridcal.igtl")

HEADER = MessageBase.IGTL_HEADER_SIZE  # 58 bytes
MAX_BODY = 16 * 1024 * 1024  # a larger announced body is not a message the bridge takes: the client is dropped
POINT_BYTES = 136  # one POINT element: name 64, group 32, rgba 4, xyz 12, diameter 4, owner 20
OUT_QUEUE = 256  # messages waiting for a slow client; the oldest go first (counted in send_dropped)
# The kernel's share of the backlog: small, so that what waits is in our queue (oldest dropped), not stale in its.
SEND_BUFFER = 64 * 1024
STALL_S = 5.0  # real seconds without a byte accepted while messages wait: the client is disconnected
IDLE_POLL_S = 0.05  # no client: how often the thread looks up (stop, a new connection)
POLL_S = 0.005  # with a client: the loop's period at most (a new frame is sent within it)
SLOW_STATE_S = 0.1  # mode, alarms, calibration, registration, regions: looked at 10 times a second
DEFAULT_SPEED_MM_S = 2.0  # a proposal's speed (POST /tasks's default); the surgeon sees it before Start
MODEL_SUFFIX = "InModel"  # a POINT device named ...InModel is in the model (CT) frame; any other, the camera's


@dataclass
class _Client:
    sock: socket.socket
    peer: str
    rbuf: bytearray = field(default_factory=bytearray)
    out: deque = field(default_factory=lambda: deque(maxlen=OUT_QUEUE))
    partial: memoryview | None = None  # the message being written (never dropped half sent)
    last_progress: float = field(default_factory=time.monotonic)


class IgtlBridge:
    """The bridge for one runtime (:class:`app.runtime.Runtime`). ``registrations`` and ``models``
    (the services) give the bone model of the registration in force; without them none is sent."""

    def __init__(self, runtime, *, host: str = "127.0.0.1", port: int = 18944, registrations=None, models=None):
        self.rt, self.host, self.port = runtime, host, port
        self.registrations, self.models = registrations, models
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._client: _Client | None = None
        self._lock = threading.Lock()  # the counters, against status() from a request
        self.counts = {"connections": 0, "sent": 0, "received": 0, "dropped": 0, "send_dropped": 0, "proposals": 0}
        self.last_error: dict | None = None
        self._logged_kinds: set[str] = set()
        self._reset_sent()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Listen (OSError if the address is taken) and start the bridge's thread."""
        sock = socket.create_server((self.host, self.port), reuse_port=False)
        sock.setblocking(False)
        self._listener = sock
        self.port = sock.getsockname()[1]  # port 0: the one the system chose
        self._thread = threading.Thread(target=self._run, name="hybridcal-igtl", daemon=True)
        self._thread.start()
        log.info("OpenIGTLink bridge listening on %s:%d", self.host, self.port)

    STOP_JOIN_S = 0.5

    def stop(self) -> None:
        """Stop the thread and close the sockets; bounded (the loop wakes every 50 ms at most)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.STOP_JOIN_S)
        self._drop_client(None)
        if self._listener is not None:
            self._listener.close()

    def status(self) -> dict:
        """``GET /api/v1/igtl``: where it listens, the client, the counts, the last error."""
        c = self._client
        with self._lock:
            counts = dict(self.counts)
            last = None if self.last_error is None else dict(self.last_error)
        return {
            "enabled": True,
            "host": self.host,
            "port": self.port,
            "listening": self._thread is not None and self._thread.is_alive(),
            "client_connected": c is not None,
            "client": None if c is None else c.peer,
            **counts,
            "queued": 0 if c is None else len(c.out),
            "last_error": last,
        }

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._listener, selectors.EVENT_READ)
        next_slow = 0.0
        try:
            while not self._stop.is_set():
                c = self._client
                try:
                    if c is not None:
                        sel.modify(c.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if c.out or c.partial else 0))
                    for key, _ in sel.select(IDLE_POLL_S if c is None else POLL_S):
                        if key.fileobj is self._listener:
                            self._accept(sel)
                        elif self._client is not None and key.fileobj is self._client.sock:
                            self._read(sel)
                    if self._client is None:
                        continue
                    self._send_frame()
                    now = time.monotonic()
                    if now >= next_slow:
                        next_slow = now + SLOW_STATE_S
                        self._send_slow_state()
                    self._write(sel)
                except Exception as exc:  # a bug must not end the bridge (nor ever reach the tick): drop the client
                    log.exception("OpenIGTLink bridge: unexpected error (the client is disconnected)")
                    self._error(f"unexpected error: {exc}")
                    self._drop_client(sel)
        finally:
            sel.close()

    def _accept(self, sel) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        if self._client is not None:
            log.info("OpenIGTLink: %s replaces %s", f"{addr[0]}:{addr[1]}", self._client.peer)
            self._drop_client(sel)
        sock.setblocking(False)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._client = _Client(sock, f"{addr[0]}:{addr[1]}")
        sel.register(sock, selectors.EVENT_READ)
        with self._lock:
            self.counts["connections"] += 1
        log.info("OpenIGTLink client %s connected", self._client.peer)
        self._reset_sent()  # a new client gets everything: transforms, status, meshes

    def _drop_client(self, sel, reason: str = "") -> None:
        c, self._client = self._client, None
        if c is None:
            return
        if reason:
            log.info("OpenIGTLink client %s disconnected: %s", c.peer, reason)
        if sel is not None:
            try:
                sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
        try:
            c.sock.close()
        except OSError:
            pass

    def _error(self, reason: str) -> None:
        with self._lock:
            self.last_error = {"time": time.time(), "reason": reason}

    def _dropped(self, kind: str, reason: str) -> None:
        """A received message not taken: counted, its reason kept; logged once per kind."""
        with self._lock:
            self.counts["dropped"] += 1
        self._error(reason)
        if kind not in self._logged_kinds:
            self._logged_kinds.add(kind)
            log.warning("OpenIGTLink: dropped %s (further ones are counted, not logged)", reason)

    # ------------------------------------------------------------------ receiving
    def _read(self, sel) -> None:
        c = self._client
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop_client(sel, f"receive failed: {exc}")
            return
        if not data:
            self._drop_client(sel, "closed by the client")
            return
        c.rbuf += data
        while len(c.rbuf) >= HEADER:
            try:
                header = MessageBase.parse_header(bytes(c.rbuf[:HEADER]))
            except (UnicodeDecodeError, struct.error) as exc:
                # The framing itself is lost: nothing after it can be trusted.
                self._dropped("header", f"an unreadable header from {c.peer} ({exc}): disconnected")
                self._drop_client(sel)
                return
            size = header["body_size"]
            if size > MAX_BODY:
                self._dropped("size", f"a {header['message_type'] or '?'} message of {size} bytes from {c.peer} "
                              f"(over {MAX_BODY}): disconnected")  # fmt: skip
                self._drop_client(sel)
                return
            if len(c.rbuf) < HEADER + size:
                return
            (crc,) = struct.unpack("> Q", bytes(c.rbuf[50:HEADER]))
            body = bytes(c.rbuf[HEADER : HEADER + size])
            del c.rbuf[: HEADER + size]
            self._message(header, body, crc)

    def _message(self, header: dict, body: bytes, crc: int) -> None:
        kind, device = header["message_type"], header["device_name"]
        what = f"{kind or '?'} message {device!r}"
        if CRC64(body) != crc:
            self._dropped(f"crc:{kind}", f"a {what} with a wrong CRC-64")
            return
        if kind != "POINT":
            self._dropped(f"type:{kind}", f"a {what}: the robot takes only POINT lists (task proposals)")
            return
        msg = PointMessage()
        if not body or len(body) % POINT_BYTES:
            self._dropped("point", f"a {what} of {len(body)} bytes: not a whole number of points")
            return
        try:
            msg.unpack(header, body)
        except Exception as exc:  # pyigtl raises whatever struct or decode raise
            self._dropped("point", f"a {what} that does not unpack ({exc})")
            return
        with self._lock:
            self.counts["received"] += 1
        self._propose(device, np.asarray(msg.positions, float))

    def _propose(self, device: str, points: np.ndarray) -> None:
        """A POINT list as a planned task (origin ``igtl``); the answer to the client is a
        STATUS of the same device name. One point: the path from the tool now to it."""
        frame = "model" if device.endswith(MODEL_SUFFIX) else "camera"
        rt, c = self.rt, self._client
        name = device[:64] or "points"
        try:
            if len(points) == 1:
                points = np.vstack([self._tool_in(frame), points])
            task = rt.motion.create_task(
                frame=frame,
                points=points,
                speed_mm_s=DEFAULT_SPEED_MM_S,
                name=f"3D Slicer: {name}",
                actor=f"igtl:{c.peer if c else '?'}",
                origin="igtl",
            )
        except Exception as exc:  # the planner's refusals (and a bug) are said back, never raised on
            if not isinstance(exc, HybridCalError | ServiceError | ValueError):
                log.exception("OpenIGTLink: planning a proposal failed")
            reason = f"proposal {device!r} ({len(points)} point(s), {frame} frame) refused: {exc}"
            self._dropped("proposal", reason)
            self._queue(m.status_message(device[: m.NAME_BYTES], m.STATUS_CONFIG_ERROR, reason[:1000],
                                         error_name="refused"))  # fmt: skip
            return
        with self._lock:
            self.counts["proposals"] += 1
        log.info("OpenIGTLink: %s proposed task %d (%s frame): it waits for the surgeon's start", c and c.peer, task.id,
                 frame)  # fmt: skip
        self._queue(m.status_message(device[: m.NAME_BYTES], m.STATUS_OK,
                                     f"task {task.id} planned: a surgeon starts it from the dashboard"))  # fmt: skip

    def _tool_in(self, frame: str) -> np.ndarray:
        """The tracked tool now (3,) in ``frame`` (mm): a single target's path starts there."""
        sup = self.rt.supervisor
        T_tracked = self.rt.tracked_pose(max_age_s=sup.config.max_pose_age_s)
        if T_tracked is None:
            raise ValueError("a single target needs the tool tracked now (the path starts at the tool): it is not")
        p = T_tracked[:3, :3] @ np.asarray(self.rt.robot.tool_point, float) + T_tracked[:3, 3]
        if frame == "model":
            reg = sup.registration
            if reg is None:
                raise ValueError("a model-frame target needs a registration of the anatomy in force")
            T = reg.T_camera_model
            return T[:3, :3].T @ (p - T[:3, 3])
        return p

    # ------------------------------------------------------------------ sending
    def _reset_sent(self) -> None:
        """Forget what was sent: the next loop sends every slow state again (a new client)."""
        self._sent_track = None
        self._stale_said = False
        self._sent: dict[str, object] = {}

    def _queue(self, msg) -> None:
        c = self._client
        if c is None:
            return
        if len(c.out) == c.out.maxlen:  # deque(maxlen) drops the oldest: count it
            with self._lock:
                self.counts["send_dropped"] += 1
        c.out.append(msg.pack())

    def _wall(self, t: float) -> float:
        """A time of the runtime's clock (s) on the wall clock (Unix s), for the header's timestamp."""
        return time.time() - (self.rt.clock() - t)

    def _send_frame(self) -> None:
        """A new tracked frame: the tool tip and the platform (TRANSFORM + STATUS each); a frame
        that tracked nothing, or none for the pose-age limit: STATUS NOT_READY with the reason."""
        rt = self.rt
        tp = rt.last_track
        if tp is None:
            if not self._stale_said:
                self._stale_said = True
                for name in ("ToolTipToCamera", "PlatformToCamera"):
                    self._queue(m.status_message(name, m.STATUS_NOT_READY, "no tracked frame yet", error_name="stale"))
            return
        if tp is self._sent_track:
            age = rt.clock() - tp.timestamp
            if not self._stale_said and age > rt.supervisor.config.max_pose_age_s:
                self._stale_said = True
                why = f"tracking stale: no frame for {1e3 * age:.0f} ms"
                for name in ("ToolTipToCamera", "PlatformToCamera"):
                    self._queue(m.status_message(name, m.STATUS_NOT_READY, why, error_name="stale"))
            return
        self._sent_track, self._stale_said = tp, False
        stamp = self._wall(tp.timestamp)
        if not tp.valid:
            why = f"tracking lost: {tp.status}{f' ({tp.reason})' if tp.reason else ''}"
            for name in ("ToolTipToCamera", "PlatformToCamera"):
                self._queue(m.status_message(name, m.STATUS_NOT_READY, why, error_name="lost", timestamp=stamp))
            return
        T = np.asarray(tp.T_camera_platform, float)
        tip = T.copy()
        tip[:3, 3] = T[:3, :3] @ np.asarray(rt.robot.tool_point, float) + T[:3, 3]  # the tool point, platform axes
        for name, M in (("ToolTipToCamera", tip), ("PlatformToCamera", T)):
            self._queue(m.transform_message(name, M, timestamp=stamp))
            self._queue(m.status_message(name, m.STATUS_OK, "tracked", timestamp=stamp))

    def _changed(self, key: str, value) -> bool:
        """Whether ``value`` (compared by identity, or equality for tuples) differs from what was sent."""
        old = self._sent.get(key, _UNSENT)
        same = old == value if isinstance(value, tuple) else old is value
        if same:
            return False
        self._sent[key] = value
        return True

    def _send_in_force(self, device: str, what: str, in_force, T) -> None:
        """``device``'s transform ``T`` (4, 4) of the ``what`` in force (its ``id``) and an OK
        status, or, with none in force, only a not-found status."""
        if in_force is None:
            self._queue(m.status_message(device, m.STATUS_NOT_FOUND, f"no {what} in force", error_name="none"))
            return
        self._queue(m.transform_message(device, T, timestamp=time.time()))
        self._queue(m.status_message(device, m.STATUS_OK, f"{what} {in_force.id} in force"))

    def _send_slow_state(self) -> None:
        sup = self.rt.supervisor
        cal = sup.calibration
        if self._changed("calibration", cal):
            self._send_in_force("SerialBaseToCamera", "calibration", cal, None if cal is None else cal.T_a)
        reg = sup.registration
        if self._changed("registration", reg):
            self._send_in_force("ModelToCamera", "registration", reg, None if reg is None else reg.T_camera_model)
            self._send_bone_model(reg)
        regions = sup.regions
        if self._changed("regions", regions):  # replaced whole on every change
            V, F = m.merged([m.region_mesh(r) for r in regions])
            self._queue(m.polydata_message("ForbiddenRegions", V, F))
        st = self.rt.mode_status()
        mode = (st["mode"], st["reason"], st["held"], st["hold_reason"])
        if self._changed("mode", mode):
            held = f" (motion held: {st['hold_reason']})" if st["held"] else ""
            text = f"{st['mode']}: {st['reason']}{held}"
            self._queue(m.text_message("RobotMode", text))
            code = m.STATUS_PANIC if st["mode"] == "fault" else m.STATUS_OK
            self._queue(m.status_message("RobotMode", code, text[:1000], error_name=st["mode"]))
        alarms = tuple((a["name"], a["priority"], a["reason"], a.get("count", 1)) for a in st["alarms"])
        if self._changed("alarms", alarms):
            lines = [f"{prio}: {name}: {reason}" + (f" (x{n})" if n > 1 else "") for name, prio, reason, n in alarms]
            self._queue(m.text_message("RobotAlarms", "\n".join(lines)))
            if alarms:
                worst = next((a for a in alarms if a[1] == "high"), alarms[-1])
                self._queue(m.status_message("RobotAlarms", m.STATUS_UNKNOWN_ERROR, f"{len(alarms)} alarm(s): "
                                             f"{worst[0]}: {worst[2]}"[:1000], error_name=worst[1]))  # fmt: skip
            else:
                self._queue(m.status_message("RobotAlarms", m.STATUS_OK, "no alarms"))

    def _send_bone_model(self, reg) -> None:
        """The registered bone model's mesh (model frame), or an empty one without a registration."""
        V, F = np.zeros((0, 3)), np.zeros((0, 3), int)
        if reg is not None and self.registrations is not None and self.models is not None:
            answer = self.registrations.in_force()
            model_id = None if answer is None else answer.get("model_id")
            if model_id is not None:
                V, F = self.models.mesh(model_id)
        self._queue(m.polydata_message("BoneModel", V, F))

    def _write(self, sel) -> None:
        """Write what the socket takes now, never waiting; a client that takes nothing for
        :data:`STALL_S` while messages wait is disconnected."""
        c = self._client
        if c is None:
            return
        now = time.monotonic()
        while True:
            if c.partial is None:
                if not c.out:
                    c.last_progress = now
                    return
                c.partial = memoryview(c.out.popleft())
            try:
                n = c.sock.send(c.partial)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as exc:
                self._drop_client(sel, f"send failed: {exc}")
                self._error(f"client {c.peer}: send failed ({exc})")
                return
            if n:
                c.last_progress = now
            if n < len(c.partial):
                c.partial = c.partial[n:] if n else c.partial
                if now - c.last_progress > STALL_S:
                    self._error(f"client {c.peer} accepted nothing for {STALL_S:g} s: disconnected")
                    self._drop_client(sel, "it stopped reading")
                return
            c.partial = None
            with self._lock:
                self.counts["sent"] += 1


_UNSENT = object()
