"""Teleoperation: the surgeon's hand → the tool's commanded position, on explicit time (issue 12).

The dVRK's teleoperation component is the anchor: incremental translation,

    tool = tool_at_engage + scale · (hand − hand_at_engage),

with both snapshots retaken at every engage, so engaging never jumps and the clutch re-indexes
(clutch, move the hand back, release: the tool stays, the hand has room again). Rotation is locked:
the triglide only translates and the serial arm holds.

Engaged means: the deadman (operator presence) pressed, the clutch up, a message within the
watchdog (200 ms), no fault since the last engage. Anything else holds the tool where it is (velocity
0 at once: a hold is a stop, not a ramp). A watchdog expiry or a fault (stale tracking, a failed
read: :meth:`Teleop.fault`) latches: motion resumes only on a fresh engage, i.e. a message that
is not engaging (deadman up or clutch down) followed by one that is, never by itself when the
messages or the tracking come back. The scale changes only while clutched.

Input conditioning, every tick, in this order: the goal (optionally projected out of the forbidden
regions) through a first-order low-pass (7.5 Hz: hand tremor is 8–12 Hz), then a velocity towards the
filtered goal capped by the braking distance (``√(2 a d)``, so the acceleration limit can stop it
there), the acceleration limit (``|Δv| ≤ a dt``), and the hard caps: the speed limit and the per-tick
step (``|v| dt ≤ max_step``) by scaling, which outranks the acceleration limit when a longer tick
shrinks the step's allowance. Then, if given, the forbidden-region filter
(:class:`app.motion.constraints.VelocityFilter`) has the last word and the position integrates what
it returns, so the command never runs ahead of what the tool may do.

Everything is driven by the ``t`` (s) the caller passes (stepped time in the simulator and the
tests, the runtime's monotonic clock in operation): nothing here reads a clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from app.errors import Conflict
from calib_core.errors import InputError

Array = np.ndarray

#: The watchdog's boundary is inclusive; this absorbs float rounding of t (1.2 − 1.0 < 0.2 in floats).
_TIME_EPS = 1e-9


@dataclass(frozen=True)
class TeleopConfig:
    """Mapping and conditioning (mm, s)."""

    scale: float = 0.2  # tool mm per hand mm (the contract's default)
    watchdog_s: float = 0.2  # no message for this long: hold (latched)
    cutoff_hz: float = 7.5  # the low-pass on the goal
    max_speed_mm_s: float = 50.0
    max_accel_mm_s2: float = 1000.0
    max_step_mm: float = 0.5  # per tick, whatever the tick's length
    max_tick_s: float = 0.05  # a longer gap between ticks integrates as this (a stalled caller)

    def __post_init__(self):
        positive = (self.scale, self.watchdog_s, self.cutoff_hz, self.max_speed_mm_s, self.max_accel_mm_s2)
        if min(positive) <= 0 or self.max_step_mm <= 0 or self.max_tick_s <= 0:
            raise InputError("teleoperation needs a positive scale, watchdog, cut-off, speed, acceleration and step")


@dataclass(frozen=True)
class TeleopCommand:
    """What to command this tick (camera frame)."""

    t: float
    position: Array  # (3,) mm: the commanded tool position
    velocity: Array  # (3,) mm/s
    engaged: bool
    hold_reason: str | None  # why it holds (None while engaged)
    limited: tuple[str, ...] = ()  # the limits that acted: "speed", "accel", "step", "constraint", "goal"


class Teleop:
    """The teleoperation mapping for one operator; feed it :meth:`message` and :meth:`tick`."""

    def __init__(self, tool_mm: ArrayLike, t: float, config: TeleopConfig | None = None):
        self.config = config or TeleopConfig()
        self._scale = self.config.scale
        self._pos = np.asarray(tool_mm, dtype=float).copy()
        self._vel = np.zeros(3)
        self._filtered = self._pos.copy()
        self._hand = np.zeros(3)
        self._hand_at_engage = np.zeros(3)
        self._tool_at_engage = self._pos.copy()
        self._seq: int | None = None
        self._t_message: float | None = None
        self._t_tick = float(t)
        self._deadman = False
        self._clutch = False
        self._engaged = False
        self._latched: str | None = None  # a watchdog or fault reason until a fresh engage

    # ------------------------------------------------------------------ inputs
    @property
    def scale(self) -> float:
        return self._scale

    @property
    def engaged(self) -> bool:
        return self._engaged

    @property
    def deadman(self) -> bool:
        return self._deadman

    @property
    def clutch(self) -> bool:
        return self._clutch

    @property
    def seq(self) -> int | None:
        """The last accepted message's sequence number."""
        return self._seq

    @property
    def position(self) -> Array:
        return self._pos.copy()

    def set_scale(self, scale: float) -> None:
        """Change the scale: only while clutched (a change while engaged would jump the tool)."""
        if not self._clutch:
            raise Conflict("the teleoperation scale can be changed only while the clutch is pressed")
        if not (np.isfinite(scale) and 0 < scale <= 1):
            raise InputError(f"the scale must be in (0, 1], got {scale}")
        self._scale = float(scale)

    def message(
        self,
        t: float,
        *,
        seq: int,
        deadman: bool,
        clutch: bool,
        delta_mm: ArrayLike | None = None,
        hand_mm: ArrayLike | None = None,
    ) -> bool:
        """One input message at time ``t``: the hand moved by ``delta_mm`` (3,) (the contract's
        ``POST /teleop``) or is at ``hand_mm`` (3,) (an absolute device: a haptic arm, a tracked
        stylus). Out-of-order or repeated ``seq`` are ignored (False): they neither move the tool
        nor feed the watchdog. The message that engages re-snapshots, its own delta unapplied."""
        if self._seq is not None and seq <= self._seq:
            return False
        if delta_mm is not None and hand_mm is not None:
            raise InputError("a teleop message gives delta_mm or hand_mm, not both")
        self._watchdog(t)  # a message after a silence comes too late to undo the hold it caused
        self._seq, self._t_message = seq, float(t)
        was_engaging = self._deadman and not self._clutch
        self._deadman, self._clutch = bool(deadman), bool(clutch)
        engaging = self._deadman and not self._clutch
        if hand_mm is not None:
            self._hand = np.asarray(hand_mm, dtype=float).copy()
        elif delta_mm is not None and (was_engaging or not engaging):
            self._hand = self._hand + np.asarray(delta_mm, dtype=float)
        if not engaging:
            self._latched = None  # the operator let go: the next engage is a fresh one
            self._disengage()
        elif not was_engaging and self._latched is None:
            self._engage()
        return True

    def rebase(self, tool_mm: ArrayLike) -> None:
        """Where the tool is, learnt while holding (the camera's first measurement after the
        mapping began): the next engage starts there. Refused while engaged (it would jump)."""
        if self._engaged:
            raise Conflict("the teleoperation mapping cannot be rebased while engaged")
        self._pos = np.asarray(tool_mm, dtype=float).copy()
        self._filtered = self._pos.copy()
        self._tool_at_engage = self._pos.copy()
        self._vel = np.zeros(3)

    def fault(self, t: float, reason: str) -> None:
        """Stale tracking or a failed read: hold, latched until the operator re-engages."""
        self._latched = reason
        self._disengage()

    # ------------------------------------------------------------------ the tick
    def tick(
        self,
        t: float,
        *,
        project: Callable[[Array], Array] | None = None,
        constrain: Callable[[Array, Array, float], Array] | None = None,
    ) -> TeleopCommand:
        """The command at time ``t`` (s, not before the previous tick).

        ``project(goal) -> goal``: the forbidden regions' goal projection;
        ``constrain(position, velocity, dt) -> velocity``: their velocity filter (the last word)."""
        cfg = self.config
        dt = min(max(float(t) - self._t_tick, 0.0), cfg.max_tick_s)
        self._t_tick = max(self._t_tick, float(t))
        self._watchdog(t)
        if not self._engaged:
            self._vel = np.zeros(3)
            return TeleopCommand(float(t), self._pos.copy(), self._vel.copy(), False, self._hold_reason())
        if dt == 0:
            return TeleopCommand(float(t), self._pos.copy(), self._vel.copy(), True, None)
        limited: list[str] = []
        goal = self._tool_at_engage + self._scale * (self._hand - self._hand_at_engage)
        if project is not None:
            projected = np.asarray(project(goal), dtype=float)
            if not np.allclose(projected, goal):
                limited.append("goal")
            goal = projected
        alpha = 1.0 - np.exp(-2 * np.pi * cfg.cutoff_hz * dt)  # the first-order low-pass, exact for dt
        self._filtered = self._filtered + alpha * (goal - self._filtered)
        to_go = self._filtered - self._pos
        dist = float(np.linalg.norm(to_go))
        v = to_go / dt
        brake = np.sqrt(2 * cfg.max_accel_mm_s2 * dist)  # the speed from which the limit stops at the goal
        if np.linalg.norm(v) > brake:
            v *= brake / np.linalg.norm(v)
        dv = v - self._vel
        if np.linalg.norm(dv) > cfg.max_accel_mm_s2 * dt:
            v = self._vel + dv * (cfg.max_accel_mm_s2 * dt / np.linalg.norm(dv))
            limited.append("accel")
        cap = min(cfg.max_speed_mm_s, cfg.max_step_mm / dt)
        speed = float(np.linalg.norm(v))
        if speed > cap:
            v *= cap / speed
            limited.append("speed" if cap == cfg.max_speed_mm_s else "step")
        if constrain is not None:
            v_c = np.asarray(constrain(self._pos.copy(), v.copy(), dt), dtype=float)
            if not np.allclose(v_c, v):
                limited.append("constraint")
                # What the tool may not do, the command does not keep wanting: the filtered goal
                # restarts from the constrained position, so leaving the constraint is smooth.
                self._filtered = self._pos + v_c * dt
            v = v_c
        self._pos = self._pos + v * dt
        self._vel = v
        return TeleopCommand(float(t), self._pos.copy(), v.copy(), True, None, tuple(limited))

    # ------------------------------------------------------------------ internals
    def _watchdog(self, t: float) -> None:
        if self._t_message is None or not (self._deadman and not self._clutch):
            return
        if float(t) - self._t_message >= self.config.watchdog_s - _TIME_EPS and self._latched is None:
            self._latched = f"no teleop message for {self.config.watchdog_s * 1000:.0f} ms"
            self._disengage()

    def _engage(self) -> None:
        # Both snapshots now, the filters restart at rest where the tool is: no jump.
        self._tool_at_engage = self._pos.copy()
        self._hand_at_engage = self._hand.copy()
        self._filtered = self._pos.copy()
        self._vel = np.zeros(3)
        self._engaged = True

    def _disengage(self) -> None:
        self._engaged = False
        self._vel = np.zeros(3)
        self._filtered = self._pos.copy()

    def _hold_reason(self) -> str:
        if self._latched:
            return f"{self._latched}: release and press the deadman to resume"
        if self._t_message is None:
            return "no teleop message yet"
        if not self._deadman:
            return "deadman released"
        if self._clutch:
            return "clutched"
        return "not engaged"
