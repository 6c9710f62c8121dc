"""service.durable: write_durable's fsync/rename order, observed through os."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from slam_service.service.durable import write_durable


def test_write_durable_fsyncs_file_then_renames_then_fsyncs_dir(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "deep" / "dir" / "out.bin"
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(src: str | Path, dst: str | Path) -> None:
        events.append(("replace", f"{src} -> {dst}"))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    write_durable(target, b"first")
    write_durable(target, b"second")
    assert target.read_bytes() == b"second"
    assert os.listdir(target.parent) == ["out.bin"]  # no temporary file left
    last = events[-3:]
    assert last[0][0] == "fsync" and ".out.bin.tmp-" in last[0][1]  # the data, under its temporary name
    assert last[1][0] == "replace" and last[1][1].endswith(f"-> {target}")
    assert last[2] == ("fsync", str(target.parent))  # the rename itself made durable
    # The directories created on the way were fsynced in their parents.
    assert ("fsync", str(tmp_path)) in events and ("fsync", str(tmp_path / "deep")) in events
