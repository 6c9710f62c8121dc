"""Fixtures of the store tests: a fresh database with a deterministic clock, and its aggregates."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from slam_service.service.store import Store
from slam_service.service.store.api_keys import ApiKeys
from slam_service.service.store.database import Database
from slam_service.service.store.frames import Frames
from slam_service.service.store.operations import Operations
from slam_service.service.store.samples import SampleLogs
from slam_service.service.store.sessions import Sessions
from slam_service.service.store.snapshots import Snapshots


class Clock:
    """A deterministic clock (ns) so that timestamps written by the store can be compared exactly."""

    def __init__(self, start: int = 1_700_000_000_000_000_000) -> None:
        self.now = start

    def __call__(self) -> int:
        self.now += 1000
        return self.now


@pytest.fixture
def clock_from() -> Callable[[int], Clock]:
    """``clock_from(start)``: a deterministic clock whose first reading is ``start + 1000``."""
    return Clock


@pytest.fixture
def db(tmp_path: Path) -> Iterator[Database]:
    d = Database(tmp_path / "slam.db", clock=Clock())
    yield d
    d.close()


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    s = Store(tmp_path / "slam.db", clock=Clock())
    yield s
    s.close()


@pytest.fixture
def sessions(db: Database) -> Sessions:
    return Sessions(db)


@pytest.fixture
def frames(db: Database) -> Frames:
    return Frames(db)


@pytest.fixture
def samples(db: Database) -> SampleLogs:
    return SampleLogs(db)


@pytest.fixture
def snapshots(db: Database) -> Snapshots:
    return Snapshots(db)


@pytest.fixture
def operations(db: Database) -> Operations:
    return Operations(db)


@pytest.fixture
def api_keys(db: Database) -> ApiKeys:
    return ApiKeys(db)
