"""service.event_log: replays dropped, the latest kept, waiters woken."""

from __future__ import annotations

import threading

from slam_service.service.engine import Event, PoseEvent
from slam_service.service.event_log import EventLog


def _pose_event(i: int) -> PoseEvent:
    return PoseEvent(i, i, i, "ok", "", None, 0)


def test_event_log_drops_replays_and_keeps_the_latest() -> None:
    log = EventLog(maxlen=3)
    assert [log.append(_pose_event(i)) for i in (1, 2, 2, 1, 3, 4)] == [True, True, False, False, True, True]
    assert [e.id for e in log.after(0)] == [2, 3, 4]
    assert log.first_id == 2 and log.last_id == 4
    assert [e.id for e in log.after(2, limit=1)] == [3]
    assert log.after(4, timeout=0.01) == []


def test_event_log_wakes_a_waiter() -> None:
    log = EventLog()
    got: list[list[Event]] = []
    t = threading.Thread(target=lambda: got.append(log.after(0, timeout=60)))
    t.start()
    log.append(_pose_event(1))
    t.join(60)
    assert [[e.id for e in g] for g in got] == [[1]]
