"""The results a finished session keeps: its online and final stages as files (DESIGN.md, "Process model":
durable results, read without a worker).

Finishing a session (``service/finish.py``) runs the final bundle adjustment in the session's worker, which
moves its map; the results before it (``online``) and after it (``final``) are stored here, under the
session's ``exports/`` directory, as ``online.npz`` and ``final.npz``: the exact float64 poses, points and
observations of ``engine.StageResults`` (a text format would round them; the map's camera is its session
JSON, ``session_setup.camera_to_document``), each written with ``durable.write_durable`` (fsynced,
atomic). A pipeline with a loop closer (stereo, RGB-D) also gives its final map as a map file
(``io/map_file.py``, the bytes ``slam-service run --final-ba --map-out`` saves), stored as ``final.map``
before ``final.npz``: the map ``GET /v1/maps/{id}`` serves (``service/maps.py``). ``final.npz`` is
written last, so a session whose final stage reads is finished. The
trajectory routes turn them into JSON or TUM / KITTI / EuRoC text with the same writers as the live
results (``results.py``), so the final TUM text is byte for byte ``slam-service run --final-ba``'s; the
map routes make JSON, PLY and the COLMAP model of it the same way.

Every function touches one file; the callers run them in worker threads. Imports neither gtsam nor OpenCV.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Final, Literal

import numpy as np

from slam_service.messages import Trajectory
from slam_service.service.durable import write_durable
from slam_service.service.engine import EngineError, FinishResult, KeyframeMap, MapPoints, StageResults
from slam_service.service.session_setup import camera_from_document, camera_to_document

Stage = Literal["online", "final"]
STAGES: Final[tuple[Stage, ...]] = ("online", "final")
_ARRAYS: Final = (
    "t_ns",
    "poses",
    "kf_t_ns",
    "kf_poses",
    "camera",
    "map_kf_ids",
    "map_kf_t_ns",
    "map_T_w_c",
    "ids",
    "p_w",
    "colour",
    "obs_image",
    "obs_point",
    "obs_uv",
)


class StageFileError(Exception):
    """A stored stage file that does not read (the message names the file and what is wrong)."""


def stage_path(exports_dir: Path, stage: Stage) -> Path:
    return exports_dir / f"{stage}.npz"


def _encode(results: StageResults) -> bytes:
    m = results.map
    camera = json.dumps(camera_to_document(m.camera, np.eye(4)), allow_nan=False)
    buf = io.BytesIO()
    np.savez(
        buf,
        t_ns=results.trajectory.t_ns,
        poses=results.trajectory.poses,
        kf_t_ns=results.keyframes.t_ns,
        kf_poses=results.keyframes.poses,
        camera=np.array(camera),
        map_kf_ids=m.kf_ids,
        map_kf_t_ns=m.kf_t_ns,
        map_T_w_c=m.T_w_c,
        ids=m.points.ids,
        p_w=m.points.p_w,
        colour=m.points.colour,
        obs_image=m.obs_image,
        obs_point=m.obs_point,
        obs_uv=m.obs_uv,
    )
    return buf.getvalue()


def map_path(exports_dir: Path) -> Path:
    """The session's final map file (module docstring)."""
    return exports_dir / "final.map"


def write_stages(exports_dir: Path, result: FinishResult) -> None:
    """Store both stages of a finish and its map file (``final.npz`` last: its presence says the session
    is finished, so a finished session's map is there when it has one)."""
    write_durable(stage_path(exports_dir, "online"), _encode(result.online))
    if result.map_file is not None:
        write_durable(map_path(exports_dir), result.map_file)
    write_durable(stage_path(exports_dir, "final"), _encode(result.final))


def is_finished(exports_dir: Path) -> bool:
    """Whether the session's finish stored its results."""
    return stage_path(exports_dir, "final").is_file()


def read_stage(exports_dir: Path, stage: Stage) -> StageResults | None:
    """The stored stage, None when the session was not finished."""
    path = stage_path(exports_dir, stage)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [name for name in _ARRAYS if name not in z.files]
            if missing:
                raise StageFileError(f"{path.name}: arrays {missing} are missing")
            a = {name: z[name] for name in _ARRAYS}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise StageFileError(f"{path.name} does not read: {e}") from None
    try:
        camera, _ = camera_from_document(json.loads(str(a["camera"])))
    except (EngineError, ValueError) as e:
        raise StageFileError(f"{path.name}: the map's camera does not read: {e}") from None
    points = MapPoints(a["ids"].astype(np.int64), a["p_w"].astype(np.float64), a["colour"].astype(np.uint8))
    kmap = KeyframeMap(
        camera,
        a["map_kf_ids"].astype(np.int64),
        a["map_kf_t_ns"].astype(np.int64),
        a["map_T_w_c"].astype(np.float64),
        points,
        a["obs_image"].astype(np.int64),
        a["obs_point"].astype(np.int64),
        a["obs_uv"].astype(np.float64),
    )
    return StageResults(Trajectory(a["t_ns"], a["poses"]), Trajectory(a["kf_t_ns"], a["kf_poses"]), kmap)
