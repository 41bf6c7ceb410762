"""The SCORBOT-ER 4u's controller (Controller-USB / Controller-B) over a serial port, in ACL.

:class:`ScorbotRobot` implements :class:`app.hardware.Robot`: it reads the encoders (``SHOW
ENCO``), moves to joint targets (``SETPV`` of two positions, then ``MOVE`` with a duration so that
every axis arrives together: the straight joint path the planners checked), stops (``ABORT``, then
``CLRBUF``), and reports its heartbeat (the time of the last good reply) and its faults. The
triglide's three sliders are the controller's axes 6–8 (group B); the arm is group A, axes 1–5,
whose wrist is differential on the ER-4u (pitch turns motors 4 and 5 together, roll against each
other). docs/hardware.md describes the commands, the units and what is assumed.

Threading: one I/O thread owns the port. It polls the encoders at ``poll_hz``, sends the newest
commanded target (targets are coalesced: a 50 Hz teleoperation cannot queue up behind a 9600 baud
line), and reconnects after the port drops. :meth:`ScorbotRobot.joints` answers from the last
reading; :meth:`ScorbotRobot.stop` writes ``ABORT`` at once from the calling thread (it does not
wait for a transaction in flight) and the I/O thread then clears the buffer and resynchronises.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib_core.errors import InputError
from calib_core.se3 import Array

log = logging.getLogger("hybridcal")

DEFAULT_CONFIG = Path(__file__).with_name("scorbot_er4u.json")
CONFIG_FORMAT = "hybridcal-scorbot-config/1"
N_AXES = 8
POSITION_A, POSITION_B = "HCA", "HCB"  # the two ACL positions the adapter owns (group A, group B)
_PAIR = re.compile(rb"(\d+)\s*:\s*(-?\d+)")
FAULT_WORDS = ("IMPACT", "CONTROL DISABLED", "EMERGENCY", "MOTOR POWER")  # ACL's '***' lines that stop the arm


class AclError(RuntimeError):
    """The controller refused a command (an ACL ``***`` line) or its answer made no sense."""


class AclTimeout(AclError):
    """No complete answer (the prompt) within the reply timeout."""


class PortGone(AclError):
    """The serial port cannot be opened or vanished (cable, power, USB re-enumeration)."""


@dataclass(frozen=True)
class AxisMap:
    """One model joint on one ACL axis: ``counts = zero_counts + sign · counts_per_unit · value``
    (value in rad for the arm's joints, mm for the sliders; before the wrist's coupling)."""

    axis: int  # ACL axis number, 1..8
    counts_per_unit: float
    zero_counts: float = 0.0  # the encoder at the model's zero of this joint (after homing)
    sign: int = 1


@dataclass(frozen=True)
class ScorbotConfig:
    """The adapter's calibration and timing (a ``hybridcal-scorbot-config/1`` JSON file)."""

    serial: tuple[AxisMap, ...]  # the arm's joints 1..n, in model order
    sliders: tuple[AxisMap, ...]  # the triglide's sliders 1..3
    wrist_differential: bool = True  # model joints 4, 5 (pitch, roll) drive axes 4, 5 as (q4 + q5, q4 − q5)
    baudrate: int = 9600
    reply_timeout_s: float = 0.5
    poll_hz: float = 10.0
    reconnect_s: float = 0.5
    in_position_counts: float = 20.0  # |encoder − target| on every axis: "at" the target
    joint_speed_rad_s: float = 0.3  # a move's duration: the slowest joint at these speeds
    slider_speed_mm_s: float = 10.0
    matrix: Array = field(init=False, repr=False)  # (8, n + 3): counts = zeros + matrix @ (q, p)
    zeros: Array = field(init=False, repr=False)  # (8,)

    def __post_init__(self):
        n = len(self.serial)
        joints = (*self.serial, *self.sliders)
        axes = [j.axis for j in joints]
        if sorted(axes) != list(range(1, N_AXES + 1)):
            raise InputError(f"the robot config must map axes 1..{N_AXES} once each, got {axes}")
        if any(j.counts_per_unit <= 0 or j.sign not in (1, -1) for j in joints):
            raise InputError("the robot config needs counts_per_unit > 0 and sign ±1 on every axis")
        M = np.zeros((N_AXES, n + 3))
        zeros = np.zeros(N_AXES)
        for k, j in enumerate(joints):
            M[j.axis - 1, k] = j.sign * j.counts_per_unit
            zeros[j.axis - 1] = j.zero_counts
        if self.wrist_differential:
            if n < 5:
                raise InputError("wrist_differential needs five arm joints (pitch 4, roll 5)")
            a4, a5 = self.serial[3], self.serial[4]
            M[a4.axis - 1, [3, 4]] = a4.sign * a4.counts_per_unit * np.array([1.0, 1.0])
            M[a5.axis - 1, [3, 4]] = a5.sign * a5.counts_per_unit * np.array([1.0, -1.0])
        object.__setattr__(self, "matrix", M)
        object.__setattr__(self, "zeros", zeros)

    @property
    def n_serial(self) -> int:
        return len(self.serial)

    def to_counts(self, q_serial: Array, q_parallel: Array) -> Array:
        """Encoder counts (8,) for joints ``q_serial`` (n,) rad and sliders ``q_parallel`` (3,) mm."""
        return self.zeros + self.matrix @ np.concatenate([np.asarray(q_serial, float), np.asarray(q_parallel, float)])

    def from_counts(self, counts: Array) -> tuple[Array, Array]:
        """Joints ``(q_serial (n,) rad, q_parallel (3,) mm)`` for encoder ``counts`` (8,)."""
        x = np.linalg.solve(self.matrix, np.asarray(counts, float) - self.zeros)
        return x[: self.n_serial], x[self.n_serial :]

    @staticmethod
    def load(path: str | Path | None = None) -> ScorbotConfig:
        """The config file (``None``: the shipped ER-4u defaults); :class:`InputError` if unusable."""
        p = Path(path) if path is not None else DEFAULT_CONFIG
        try:
            d = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot read the robot config {p}: {exc}") from None
        if not isinstance(d, dict) or d.get("format") != CONFIG_FORMAT:
            raise InputError(f"{p} is not a {CONFIG_FORMAT} file")
        try:
            axes = {k: tuple(AxisMap(**a) for a in d[k]) for k in ("serial", "sliders")}
            rest = {k: v for k, v in d.items() if k not in ("format", "comment", "serial", "sliders")}
            cfg = ScorbotConfig(**axes, **rest)
        except (KeyError, TypeError) as exc:
            raise InputError(f"{p}: bad robot config ({exc})") from None
        if len(cfg.sliders) != 3:
            raise InputError(f"{p}: the triglide needs three sliders, got {len(cfg.sliders)}")
        return cfg


