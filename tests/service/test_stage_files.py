"""service.stage_files: a finished session's stages read back bit for bit; ``final.npz`` says the session is
finished; a damaged file is a StageFileError naming it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel
from slam_service.messages import Trajectory
from slam_service.service.engine import FinishResult, KeyframeMap, MapPoints, StageResults
from slam_service.service.stage_files import (
    StageFileError,
    is_finished,
    map_path,
    read_stage,
    stage_path,
    write_stages,
)


def _stage(seed: int, n: int) -> StageResults:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(n, 3))
    t = np.cumsum(rng.integers(1, 10**8, n)).astype(np.int64)
    points = MapPoints(
        np.arange(5, dtype=np.int64) * 7, rng.normal(size=(5, 3)), rng.integers(0, 256, (5, 3), np.uint8)
    )
    obs = rng.integers(0, 5, 11)
    kmap = KeyframeMap(
        CameraModel(376, 240, 190.25, 190.5, 187.5, 119.5),
        np.arange(n // 2 + 1, dtype=np.int64),
        t[::2],
        poses[::2],
        points,
        obs % (n // 2 + 1),
        obs,
        rng.uniform(0, 376, (11, 2)),
    )
    return StageResults(Trajectory(t, poses), Trajectory(t[::2], poses[::2]), kmap)


def test_both_stages_read_back_bit_for_bit(tmp_path: Path) -> None:
    online, final = _stage(1, 9), _stage(2, 9)
    assert not is_finished(tmp_path) and read_stage(tmp_path, "final") is None
    write_stages(tmp_path, FinishResult(online, final, 9, 5, {"method": "lm"}))
    assert is_finished(tmp_path)
    for stage, want in (("online", online), ("final", final)):
        got = read_stage(tmp_path, stage)
        assert got is not None
        for a, b in (
            (got.trajectory.t_ns, want.trajectory.t_ns),
            (got.trajectory.poses, want.trajectory.poses),
            (got.keyframes.t_ns, want.keyframes.t_ns),
            (got.keyframes.poses, want.keyframes.poses),
            (got.points.ids, want.points.ids),
            (got.points.p_w, want.points.p_w),
            (got.points.colour, want.points.colour),
            (got.map.kf_ids, want.map.kf_ids),
            (got.map.kf_t_ns, want.map.kf_t_ns),
            (got.map.T_w_c, want.map.T_w_c),
            (got.map.obs_image, want.map.obs_image),
            (got.map.obs_point, want.map.obs_point),
            (got.map.obs_uv, want.map.obs_uv),
        ):
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
        assert got.map.camera == want.map.camera


def test_the_map_file_is_stored_when_the_finish_gives_one(tmp_path: Path) -> None:
    """A pipeline with a loop closer gives its map file's bytes: stored as they are; none without."""
    without, with_map = tmp_path / "a", tmp_path / "b"
    write_stages(without, FinishResult(_stage(1, 3), _stage(1, 3), 3, 0, None, "no keyframes"))
    assert is_finished(without) and not map_path(without).exists()
    data = bytes(range(256)) * 3
    write_stages(with_map, FinishResult(_stage(1, 3), _stage(2, 3), 3, 2, {"method": "lm"}, map_file=data))
    assert is_finished(with_map) and map_path(with_map).read_bytes() == data


def test_a_damaged_stage_file_names_itself(tmp_path: Path) -> None:
    write_stages(tmp_path, FinishResult(_stage(1, 3), _stage(1, 3), 3, 0, None, "no keyframes"))
    stage_path(tmp_path, "final").write_bytes(b"not a zip")
    with pytest.raises(StageFileError, match=r"final\.npz does not read"):
        read_stage(tmp_path, "final")
    buf = stage_path(tmp_path, "online")
    np.savez(buf, t_ns=np.zeros(0, np.int64))
    with pytest.raises(StageFileError, match=r"online\.npz: arrays \['poses'"):
        read_stage(tmp_path, "online")
