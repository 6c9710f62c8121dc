"""Durable file writes: fsynced directories, atomic replacement, temporary names recovery removes.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Final

TMP_MARK: Final = ".tmp-"


def fsync_dir(path: Path) -> None:
    """fsync a directory, making the names created, renamed or removed in it durable."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def ensure_dir(path: Path) -> None:
    """Create ``path`` and its missing parents, fsyncing each new directory's parent."""
    if path.is_dir():
        return
    ensure_dir(path.parent)
    try:
        path.mkdir()
    except FileExistsError:
        if not path.is_dir():
            raise
        return
    fsync_dir(path.parent)


def stage_file(path: Path, data: bytes) -> Path:
    """Write ``data`` to a fresh temporary file beside ``path`` and fsync it; returns the temporary path."""
    tmp = path.with_name(f".{path.name}{TMP_MARK}{secrets.token_hex(6)}")
    with open(tmp, "xb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    return tmp


def unlink_quietly(paths: list[Path]) -> None:
    for p in paths:
        p.unlink(missing_ok=True)


def write_durable(path: str | Path, data: bytes) -> None:
    """Atomically replace ``path`` by ``data``: temp file in the same directory, flush + fsync, os.replace,
    fsync the directory. A crash leaves the old content or the new one, never a mix."""
    path = Path(path)
    ensure_dir(path.parent)
    tmp = stage_file(path, data)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def is_temporary(path: Path) -> bool:
    return path.name.startswith(".") and TMP_MARK in path.name
