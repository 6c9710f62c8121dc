"""service.data_dir: the layout's paths, and session ids and stored paths that would escape the root."""

from __future__ import annotations

from pathlib import Path

import pytest

from slam_service.service.data_dir import DataDir
from slam_service.service.store import StoreError


def test_data_dir_paths_and_session_id_check(tmp_path: Path) -> None:
    d = DataDir(tmp_path)
    root = tmp_path.resolve()
    assert d.db_path == root / "slam.db"
    assert d.segment_path("s1") == root / "sessions/s1/frames/frames.seg"
    assert d.snapshots_dir("s1") == root / "sessions/s1/snapshots"
    assert d.logs_dir("s1") == root / "sessions/s1/logs"
    assert d.exports_dir("s1") == root / "sessions/s1/exports"
    for bad in ("../etc", "a/b", "", "x" * 65, "a b"):
        with pytest.raises(StoreError, match="session id must match"):
            d.session_dir(bad)
    with pytest.raises(StoreError, match="escapes the data directory"):
        d.resolve("../outside")
