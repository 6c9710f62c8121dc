"""An upload as received: its folders under ``uploads/`` (staged, then one per operation), the safe name
of its archive and the operation's first metadata.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final, Literal, get_args

from slam_service.messages import SensorKind
from slam_service.service.durable import ensure_dir, fsync_dir
from slam_service.service.store import StoreError
from slam_service.service.upload_errors import INVALID_ARGUMENT, UploadError

KIND: Final = "upload"
UPLOADS_DIR: Final = "uploads"
ARCHIVE_DIR: Final = "archive"
CAMERA_NAME: Final = "camera.yaml"
STAGING_PREFIX: Final = ".tmp-"
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")
_MAX_NAME: Final = 120

RequestedFormat = Literal["auto", "tum", "euroc", "kitti"]


def safe_filename(name: str | None) -> str:
    """A client's file name reduced to ``[A-Za-z0-9._-]`` (no folders, no leading dot), or ``archive``."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1]
    clean = _SAFE_NAME.sub("_", base).lstrip(".")[:_MAX_NAME]
    return clean or "archive"


def initial_metadata(
    sensor: SensorKind, format: RequestedFormat, *, odometry: bool = False, gps: bool = False
) -> dict[str, Any]:
    """The stored metadata of a new upload (``api.schemas.OperationMetadata`` without the record's fields:
    state, cancel_requested, create_time and update_time come from the operation's row)."""
    if sensor not in get_args(SensorKind):
        raise UploadError(INVALID_ARGUMENT, f"sensor must be one of {', '.join(get_args(SensorKind))}")
    if format not in get_args(RequestedFormat):
        raise UploadError(INVALID_ARGUMENT, f"format must be one of {', '.join(get_args(RequestedFormat))}")
    return {
        "kind": KIND,
        "stage": "queued",
        "frames_total": None,
        "frames_done": 0,
        "fps": None,
        "session_id": None,
        "sensor": sensor,
        "format": None if format == "auto" else format,
        # wheel odometry and GPS to fuse (absent when neither is: the metadata of earlier uploads)
        **({"aiding": {"odometry": odometry, "gps": gps}} if odometry or gps else {}),
    }


@dataclass(frozen=True)
class StagedUpload:
    """An upload being received in ``uploads/.tmp-<token>/``: the archive is spooled to ``spool_path``
    (placed as ``archive/<name>`` by :meth:`UploadFolders.seal`), the camera part to ``camera_path``."""

    directory: Path

    @property
    def spool_path(self) -> Path:
        return self.directory / ".archive.part"

    @property
    def camera_path(self) -> Path:
        return self.directory / CAMERA_NAME


def member_names(message: str, directory: Path) -> str:
    """Name archive members as ``<archive name>/<member>``, not by the server's data directory."""
    for prefix in (
        directory / ARCHIVE_DIR,
        directory,
        directory.resolve() / ARCHIVE_DIR,
        directory.resolve(),
    ):
        message = message.replace(f"{prefix}/", "")
    return message


class UploadFolders:
    """``uploads/``: staging folders of uploads being received, and ``<op>/`` of each unfinished operation
    (``archive/<name>``, ``camera.yaml``)."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def stage(self) -> StagedUpload:
        """A fresh staging folder for an upload being received."""
        ensure_dir(self.root)
        staged = StagedUpload(self.root / f"{STAGING_PREFIX}{secrets.token_hex(8)}")
        staged.directory.mkdir()
        return staged

    def discard(self, staged: StagedUpload) -> None:
        """Remove a staging folder (the request failed, or it repeated an idempotent request)."""
        shutil.rmtree(staged.directory, ignore_errors=True)

    def seal(self, staged: StagedUpload, archive_name: str | None) -> None:
        """Place the spooled archive as ``archive/<safe name>`` and fsync the staged files and folders."""
        archive_dir = staged.directory / ARCHIVE_DIR
        archive_dir.mkdir()
        for path in (staged.spool_path, staged.camera_path):
            if path.is_file():
                with open(path, "rb") as f:
                    os.fsync(f.fileno())
        os.replace(staged.spool_path, archive_dir / safe_filename(archive_name))
        fsync_dir(archive_dir)
        fsync_dir(staged.directory)

    def place(self, staged: StagedUpload, op_id: str) -> None:
        """Rename a sealed staging folder to the operation's folder (after its row is committed)."""
        os.replace(staged.directory, self.path(op_id))
        fsync_dir(self.root)

    def path(self, op_id: str) -> Path:
        if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", op_id):
            raise StoreError(f"operation id must match [A-Za-z0-9_-]{{1,64}}, got {op_id!r}")
        return self.root / op_id

    def remove(self, op_id: str) -> None:
        """Remove a done operation's folder."""
        shutil.rmtree(self.path(op_id), ignore_errors=True)
        if self.root.is_dir():
            fsync_dir(self.root)
