"""Readings by time, read back at any time between them: the joints of a camera frame's capture.

A camera frame is captured between two ticks and arrives a latency later; whoever judges it
(the supervisor's consistency guard, the tool servo's bias, the simulated camera rendering the
robot as it was) needs the joints *of its capture time*, not of now. :class:`History` keeps a
bounded window of ``(time, (array, ...))`` readings, appended in time order, and
:meth:`History.at` interpolates linearly between the two readings around ``t``.
"""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np


class History:
    """Time-ordered readings ``(t, values)`` (each value an array), at most ``maxlen`` of them or
    none older than ``max_age_s`` behind the newest. Appends replace nothing in place, so a reader
    in another thread sees a consistent snapshot (the window is copied before it is searched)."""

    def __init__(self, *, maxlen: int | None = None, max_age_s: float | None = None):
        self._entries: deque[tuple[float, tuple[np.ndarray, ...]]] = deque(maxlen=maxlen)
        self.max_age_s = max_age_s

    def __len__(self) -> int:
        return len(self._entries)

    def append(self, t: float, *values) -> None:
        t = float(t)
        self._entries.append((t, tuple(np.asarray(v, dtype=float) for v in values)))
        if self.max_age_s is not None:
            while self._entries and self._entries[0][0] < t - self.max_age_s:
                self._entries.popleft()

    def at(self, t: float, *, before_first: str = "oldest") -> tuple[np.ndarray, ...] | None:
        """The values at ``t``: linear between the readings around it, the newest after the last;
        before the first, the oldest (``before_first="oldest"``) or None (``"none"``); None empty."""
        entries = list(self._entries)
        if not entries:
            return None
        i = bisect.bisect_right(entries, t, key=lambda e: e[0]) - 1
        if i < 0:
            return None if before_first == "none" else entries[0][1]
        if i + 1 >= len(entries):
            return entries[i][1]
        (t0, v0), (t1, v1) = entries[i], entries[i + 1]
        f = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        return tuple(a + f * (b - a) for a, b in zip(v0, v1, strict=True))
