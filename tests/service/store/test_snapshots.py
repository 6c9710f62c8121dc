"""service.store.snapshots: a snapshot replaces the one at its seq; the latest is the largest seq."""

from __future__ import annotations

import pytest

from slam_service.service.store import NotFoundError
from slam_service.service.store.sessions import Sessions
from slam_service.service.store.snapshots import Snapshots


def test_snapshots_replace_and_order(sessions: Sessions, snapshots: Snapshots) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    first, replaced = snapshots.commit_snapshot(s.id, 10, "a.snap", 4, "aa", lambda: None)
    assert replaced is None
    snapshots.commit_snapshot(s.id, 30, "c.snap", 4, "cc", lambda: None)
    second, replaced = snapshots.commit_snapshot(s.id, 10, "b.snap", 5, "bb", lambda: None)
    assert replaced == first and second.path == "b.snap"
    assert [x.upto_seq for x in snapshots.list_snapshots(s.id)] == [10, 30]
    latest = snapshots.latest_snapshot(s.id)
    assert latest is not None and latest.path == "c.snap"
    assert snapshots.delete_snapshot(s.id, 30).path == "c.snap"
    with pytest.raises(NotFoundError, match="snapshot upto_seq 30"):
        snapshots.delete_snapshot(s.id, 30)
