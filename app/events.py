"""Live events: a broadcast hub from any thread to every WebSocket subscriber.

Publishers (the supervisor's audit sink, the tick loop, capture and solve) may run in any
thread; each subscriber has a bounded asyncio queue on the server's event loop. A subscriber
too slow to keep up loses its oldest messages and is told how many (``{"type": "dropped"}``),
so it can never stall the robot or the other clients.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from typing import Any


class EventHub:
    QUEUE = 256

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._subscribers: dict[int, asyncio.Queue] = {}
        self._dropped: dict[int, int] = {}
        self._ids = itertools.count()
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def subscribe(self) -> tuple[int, asyncio.Queue]:
        """A new subscriber: its id and its queue (read it on the event loop)."""
        q: asyncio.Queue = asyncio.Queue(self.QUEUE)
        with self._lock:
            subscriber = next(self._ids)
            self._subscribers[subscriber] = q
            self._dropped[subscriber] = 0
        return subscriber, q

    def unsubscribe(self, subscriber: int) -> None:
        with self._lock:
            self._subscribers.pop(subscriber, None)
            self._dropped.pop(subscriber, None)

    @property
    def subscribers(self) -> int:
        return len(self._subscribers)

    def publish(self, type_: str, **data: Any) -> None:
        """Send ``{"type", "seq", "time", ...data}`` to every subscriber (thread-safe, never blocks)."""
        loop = self._loop
        if loop is None or not self._subscribers or loop.is_closed():
            return
        message = {"type": type_, "seq": next(self._seq), "time": time.time(), **data}
        try:
            loop.call_soon_threadsafe(self._deliver, message)
        except RuntimeError:  # the loop closed meanwhile (shutdown)
            pass

    def _deliver(self, message: dict) -> None:
        with self._lock:
            items = list(self._subscribers.items())
        for subscriber, q in items:
            if q.full():
                q.get_nowait()
                self._dropped[subscriber] = self._dropped.get(subscriber, 0) + 1
            q.put_nowait(message)

    def take_dropped(self, subscriber: int) -> int:
        """How many messages ``subscriber`` lost since the last call (its queue was full)."""
        with self._lock:
            n = self._dropped.get(subscriber, 0)
            if n:
                self._dropped[subscriber] = 0
            return n
