"""service.store.schema: migrations (a no-op reopen, pending ones applied on open, a version-1 row read
after the upgrade) and the databases that are refused (a future version, a foreign or corrupt file)."""

from __future__ import annotations

import sqlite3
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from slam_service.service.store import (
    ANY_OWNER,
    SCHEMA_VERSION,
    FramePart,
    Migration,
    Store,
    StoreError,
    schema,
)


def test_reopening_at_current_version_is_a_no_op(tmp_path: Path, clock_from: Callable[[int], Any]) -> None:
    path = tmp_path / "slam.db"
    with Store(path, clock=clock_from(1)) as s:
        s.create_session("mono", {"k": 1}, owner_key_id=None)
        assert s.schema_version() == SCHEMA_VERSION
    before = path.read_bytes()  # the last close checkpointed the WAL into the file
    with Store(path, clock=clock_from(10**18)) as s:
        assert s.schema_version() == SCHEMA_VERSION
        assert len(s.list_sessions(owner=ANY_OWNER)) == 1
    assert path.read_bytes() == before
    raw = sqlite3.connect(path)
    rows = raw.execute("SELECT version, applied_ns FROM schema_migrations").fetchall()
    raw.close()
    assert [v for v, _ in rows] == list(range(1, SCHEMA_VERSION + 1))
    assert all(t < 10**17 for _, t in rows)  # applied once, by the first clock


def test_pending_migrations_are_applied_on_open(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "slam.db"
    with Store(path) as s:
        sid = s.create_session("rgbd", {}, owner_key_id=None).id
    v2 = Migration(SCHEMA_VERSION + 1, "test table", ("CREATE TABLE extra (x INTEGER) STRICT",))
    monkeypatch.setattr(schema, "MIGRATIONS", (*schema.MIGRATIONS, v2))
    monkeypatch.setattr(schema, "SCHEMA_VERSION", v2.version)
    with Store(path) as s:
        assert s.schema_version() == v2.version
        assert s.get_session(sid, owner=ANY_OWNER).sensor == "rgbd"
    raw = sqlite3.connect(path)
    assert raw.execute("SELECT COUNT(*) FROM extra").fetchone()[0] == 0
    versions = [r[0] for r in raw.execute("SELECT version FROM schema_migrations ORDER BY version")]
    assert versions == list(range(1, v2.version + 1))
    raw.close()


def test_a_version_1_frame_row_reads_as_a_whole_file_after_the_upgrade(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "slam.db"
    with monkeypatch.context() as m:
        m.setattr(schema, "MIGRATIONS", schema.MIGRATIONS[:1])
        m.setattr(schema, "SCHEMA_VERSION", 1)
        with Store(path) as s:
            sid = s.create_session("rgbd", {}, owner_key_id=None).id
    raw = sqlite3.connect(path)
    raw.execute(
        "INSERT INTO frames VALUES (?, 0, 5, 'ab', 'f/0.image.png', 10, NULL, NULL, 'f/0.depth.png', 20, 7)",
        (sid,),
    )
    raw.commit()
    raw.close()
    with Store(path) as s:
        assert s.schema_version() == SCHEMA_VERSION >= 2
        assert s.get_frame(sid, 0).parts == {
            "image": FramePart("f/0.image.png", 10, 0),
            "depth": FramePart("f/0.depth.png", 20, 0),
        }


def test_database_from_a_future_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "slam.db"
    Store(path).close()
    raw = sqlite3.connect(path)
    raw.execute("INSERT INTO schema_migrations VALUES (?, 'from the future', 0)", (SCHEMA_VERSION + 1,))
    raw.commit()
    raw.close()
    with pytest.raises(
        StoreError, match=rf"schema version {SCHEMA_VERSION + 1}, newer than .* \({SCHEMA_VERSION}\)"
    ):
        Store(path)


def test_foreign_and_corrupt_files_are_refused(tmp_path: Path) -> None:
    foreign = tmp_path / "other.db"
    raw = sqlite3.connect(foreign)
    raw.execute("CREATE TABLE photos (x)")
    raw.close()
    with pytest.raises(StoreError, match=r"not a slam-service database.*photos"):
        Store(foreign)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not SQLite" * 100)
    with pytest.raises(StoreError, match=r"junk\.db"):
        Store(junk)
    with pytest.raises(StoreError, match="does not exist"):
        Store(tmp_path / "missing" / "slam.db")
