"""service.store: Store is every aggregate at once, over one database
(a session's deletion cascades through the other aggregates' tables), and holds under threads."""

from __future__ import annotations

import inspect
import threading
from pathlib import Path

import numpy as np
import pytest

from slam_service.service.store import ANY_OWNER, FramePart, FrameRecord, NotFoundError, Store
from slam_service.service.store.api_keys import ApiKeys
from slam_service.service.store.frames import Frames
from slam_service.service.store.operations import Operations
from slam_service.service.store.samples import SampleLogs
from slam_service.service.store.sessions import Sessions
from slam_service.service.store.snapshots import Snapshots


def _frame(session_id: str, seq: int, sha: str = "ab" * 32, t_ns: int = 5) -> FrameRecord:
    return FrameRecord(session_id, seq, t_ns, sha, {"image": FramePart(f"f/{seq}.image.png", 3)})


_AGGREGATES = (Sessions, Frames, SampleLogs, Snapshots, Operations, ApiKeys)


def test_the_aggregates_share_no_name_so_the_store_has_each_ones_methods(store: Store) -> None:
    """Store is all the aggregates at once: a name two of them defined would silently be the first's."""
    owners: dict[str, type] = {}
    for aggregate in _AGGREGATES:
        own = set(vars(aggregate)) - {"__init__", "__doc__", "__module__", "__dict__", "__weakref__"}
        own -= {n for n in own if n.startswith("__")}
        assert own, aggregate
        for name in own:
            assert name not in owners, f"{name} is both {owners[name].__name__}'s and {aggregate.__name__}'s"
            owners[name] = aggregate
            assert getattr(type(store), name) is vars(aggregate)[name]
    assert owners["commit_frame"] is Frames and owners["revoke_api_key"] is ApiKeys
    for aggregate in _AGGREGATES:  # each holds only its database, which Store gives them all at once
        assert list(inspect.signature(aggregate.__init__).parameters) == ["self", "db"]
    assert all(isinstance(store, a) for a in _AGGREGATES) and store.db.path == store.path


def test_session_round_trip_state_and_delete_cascade(store: Store) -> None:
    setup = {"cameras": [{"model": "pinhole", "fx": 500.0}], "imu": None}
    s = store.create_session("mono-inertial", setup, owner_key_id="k")
    assert (s.sensor, s.setup, s.state, s.owner_key_id) == ("mono-inertial", setup, "open", "k")
    assert s.created_ns == s.updated_ns
    closed = store.set_session_state(s.id, "closed", owner="k")
    assert closed.state == "closed" and closed.updated_ns > s.updated_ns
    assert store.list_sessions(owner="k", state="open") == []
    store.set_session_state(s.id, "open", owner="k")
    store.commit_frame(_frame(s.id, 0))
    store.append_samples(s.id, "imu", [1, 2], np.zeros((2, 6)))
    store.commit_snapshot(s.id, 0, "p", 1, "00", lambda: None)
    op, _ = store.create_operation("upload", {}, owner_key_id="k", session_id=s.id)
    assert store.delete_session(s.id, owner="k").id == s.id
    with pytest.raises(NotFoundError):
        store.get_session(s.id, owner=ANY_OWNER)
    assert store.find_frame(s.id, 0) is None
    assert store.read_samples(s.id, "imu").t_ns.size == 0
    assert store.latest_snapshot(s.id) is None
    assert store.get_operation(op.id, owner="k").session_id is None  # ON DELETE SET NULL


def test_concurrent_writers_and_readers(tmp_path: Path) -> None:
    s = Store(tmp_path / "slam.db")
    errors: list[BaseException] = []
    barrier = threading.Barrier(6)

    def work(i: int) -> None:
        try:
            barrier.wait()
            sid = s.create_session("mono", {"thread": i}, owner_key_id=f"k{i}").id
            for seq in range(20):
                s.commit_frame(_frame(sid, seq))
                s.list_sessions(owner=ANY_OWNER)
        except BaseException as e:  # collected: a thread's exception would otherwise be lost
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    sessions = s.list_sessions(owner=ANY_OWNER)
    assert sorted(x.setup["thread"] for x in sessions) == list(range(6))
    assert all(s.frame_count(x.id) == 20 for x in sessions)
    s.close()
