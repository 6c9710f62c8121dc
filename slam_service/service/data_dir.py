"""The data directory's layout (DESIGN.md, "Process model"); no path built here escapes it.

Layout under ``DATA_DIR``::

    slam.db (+ -wal, -shm)                  the SQLite index (store.Store)
    sessions/<id>/frames/frames.seg          the session's frame segment: every frame's parts, appended
                                             (segment.py); a frame's row names the spans of its parts
    sessions/<id>/snapshots/<upto_seq>-<token>.snap   engine snapshots (unique names: never overwritten)
    sessions/<id>/logs/                      worker process logs (text); sample logs are rows in the store
    sessions/<id>/exports/                   trajectories, maps, metrics written for download
    sessions/<id>/start.map                  the map a session starts from (a copy of the map file of
                                             POST /v1/sessions' ``map_id``, so a replay has it still)

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from slam_service.service.store import SESSION_ID_PATTERN, StoreError

DB_NAME: Final = "slam.db"
SEGMENT_NAME: Final = "frames.seg"


class DataDir:
    """Paths of the data directory (module docstring); session ids are checked, so no path escapes it."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()

    @property
    def db_path(self) -> Path:
        return self.root / DB_NAME

    @property
    def sessions_dir(self) -> Path:
        return self.root / "sessions"

    def session_dir(self, session_id: str) -> Path:
        if not SESSION_ID_PATTERN.fullmatch(session_id):
            raise StoreError(f"session id must match {SESSION_ID_PATTERN.pattern}, got {session_id!r}")
        return self.sessions_dir / session_id

    def frames_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "frames"

    def segment_path(self, session_id: str) -> Path:
        """The session's frame segment (segment.py): every frame's parts, appended."""
        return self.frames_dir(session_id) / SEGMENT_NAME

    def snapshots_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "snapshots"

    def logs_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "logs"

    def exports_dir(self, session_id: str) -> Path:
        return self.session_dir(session_id) / "exports"

    def start_map_path(self, session_id: str) -> Path:
        """The map file the session's pipeline takes before its first frame (``map_id``)."""
        return self.session_dir(session_id) / "start.map"

    def relative(self, path: Path) -> str:
        """``path`` relative to the root, as stored in the database (the data directory may move)."""
        return path.relative_to(self.root).as_posix()

    def resolve(self, relative: str) -> Path:
        path = (self.root / relative).resolve()
        if not path.is_relative_to(self.root):
            raise StoreError(f"stored path {relative!r} escapes the data directory {self.root}")
        return path
