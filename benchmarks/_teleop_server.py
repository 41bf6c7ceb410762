"""``hybridcal serve`` with the simulated robot's ``command`` instrumented, for bench_tasks.py's table 2.

Run as ``python benchmarks/_teleop_server.py serve --sim ...`` (the CLI's arguments) with
``BENCH_COMMAND_LOG`` naming a file: every :meth:`app.hardware.SimulatedRobot.command` call appends
one line ``c <time.monotonic() after the call, s> <the teleop seq in force, -1 without one>``, and
every :meth:`MotionController.teleop_message` call ``m <time.monotonic() on entry> <its seq>``. The
wrapping lives here, in the benchmark's process, not in the product. ``time.monotonic`` is
CLOCK_MONOTONIC, one clock for every process of the machine, so the client's send times compare.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import hardware
from app.motion import controller

_log = open(os.environ["BENCH_COMMAND_LOG"], "w", buffering=1)
_controllers: list = []
_init = controller.MotionController.__init__
_command = hardware.SimulatedRobot.command
_message = controller.MotionController.teleop_message


def _init_and_keep(self, *args, **kwargs) -> None:
    _init(self, *args, **kwargs)
    _controllers.append(self)


def _command_and_log(self, q_serial, q_parallel) -> None:
    _command(self, q_serial, q_parallel)
    t = time.monotonic()
    tele = _controllers[0]._teleop if _controllers else None
    seq = -1 if tele is None or tele.seq is None else tele.seq
    _log.write(f"c {t:.9f} {seq}\n")


def _message_and_log(self, *, seq, **kwargs) -> dict:
    _log.write(f"m {time.monotonic():.9f} {int(seq)}\n")
    return _message(self, seq=seq, **kwargs)


controller.MotionController.__init__ = _init_and_keep
hardware.SimulatedRobot.command = _command_and_log
controller.MotionController.teleop_message = _message_and_log

if __name__ == "__main__":
    from app.cli import main

    sys.exit(main(sys.argv[1:]))
