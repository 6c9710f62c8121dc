"""service.store.operations: an operation's life cycle, the input refused, idempotency keys per owner."""

from __future__ import annotations

import pytest

from slam_service.service.store import ANY_OWNER, ConflictError, NotFoundError, StoreError
from slam_service.service.store.operations import Operations
from slam_service.service.store.sessions import Sessions


def test_operation_life_cycle(operations: Operations, sessions: Sessions) -> None:
    op, created = operations.create_operation("upload", {"stage": "queued"}, owner_key_id="k")
    assert created and op.state == "pending" and not op.done and not op.cancel_requested
    s = sessions.create_session("rgbd", {}, owner_key_id="k")
    op = operations.update_operation(
        op.id, state="running", metadata={"stage": "frames", "frames_done": 3}, session_id=s.id
    )
    assert (op.state, op.metadata, op.session_id) == ("running", {"stage": "frames", "frames_done": 3}, s.id)
    assert operations.request_cancel(op.id, owner="k").cancel_requested
    with pytest.raises(NotFoundError, match="not found for API key 'other'"):
        operations.request_cancel(op.id, owner="other")
    assert [o.id for o in operations.list_operations(owner=ANY_OWNER, states=("pending", "running"))] == [
        op.id
    ]
    done = operations.finish_operation(op.id, "succeeded", response={"session_id": s.id})
    assert done.done and done.response == {"session_id": s.id} and done.error is None
    assert operations.list_operations(owner=ANY_OWNER, states=("pending", "running")) == []
    with pytest.raises(ConflictError, match=rf"operation '{op.id}' is already done \(succeeded\)"):
        operations.update_operation(op.id, metadata={})
    with pytest.raises(ConflictError):
        operations.finish_operation(op.id, "failed", error={"message": "late"})
    assert operations.request_cancel(op.id, owner="k").state == "succeeded"


def test_operation_input_errors(operations: Operations) -> None:
    op, _ = operations.create_operation("upload", {}, owner_key_id=None)
    with pytest.raises(StoreError, match="'failed' needs an error"):
        operations.finish_operation(op.id, "failed")
    with pytest.raises(StoreError, match="'succeeded' needs a response"):
        operations.finish_operation(op.id, "succeeded")
    with pytest.raises(StoreError, match="use finish_operation"):
        operations.update_operation(op.id, state="succeeded")  # type: ignore[arg-type]
    with pytest.raises(StoreError, match="operation metadata is not JSON-serialisable"):
        operations.update_operation(op.id, metadata={"x": object()})
    with pytest.raises(NotFoundError, match="session 'gone' not found"):
        operations.update_operation(op.id, session_id="gone")
    with pytest.raises(NotFoundError, match="session 'gone' not found"):
        operations.create_operation("export", {}, owner_key_id=None, session_id="gone")
    with pytest.raises(NotFoundError, match="operation 'nope' not found"):
        operations.get_operation("nope", owner=ANY_OWNER)
    assert operations.finish_operation(op.id, "cancelled").state == "cancelled"


def test_idempotency_keys_replay_per_owner(operations: Operations) -> None:
    first, created = operations.create_operation(
        "upload", {"n": 1}, owner_key_id="a", idempotency_key="K1", request_sha256="h1"
    )
    again, created_again = operations.create_operation(
        "upload", {"n": 2}, owner_key_id="a", idempotency_key="K1", request_sha256="h1"
    )
    assert created and not created_again and again == first
    with pytest.raises(ConflictError, match=rf"idempotency key 'K1' was already used .*{first.id}"):
        operations.create_operation("upload", {}, owner_key_id="a", idempotency_key="K1", request_sha256="h2")
    other, created_other = operations.create_operation(
        "upload", {}, owner_key_id="b", idempotency_key="K1", request_sha256="h2"
    )
    assert created_other and other.id != first.id
    assert len(operations.list_operations(owner=ANY_OWNER)) == 2  # the conflict created nothing
    assert operations.prune_idempotency_keys(older_than_ns=other.created_ns) == 1  # a's key only
    _, created_after_prune = operations.create_operation(
        "upload", {}, owner_key_id="a", idempotency_key="K1", request_sha256="h2"
    )
    assert created_after_prune
