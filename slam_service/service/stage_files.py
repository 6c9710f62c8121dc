"""The results a finished session keeps: its online and final stages as files (DESIGN.md, "Process model":
durable results, read without a worker).

Finishing a session (``service/finish.py``) runs the final bundle adjustment in the session's worker, which
moves its map; the results before it (``online``) and after it (``final``) are stored here, under the
session's ``exports/`` directory, as ``online.npz`` and ``final.npz``: the exact float64 poses and points
of ``engine.StageResults`` (a text format would round them), each written with ``durable.write_durable``
(fsynced, atomic). ``final.npz`` is written last, so a session whose final stage reads is finished. The
trajectory routes turn them into JSON or TUM / KITTI / EuRoC text with the same writers as the live
results (``results.py``), so the final TUM text is byte for byte ``slam-service run --final-ba``'s.

Every function touches one file; the callers run them in worker threads. Imports neither gtsam nor OpenCV.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path
from typing import Final, Literal

import numpy as np

from slam_service.messages import Trajectory
from slam_service.service.durable import write_durable
from slam_service.service.engine import FinishResult, MapPoints, StageResults

Stage = Literal["online", "final"]
STAGES: Final[tuple[Stage, ...]] = ("online", "final")
_ARRAYS: Final = ("t_ns", "poses", "kf_t_ns", "kf_poses", "ids", "p_w", "colour")


class StageFileError(Exception):
    """A stored stage file that does not read (the message names the file and what is wrong)."""


def stage_path(exports_dir: Path, stage: Stage) -> Path:
    return exports_dir / f"{stage}.npz"


def _encode(results: StageResults) -> bytes:
    buf = io.BytesIO()
    np.savez(
        buf,
        t_ns=results.trajectory.t_ns,
        poses=results.trajectory.poses,
        kf_t_ns=results.keyframes.t_ns,
        kf_poses=results.keyframes.poses,
        ids=results.points.ids,
        p_w=results.points.p_w,
        colour=results.points.colour,
    )
    return buf.getvalue()


def write_stages(exports_dir: Path, result: FinishResult) -> None:
    """Store both stages of a finish (``final.npz`` last: its presence says the session is finished)."""
    write_durable(stage_path(exports_dir, "online"), _encode(result.online))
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
    return StageResults(
        Trajectory(a["t_ns"], a["poses"]),
        Trajectory(a["kf_t_ns"], a["kf_poses"]),
        MapPoints(a["ids"].astype(np.int64), a["p_w"].astype(np.float64), a["colour"].astype(np.uint8)),
    )
