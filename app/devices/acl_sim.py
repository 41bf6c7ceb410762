"""A simulated SCORBOT controller (Controller-USB / Controller-B) speaking ACL on a pseudo-terminal.

The simulator holds the master side of a pty (``os.openpty``); the adapter opens the slave's path
with pyserial exactly as it opens ``/dev/ttyUSB0``, so the bytes on the wire are the protocol's,
not a Python stub's. What it speaks is the subset of ACL the adapter uses (docs/hardware.md,
"ACL as the adapter speaks it", says which parts are documented ACL and which are assumed):

- every received character is echoed; a carriage return ends the command line; the answer's
  lines end in ``\\r\\n`` and the prompt ``>`` follows (no line end);
- ``SHOW ENCO``: one line ``" 1:  <counts>  2:  <counts> ... 8:  <counts>"``;
- ``DEFP NAME`` (group A, axes 1–5), ``DEFPB NAME`` (group B, axes 6–8): define a position;
- ``SETPV NAME AXIS COUNTS``: an axis's encoder value in a position;
- ``MOVE NAME [DURATION]``: move the position's group there along a straight line in encoder
  space, arriving after ``DURATION`` hundredths of a second (or at the axes' speed limit, which
  bounds every move: a physical arm cannot go faster);
- ``ABORT``, ``CLRBUF``: stop every axis where it is (the movement buffer cleared);
- ``CON`` / ``COFF``: servo control on / off (``COFF``: moves are refused); ``HOME``: homed, the
  encoders set to the home counts; ``STAT``: one line of state (an assumed format, see the docs);
- anything else: ``*** UNKNOWN COMMAND``.

Run by hand: ``python -m app.devices.acl_sim [--link /tmp/scorbot]`` prints the pty's path (and
keeps a symlink at ``--link`` to it, so a restarted simulator is found at the same path), then
serves until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import re
import select
import signal
import sys
import threading
import time
import tty
from collections.abc import Callable

import numpy as np

N_AXES = 8
GROUPS = {"A": (1, 2, 3, 4, 5), "B": (6, 7, 8)}  # axis numbers (1-based), see docs/hardware.md
MAX_COUNTS_S = 4000.0  # each axis's speed limit (counts/s): a move never exceeds it
PROMPT = b">"


class AclSimulator:
    """The controller: axes that move at bounded speed toward ACL ``MOVE`` targets, on a pty.

    ``answering`` False: it reads and drops everything (a hung controller: no echo, no reply).
    Times are ``clock()`` (s; ``time.monotonic``): the simulator is a physical device, its motion
    runs in real time."""

    def __init__(
        self,
        *,
        link: str | None = None,
        counts: np.ndarray | None = None,
        max_counts_s: float = MAX_COUNTS_S,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.clock = clock
        self.max_counts_s = float(max_counts_s)
        self._counts = np.zeros(N_AXES) if counts is None else np.asarray(counts, float).copy()
        self._motion: dict[str, tuple[float, np.ndarray, np.ndarray, float]] = {}  # group -> (t0, from, to, T)
        self._positions: dict[str, tuple[str, dict[int, int]]] = {}  # name -> (group, {axis: counts})
        self.control = True
        self.homed = False
        self.answering = True
        self.received: list[str] = []  # every command line, in order (for tests and the log)
        self._lock = threading.Lock()
        self.master, slave = os.openpty()
        tty.setraw(slave)  # no line discipline of its own: the bytes are ours (echo, CR)
        self.path = os.ttyname(slave)
        self._slave = slave  # kept open so the pty survives the adapter closing and reopening it
        self.link = link
        if link:
            if os.path.lexists(link):
                os.unlink(link)
            os.symlink(self.path, link)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ----------------------------------------------------------------------------- motion
    def counts(self) -> np.ndarray:
        """The encoders now (8,), counts (floats: the motors are between counts)."""
        with self._lock:
            return self._advance()

    def _advance(self) -> np.ndarray:
        now = self.clock()
        for group, (t0, start, end, T) in list(self._motion.items()):
            f = 1.0 if T <= 0 else min((now - t0) / T, 1.0)
            idx = [a - 1 for a in GROUPS[group]]
            self._counts[idx] = start + f * (end - start)
            if f >= 1.0:
                del self._motion[group]
        return self._counts.copy()

    @property
    def moving(self) -> bool:
        with self._lock:
            self._advance()
            return bool(self._motion)

    def _move(self, name: str, duration_s: float | None) -> str:
        if name not in self._positions:
            return f"*** POSITION {name} NOT DEFINED"
        if not self.control:
            return "*** CONTROL DISABLED"
        group, values = self._positions[name]
        axes = GROUPS[group]
        if any(a not in values for a in axes):
            return f"*** POSITION {name} HAS NO VALUES"
        self._advance()
        idx = [a - 1 for a in axes]
        start = self._counts[idx].copy()
        end = np.array([values[a] for a in axes], float)
        T = float(np.max(np.abs(end - start))) / self.max_counts_s  # the speed limit bounds the time
        if duration_s is not None:
            T = max(T, duration_s)
        self._motion[group] = (self.clock(), start, end, T)
        return ""

    def _halt(self) -> None:
        self._advance()
        self._motion.clear()

    # ----------------------------------------------------------------------------- ACL
    def execute(self, line: str) -> str:
        """The answer to one command line (its lines joined by CRLF; "" for none)."""
        words = line.strip().upper().split()
        if not words:
            return ""
        cmd, args = words[0], words[1:]
        with self._lock:
            if cmd == "SHOW" and args[:1] == ["ENCO"]:
                c = np.rint(self._advance()).astype(int)
                return "".join(f" {i + 1}:{v:>8d}" for i, v in enumerate(c))
            if cmd in ("DEFP", "DEFPB") and len(args) == 1:
                if args[0] in self._positions:
                    return f"*** POSITION {args[0]} ALREADY DEFINED"
                self._positions[args[0]] = ("A" if cmd == "DEFP" else "B", {})
                return ""
            if cmd == "SETPV" and len(args) == 3 and re.fullmatch(r"-?\d+", args[2]) and args[1].isdigit():
                name, axis, value = args[0], int(args[1]), int(args[2])
                if name not in self._positions:
                    return f"*** POSITION {name} NOT DEFINED"
                group, values = self._positions[name]
                if axis not in GROUPS[group]:
                    return f"*** AXIS {axis} NOT IN GROUP {group}"
                values[axis] = value
                return ""
            if cmd == "MOVE" and 1 <= len(args) <= 2:
                if len(args) == 2 and not args[1].isdigit():
                    return "*** BAD DURATION"
                return self._move(args[0], int(args[1]) / 100.0 if len(args) == 2 else None)
            if cmd in ("ABORT", "A", "CLRBUF"):
                self._halt()
                return "DONE." if cmd == "CLRBUF" else "ABORTED."
            if cmd == "CON":
                self.control = True
                return "CONTROL ENABLED."
            if cmd == "COFF":
                self._halt()
                self.control = False
                return "CONTROL DISABLED."
            if cmd == "HOME":
                self._halt()
                self._counts[:] = 0.0
                self.homed = True
                return "HOMING COMPLETE"
            if cmd == "STAT":
                self._advance()
                return (
                    f" CONTROL {'ON' if self.control else 'OFF'}  {'HOMED' if self.homed else 'NOT HOMED'}"
                    f"  {'MOVING' if self._motion else 'IDLE'}"
                )
        return "*** UNKNOWN COMMAND"

    # ----------------------------------------------------------------------------- the pty
    def start(self) -> AclSimulator:
        """Serve in a daemon thread (returns at once)."""
        self._thread = threading.Thread(target=self.serve, name="acl-sim", daemon=True)
        self._thread.start()
        return self

    def serve(self) -> None:
        """Answer on the pty until :meth:`close`: echo, execute on CR, answer, prompt."""
        line = b""
        os.write(self.master, b"ACL simulator (hybridcal) for SCORBOT-ER 4u\r\n" + PROMPT)
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.05)
            if not ready:
                continue
            try:
                data = os.read(self.master, 1024)
            except OSError:  # the pty is gone
                return
            if not self.answering:
                continue
            out = b""
            for byte in data:
                ch = bytes([byte])
                if ch in (b"\r", b"\n"):
                    if ch == b"\n" and not line:
                        continue  # CRLF senders: the LF after a CR
                    text = line.decode("ascii", "replace")
                    self.received.append(text)
                    answer = self.execute(text)
                    out += b"\r\n" + (answer.encode() + b"\r\n" if answer else b"") + PROMPT
                    line = b""
                else:
                    line += ch
                    out += ch  # the echo
            try:
                os.write(self.master, out)
            except OSError:
                return

    def close(self) -> None:
        """Stop serving and close the pty (an open adapter sees its port vanish)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        if self.link and os.path.islink(self.link) and os.readlink(self.link) == self.path:
            os.unlink(self.link)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.devices.acl_sim", description=__doc__.splitlines()[0])
    p.add_argument("--link", help="keep a symlink at this path to the pty (stable across restarts)")
    p.add_argument("--max-counts-s", type=float, default=MAX_COUNTS_S, help="each axis's speed limit (counts/s)")
    args = p.parse_args(argv)
    sim = AclSimulator(link=args.link, max_counts_s=args.max_counts_s)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    sim.start()
    sys.stdout.write(f"{sim.path}\n")
    sys.stdout.flush()
    sys.stderr.write(
        f"acl_sim: an ACL controller on {sim.path}{f' (link {args.link})' if args.link else ''}; "
        f"try: hybridcal serve --robot-serial {args.link or sim.path} ...\n"
    )
    stop.wait()
    sim.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
