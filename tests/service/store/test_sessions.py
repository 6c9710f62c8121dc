"""service.store.sessions: sessions filtered by owner, their state, the input refused."""

from __future__ import annotations

import pytest

from slam_service.service.store import ANY_OWNER, ConflictError, NotFoundError, StoreError
from slam_service.service.store.sessions import Sessions


def test_sessions_are_filtered_by_owner(sessions: Sessions) -> None:
    a = sessions.create_session("mono", {"cam": "a"}, owner_key_id="key_a")
    b = sessions.create_session("stereo", {"cam": "b"}, owner_key_id="key_b")
    o = sessions.create_session("rgbd", {}, owner_key_id=None)
    assert [s.id for s in sessions.list_sessions(owner="key_a")] == [a.id]
    assert [s.id for s in sessions.list_sessions(owner="key_b")] == [b.id]
    assert [s.id for s in sessions.list_sessions(owner=None)] == [o.id]
    assert [s.id for s in sessions.list_sessions(owner=ANY_OWNER)] == [a.id, b.id, o.id]
    assert sessions.get_session(a.id, owner="key_a") == a
    with pytest.raises(NotFoundError, match=rf"session '{b.id}' not found for API key 'key_a'"):
        sessions.get_session(b.id, owner="key_a")
    with pytest.raises(NotFoundError):
        sessions.get_session(a.id, owner=None)
    with pytest.raises(NotFoundError):
        sessions.delete_session(a.id, owner="key_b")
    with pytest.raises(NotFoundError):
        sessions.set_session_state(a.id, "closed", owner="key_b")
    assert sessions.get_session(a.id, owner=ANY_OWNER).state == "open"


def test_session_input_errors(sessions: Sessions) -> None:
    with pytest.raises(StoreError, match=r"sensor must be one of .*'lidar'"):
        sessions.create_session("lidar", {}, owner_key_id=None)  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="session setup is not JSON-serialisable"):
        sessions.create_session("mono", {"fx": float("nan")}, owner_key_id=None)
    with pytest.raises(StoreError, match="session setup must be a JSON object"):
        sessions.create_session("mono", [1, 2], owner_key_id=None)  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="session id must match"):
        sessions.create_session("mono", {}, owner_key_id=None, session_id="../escape")
    s = sessions.create_session("mono", {}, owner_key_id=None, session_id="fixed")
    with pytest.raises(ConflictError, match="session 'fixed' already exists"):
        sessions.create_session("mono", {}, owner_key_id=None, session_id="fixed")
    with pytest.raises(StoreError, match="session state must be one of"):
        sessions.set_session_state(s.id, "paused", owner=ANY_OWNER)  # type: ignore[arg-type]