def parse_encoders(text: bytes) -> Array:
    """The eight counts (8,) of a ``SHOW ENCO`` answer (``axis: counts`` pairs); :class:`AclError`
    when an axis is missing (a garbled or interleaved answer: not a reading)."""
    values = {int(a): int(v) for a, v in _PAIR.findall(text)}
    if any(a not in values for a in range(1, N_AXES + 1)):
        raise AclError(f"no encoder reading in the answer {text[:80]!r}")
    return np.array([values[a] for a in range(1, N_AXES + 1)], float)


class AclPort:
    """One ACL conversation over a pyserial port: write a command line, read its echo, answer and
    prompt. Not thread-safe but for :meth:`write_now` (one line, under the write lock)."""

    def __init__(self, path: str, *, baudrate: int, timeout_s: float):
        import termios

        import serial  # pyserial

        self.path, self.timeout_s = path, timeout_s
        try:
            # write_timeout: a stop is written from the supervisor's event; a wedged port must not hold it.
            self._ser = serial.Serial(
                path, baudrate=baudrate, bytesize=8, parity="N", stopbits=1, timeout=0.02, write_timeout=0.2
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortGone(f"cannot open the robot's serial port {path}: {exc}") from None
        self._write_lock = threading.Lock()
        self._exc = (serial.SerialException, OSError, termios.error)  # a vanished pty: EIO from tcflush

    def close(self) -> None:
        try:
            self._ser.close()
        except self._exc:
            pass

    def write_now(self, line: str) -> None:
        """Send one command line without reading its answer (the stop: no wait for anything)."""
        try:
            with self._write_lock:
                self._ser.write(line.encode("ascii") + b"\r")
                self._ser.flush()
        except self._exc as exc:
            raise PortGone(f"the robot's serial port {self.path} failed: {exc}") from None

    def transact(self, line: str) -> bytes:
        """The answer to ``line`` (echo and prompt removed; lines joined by ``\\n``). Raises
        :class:`AclTimeout` without the prompt in ``timeout_s``, :class:`AclError` on a ``***``
        line, :class:`PortGone` when the port fails."""
        try:
            self._ser.reset_input_buffer()  # what is left of an interrupted exchange is no answer to this
            self.write_now(line)
            buf = b""
            deadline = time.monotonic() + self.timeout_s
            while not _complete(buf):
                if time.monotonic() > deadline:
                    raise AclTimeout(
                        f"the robot controller did not answer {line!r} within {self.timeout_s:g} s (port {self.path})"
                    )
                buf += self._ser.read(max(1, self._ser.in_waiting))
        except self._exc as exc:
            raise PortGone(f"the robot's serial port {self.path} failed: {exc}") from None
        lines = [x.strip() for x in buf.replace(b"\r", b"\n").split(b"\n")]
        lines = [x for x in lines[:-1] if x]  # the last is the prompt
        if lines and lines[0].upper() == line.strip().upper().encode():
            lines = lines[1:]  # the echo
        for x in lines:
            if x.startswith(b"***"):
                raise AclError(f"the robot controller refused {line!r}: {x.decode('ascii', 'replace')}")
        return b"\n".join(lines)


def _complete(buf: bytes) -> bool:
    """An answer ends with the prompt ``>`` at the start of a line (after the echo's CR LF)."""
    return buf.endswith(b"\n>") or buf.endswith(b"\n> ")


@dataclass(frozen=True)
class RobotStatus:
    """What the controller's adapter knows of it: connected, the last good reply's time (the
    runtime's clock, s), the fault that stops the arm (None: none), the last refusal, and the
    controller's own state line (``STAT``; None until read)."""

    connected: bool
    last_reply: float | None
    fault: str | None
    last_error: str | None
    controller: str | None


class ScorbotRobot:
    """The hybrid robot on a SCORBOT controller: implements :class:`app.hardware.Robot`.

    ``model`` (a :class:`calib_core.robot.HybridRobot`) gives the limits checked before a target
    is sent; ``clock`` stamps the heartbeat (the runtime's clock)."""

    def __init__(
        self,
        path: str,
        model,
        config: ScorbotConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.path, self.model, self.clock = path, model, clock
        self.config = config or ScorbotConfig.load()
        if self.config.n_serial != model.serial.dof:
            raise InputError(
                f"the robot config maps {self.config.n_serial} arm joints, the robot has {model.serial.dof}"
            )
        self._lock = threading.Lock()
        self._counts: Array | None = None
        self._last_reply: float | None = None
        self._fault: str | None = None  # the port is gone (cleared once it answers again)
        self._controller_fault: str | None = None  # an ACL '***' line that stops the arm
        self._last_error: str | None = None
        self._stat: str | None = None
        self._target: Array | None = None  # counts (8,) commanded, not yet sent
        self._sent: Array | None = None  # counts (8,) the controller moves to
        self._stop_pending = False
        self._port: AclPort | None = None
        self._wake = threading.Event()
        self._closed = threading.Event()
        self._first = threading.Event()
        self._defined = False
        self._io = threading.Lock()  # one conversation on the port at a time (the I/O thread, query)
        self._thread = threading.Thread(target=self._run, name="hybridcal-scorbot", daemon=True)

    # ------------------------------------------------------------------------- lifecycle
    def start(self, *, first_reading_timeout_s: float = 5.0) -> ScorbotRobot:
        """Open the port and wait for the first encoder reading; :class:`PortGone` or
        :class:`AclTimeout` (one line naming the port) if there is none in time."""
        self._thread.start()
        deadline = time.monotonic() + first_reading_timeout_s
        # Until the first reading, or the port's own failure (no point in waiting out the timeout then).
        while not self._first.wait(0.05) and self._fault is None and time.monotonic() < deadline:
            pass
        if not self._first.is_set():
            fault, last = self._fault, self._last_error
            self.close()
            if fault:  # the port itself: the message names it
                raise PortGone(fault)
            raise AclTimeout(f"the robot controller on {self.path} does not answer: {last or 'no encoder reading'}")
        return self

    def close(self) -> None:
        """Stop the I/O thread and close the port (the arm holds where the controller has it)."""
        self._closed.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        if self._port is not None:
            self._port.close()
            self._port = None

    # ------------------------------------------------------------------ the Robot protocol
    def joints(self) -> tuple[Array, Array]:
        """The encoders' last reading as ``(q_serial (n,) rad, q_parallel (3,) mm)``."""
        with self._lock:
            counts = self._counts
        if counts is None:
            raise AclError(f"no encoder reading from the robot controller on {self.path} yet")
        return self.config.from_counts(counts)

    def check_target(self, q_serial: Array, q_parallel: Array) -> None:
        """:class:`InputError` for joint values off the limits or the stroke."""
        self.model.serial.check_limits(np.asarray(q_serial, float), label="q_serial")
        self.model.parallel.check_stroke(np.asarray(q_parallel, float), label="q_parallel")

    def command(self, q_serial: Array, q_parallel: Array) -> None:
        """Move to the joints (checked first: :class:`InputError`); sent by the I/O thread, the
        newest target replacing one not yet sent."""
        self.check_target(q_serial, q_parallel)
        counts = np.rint(self.config.to_counts(q_serial, q_parallel))
        with self._lock:
            self._target = counts
        self._wake.set()

    def stop(self) -> None:
        """Hold where it is, now: ``ABORT`` is written from this thread at once; the I/O thread then
        sends ``CLRBUF`` (and again ``ABORT`` if a move went out meanwhile)."""
        with self._lock:
            self._target = self._sent = None
            self._stop_pending = True
            port = self._port
        if port is not None:
            try:
                port.write_now("ABORT")
            except PortGone:
                pass  # the I/O thread reports the port gone
        self._wake.set()

    def at(self, q_serial: Array, q_parallel: Array, *, tol: float | None = None) -> bool:
        """Whether every encoder is within ``in_position_counts`` (or ``tol`` counts) of the joints."""
        with self._lock:
            counts = self._counts
        if counts is None:
            return False
        window = self.config.in_position_counts if tol is None else tol
        return bool(np.all(np.abs(counts - np.rint(self.config.to_counts(q_serial, q_parallel))) <= window))

    @property
    def moving(self) -> bool:
        """A target is pending or sent and the encoders are not at it yet."""
        with self._lock:
            target = self._target if self._target is not None else self._sent
            counts = self._counts
        if target is None:
            return False
        return counts is None or bool(np.any(np.abs(counts - target) > self.config.in_position_counts))

    def step(self, dt: float) -> None:
        """Nothing: the controller moves by itself."""

    # ------------------------------------------------------------------ heartbeat, status
    def heartbeat(self) -> float | None:
        """The time of the last good encoder reading (``clock``, s), None before the first."""
        return self._last_reply

    def fault(self) -> str | None:
        """Why the robot cannot be driven now (port gone, a controller error that stops the
        arm), or None. A reply that is late is not a fault here: the supervisor judges the
        heartbeat's age (``SupervisorConfig.robot_heartbeat_timeout_s``)."""
        return self._fault or self._controller_fault

    def status(self) -> RobotStatus:
        return RobotStatus(self._port is not None, self._last_reply, self.fault(), self._last_error, self._stat)

    def query(self, line: str) -> bytes:
        """One ACL command's answer, for diagnostics (``STAT``, ``SHOW ENCO``), in between the
        I/O thread's own; raises :class:`AclTimeout`, :class:`AclError`, :class:`PortGone`."""
        with self._io:
            if self._port is None:
                raise PortGone(f"the robot's serial port {self.path} is not open")
            return self._port.transact(line)

    # ------------------------------------------------------------------------ I/O thread
    def _run(self) -> None:
        period = 1.0 / self.config.poll_hz
        while not self._closed.is_set():
            if self._port is None and not self._connect():
                self._closed.wait(self.config.reconnect_s)
                continue
            try:
                with self._io:
                    self._cycle()
            except PortGone as exc:
                self._drop(str(exc))
                continue
            except AclTimeout as exc:  # a slow or hung controller: the heartbeat ages, the supervisor judges
                self._last_error = str(exc)
            except AclError as exc:
                self._last_error = str(exc)
                if any(w in str(exc).upper() for w in FAULT_WORDS):
                    self._controller_fault = str(exc)
            self._wake.wait(period)
            self._wake.clear()

    def _connect(self) -> bool:
        try:
            self._port = AclPort(self.path, baudrate=self.config.baudrate, timeout_s=self.config.reply_timeout_s)
        except PortGone as exc:
            self._fault = str(exc)
            return False
        self._defined = False
        log.info("robot controller port %s open", self.path)
        return True

    def _drop(self, why: str) -> None:
        log.warning("robot controller: %s; reconnecting", why)
        self._fault = why
        if self._port is not None:
            self._port.close()
        with self._lock:
            self._port = None
            self._target = None  # after a reconnect the arm does not resume a move by itself
            self._sent = None

    def _cycle(self) -> None:
        """One round: stop if asked, define positions once, send the newest target, read the encoders."""
        port = self._port
        with self._lock:
            stop, self._stop_pending = self._stop_pending, False
        if stop:
            port.transact("CLRBUF")
        if not self._defined:
            for cmd in (f"DEFP {POSITION_A}", f"DEFPB {POSITION_B}"):
                try:
                    port.transact(cmd)
                except AclError as exc:
                    if "ALREADY" not in str(exc).upper():  # a controller that kept them from before: fine
                        raise
            self._defined = True
            self._stat = port.transact("STAT").decode("ascii", "replace")
        with self._lock:
            target, self._target = self._target, None
        if target is not None:
            self._send_move(port, target)
        counts = parse_encoders(port.transact("SHOW ENCO"))
        with self._lock:
            self._counts = counts
        self._last_reply = self.clock()
        self._fault = None
        self._first.set()

    def _send_move(self, port: AclPort, target: Array) -> None:
        """SETPV every axis of both positions, then MOVE both with one duration (hundredths of s):
        the axes arrive together, on the straight joint path."""
        with self._lock:
            counts = self._counts
        q1, p1 = self.config.from_counts(target)
        duration = 0.1
        if counts is not None:
            q0, p0 = self.config.from_counts(counts)
            duration = max(
                duration,
                float(np.max(np.abs(q1 - q0))) / self.config.joint_speed_rad_s,
                float(np.max(np.abs(p1 - p0))) / self.config.slider_speed_mm_s,
            )
        for axis in range(1, N_AXES + 1):
            name = POSITION_A if axis <= 5 else POSITION_B
            port.transact(f"SETPV {name} {axis} {int(target[axis - 1])}")
        hundredths = max(1, round(duration * 100))
        for name in (POSITION_A, POSITION_B):
            with self._lock:
                if self._stop_pending:  # a stop came in while the positions were being set: no move
                    return
                self._sent = target
            port.transact(f"MOVE {name} {hundredths}")
        with self._lock:
            stopped = self._stop_pending
        if stopped:  # the stop's ABORT may have reached the controller before this MOVE
            port.write_now("ABORT")
