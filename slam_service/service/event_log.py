"""A session's recent events, in id order, that outlive engine restarts; readers wait for new ones.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import collections
import threading
import time

from slam_service.service.engine import Event
from slam_service.service.store import check_int


class EventLog:
    """The latest ``maxlen`` events of a session, in id order; ids at or below the last one are dropped."""

    def __init__(self, maxlen: int = 10_000) -> None:
        self._events: collections.deque[Event] = collections.deque(maxlen=check_int(maxlen, "maxlen", 1))
        self._cond = threading.Condition()
        self._closed = False

    @property
    def last_id(self) -> int:
        with self._cond:
            return self._events[-1].id if self._events else 0

    @property
    def first_id(self) -> int | None:
        """The oldest id still held (an older Last-Event-ID has lost events in between)."""
        with self._cond:
            return self._events[0].id if self._events else None

    def append(self, event: Event) -> bool:
        """Add ``event`` unless its id was seen (a replay); returns whether it was added."""
        with self._cond:
            if self._events and event.id <= self._events[-1].id:
                return False
            self._events.append(event)
            self._cond.notify_all()
            return True

    def after(self, after_id: int = 0, *, timeout: float = 0.0, limit: int | None = None) -> list[Event]:
        """Events with id > ``after_id`` (at most ``limit``), waiting up to ``timeout`` s for one."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                if self._events and self._events[-1].id > after_id:
                    out = [e for e in self._events if e.id > after_id]
                    return out if limit is None else out[:limit]
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return []
                self._cond.wait(left)

    def close(self) -> None:
        """Wake every waiter (the session is gone)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
