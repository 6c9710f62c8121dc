"""api.engine_calls: the session manager's errors as problems (statuses, types, Retry-After), the hooks
as a result source (503 without an engine or while the service is stopped), and a restoring session's
503 with Retry-After."""

from __future__ import annotations

import asyncio
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from api.engine_calls import ResultSource, call, settled, source
from api.problems import TYPE_BASE, ApiError
from api.settings import Settings
from api.state import ServiceNotReady, ServiceState
from slam_service.service.engine import EngineError
from slam_service.service.session_errors import CapacityError, SessionError, SessionFailedError


def raising(e: Exception) -> Any:
    def fn() -> None:
        raise e

    return fn


@pytest.mark.parametrize(
    ("error", "status", "slug", "retry_after"),
    [
        (CapacityError("all 2 live-session slots are taken"), 503, None, "5"),
        (SessionFailedError("its worker kept dying"), 409, "session-failed", None),
        (SessionError("no engine for it"), 409, "session-cannot-run", None),
        (EngineError("timed out"), 503, None, "1"),
    ],
)
def test_the_managers_errors_become_problems(
    error: Exception, status: int, slug: str | None, retry_after: str | None
) -> None:
    with pytest.raises(ApiError) as info:
        asyncio.run(call("s1", raising(error)))
    assert info.value.status == status
    assert info.value.type == ("about:blank" if slug is None else TYPE_BASE + slug)
    assert info.value.headers.get("Retry-After") == retry_after
    assert str(error) in info.value.detail


def test_a_call_returns_what_the_function_returns() -> None:
    assert asyncio.run(call("s1", lambda a, *, b: a + b, 2, b=3)) == 5


class Restoring:
    """A result source whose session replays its snapshot (or not)."""

    def __init__(self, restoring: bool) -> None:
        self.restoring = restoring

    def status(self, session_id: str) -> Any:
        return SimpleNamespace(restoring=self.restoring, restored_upto_seq=30, last_processed_seq=12)

    def __getattr__(self, name: str) -> Any:  # the rest of ResultSource: never called here
        if name in (
            "open",
            "estimate",
            "trajectory",
            "landmarks",
            "keyframe_map",
            "keyframe_covariances",
            "events",
        ):
            return lambda *a, **k: None
        raise AttributeError(name)


def test_source_and_settled(tmp_path: Path) -> None:
    state = ServiceState(Settings(data_dir=tmp_path))
    with pytest.raises(ServiceNotReady):  # not started: no store, no hooks
        source(state)
    state.open()
    try:
        with pytest.raises(ApiError) as info:
            source(state)  # started without an engine
        assert info.value.status == 503 and "runs no session engine" in info.value.detail
        state.hooks = Restoring(False)  # type: ignore[assignment]
        assert isinstance(state.hooks, ResultSource)
        assert asyncio.run(settled(state, "s1")) is state.hooks
        state.hooks = Restoring(True)  # type: ignore[assignment]
        with pytest.raises(ApiError) as info:
            asyncio.run(settled(state, "s1"))
        assert info.value.status == 503 and info.value.headers["Retry-After"] == "2"
        assert "up to seq 30 are replaying (at seq 12)" in info.value.detail
    finally:
        state.hooks = None
        state.close()
