"""Maps as resources of the service (``GET /v1/maps``, ``POST /v1/sessions`` with ``map_id``).

A map is the map file a finish stored for a session whose pipeline has a loop closer (stereo, RGB-D:
``stage_files.map_path``); its id is the session's, so a finished session has at most one map and its
owner is the session's. Sessions without a loop closer (mono, odometry, GPS, ``loop.enabled`` false) store
no map file and have no map. The metadata comes from the file's header (``io/map_file.py``), read without
the arrays.

A session created from a map gets a copy of the file in its own folder (``DataDir.start_map_path``), which
its worker takes at every open (``worker/main.py``): a replay after a restart starts from the same bytes,
also once the map's session is deleted. :func:`map_mismatch` compares the map's sensor setup with the new
session's here, in the API process, with the fields the pipeline's check (``map_import.check_fits``)
depends on, so a map that does not fit is refused at creation and not when the worker opens.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

from slam_service.config import PipelineConfig
from slam_service.io.array_zip import DAMAGED
from slam_service.io.map_file import FORMAT, VERSION, MapFileError, SlamMap, map_from_bytes
from slam_service.messages import SensorKind
from slam_service.service.durable import write_durable
from slam_service.service.files import FrameStore
from slam_service.service.session_setup import SessionSetup
from slam_service.service.stage_files import is_finished, map_path
from slam_service.service.store import NotFoundError, OwnerFilter, SessionRecord, StoreError


@dataclass(frozen=True)
class MapRecord:
    """A stored map: its id (its session's), sensor, counts, file size and when it was stored [Unix ns]."""

    id: str
    session_id: str
    sensor: SensorKind
    keyframes: int
    landmarks: int
    observations: int
    size_bytes: int
    created_ns: int
    path: Path


class MapStoreError(StoreError):
    """A stored map file whose header does not read (the message names the map and what is wrong)."""


def _header(path: Path, map_id: str) -> dict[str, Any]:
    """The file's ``header.json`` (the arrays are not read)."""
    try:
        with zipfile.ZipFile(path) as zf:
            header = json.loads(zf.read("header.json"))
    except (*DAMAGED, KeyError, ValueError) as e:
        raise MapStoreError(
            f"map {map_id!r}: its stored file does not read ({type(e).__name__}: {e})"
        ) from None
    if not isinstance(header, dict) or header.get("format") != FORMAT or header.get("version") != VERSION:
        raise MapStoreError(f"map {map_id!r}: its stored file is not a version {VERSION} map file")
    return header


def _record(frames: FrameStore, session: SessionRecord) -> MapRecord | None:
    """The session's map, None when it has none (not finished, or no loop closer)."""
    exports = frames.data_dir.exports_dir(session.id)
    path = map_path(exports)
    if not is_finished(exports) or not path.is_file():
        return None
    header = _header(path, session.id)
    counts = header.get("counts") or {}
    stat = path.stat()
    return MapRecord(
        id=session.id,
        session_id=session.id,
        sensor=cast(SensorKind, header.get("sensor")),  # checked when the map was written
        keyframes=int(counts.get("keyframes", 0)),
        landmarks=int(counts.get("landmarks", 0)),
        observations=int(counts.get("observations", 0)),
        size_bytes=stat.st_size,
        created_ns=stat.st_mtime_ns,
        path=path,
    )


def list_maps(frames: FrameStore, *, owner: OwnerFilter, limit: int | None = None) -> list[MapRecord]:
    """The maps of ``owner``'s sessions, in the sessions' order (oldest first), at most ``limit``."""
    out: list[MapRecord] = []
    for session in frames.store.list_sessions(owner=owner, state="closed"):
        if limit is not None and len(out) >= limit:
            break
        record = _record(frames, session)
        if record is not None:
            out.append(record)
    return out


def get_map(frames: FrameStore, map_id: str, *, owner: OwnerFilter) -> MapRecord:
    """One map of ``owner``; :class:`NotFoundError` for another key's, or a session without a map."""
    try:
        session = frames.store.get_session(map_id, owner=owner)
    except (NotFoundError, StoreError):
        raise NotFoundError(f"map {map_id!r} not found") from None
    record = _record(frames, session)
    if record is None:
        raise NotFoundError(
            f"map {map_id!r} not found (session {map_id!r} has no map: it is not finished, or its pipeline "
            "had no loop closer: mono, odometry, GPS or loop.enabled false)"
        )
    return record


def read_map(record: MapRecord) -> bytes:
    return record.path.read_bytes()


def map_mismatch(m: SlamMap, setup: SessionSetup, config: dict[str, Any] | None) -> str | None:
    """What of the new session's setup does not fit map ``m`` (the checks of ``map_import.check_fits``
    and the map file's setup), None when it fits."""
    if m.mode != setup.pipeline_mode:
        return f"a {m.sensor} map, but the session's sensor is {setup.sensor} ({setup.pipeline_mode})"
    if len(m.cameras) != len(setup.cameras):
        return f"the map has {len(m.cameras)} cameras, the session {len(setup.cameras)}"
    for i, (a, b) in enumerate(zip(m.cameras, setup.cameras, strict=True)):
        if a != b:
            return f"cameras[{i}] differ from the map's (size, intrinsics or distortion)"
        if not np.array_equal(m.T_b_c[i], setup.T_b_c[i]):
            return f"cameras[{i}].T_b_c differs from the map's"
    if setup.pipeline_mode == "rgbd" and (
        m.depth_scale != setup.depth_scale or tuple(m.depth_invalid) != tuple(setup.depth_invalid)
    ):
        return "depth differs from the map's (scale or invalid values)"
    if setup.odometry or setup.gps:
        return "a session that fuses odometry or GPS has no loop closer to find the camera in a map"
    cfg = PipelineConfig.model_validate(config or {})
    if not cfg.loop.enabled:
        return "config.loop.enabled is false: the session has no loop closer to find the camera in the map"
    features = cfg.features.model_dump(mode="json")
    diff = sorted(k for k in features if m.features.get(k) != features[k])
    if diff:
        return f"config.features differ from the map's in {', '.join(diff)}"
    return None


def load_start_map(frames: FrameStore, map_id: str, *, owner: OwnerFilter) -> tuple[SlamMap, bytes]:
    """The map a new session starts from, read and checked whole; :class:`NotFoundError` as
    :func:`get_map`, :class:`MapStoreError` when its file does not read."""
    data = read_map(get_map(frames, map_id, owner=owner))
    try:
        return map_from_bytes(data, f"map {map_id!r}"), data
    except MapFileError as e:
        raise MapStoreError(str(e)) from None


def store_start_map(frames: FrameStore, session_id: str, data: bytes) -> None:
    """The session's copy of its start map (durable: written before the session's row exists)."""
    write_durable(frames.data_dir.start_map_path(session_id), data)
