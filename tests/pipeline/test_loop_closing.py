"""Loop closing and map reuse on a short simulated loop (pipeline/loop_closing.py, map_import.py): a stereo
quadrotor flies 1.5 laps of a small room (``slam-service simulate --sensor stereo --duration 12`` in a 6 x 5
x 3 m room, smaller images). The second lap finds the first one's keyframes, the loop is confirmed and
the map corrected; the correction is checked against the simulator's ground truth. Then the first part's
map is saved, and the second part is localised in it without changing it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_service.config import PipelineConfig
from slam_service.eval.alignment import Alignment, align, apply_alignment
from slam_service.eval.association import associate, subset
from slam_service.geometry.lie import se3_inverse
from slam_service.io.map_file import load_map, map_bytes, map_from_bytes, save_map
from slam_service.io.sequence import open_sequence
from slam_service.messages import Trajectory
from slam_service.pipeline.map_export import map_from_pipeline
from slam_service.pipeline.map_import import take_map
from slam_service.pipeline.map_merge import merge_maps
from slam_service.pipeline.run import sensor_setup, sensor_stream
from slam_service.pipeline.slam import PipelineError, SlamPipeline
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

pytestmark = pytest.mark.slow

SIM = {
    "layout": "euroc",
    "sensor": "stereo",
    "vehicle": "quadrotor",
    "duration_s": 12.0,
    "seed": 3,
    "camera": {"width": 376, "height": 240},
    "world": {"room_size": [6.0, 5.0, 3.0]},
}
SPLIT = 180  # frames of the first part (9 s: a lap and a bit); the second part flies the first lap again


@pytest.fixture(scope="module")
def sim_loop(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_loop") / "seq"
    simulate_sequence(SimulationConfig.model_validate(SIM), out)
    return out


def _run(
    path: Path, config: PipelineConfig, frames: slice = slice(None), before: Path | None = None
) -> tuple[SlamPipeline, Trajectory]:
    with open_sequence(path) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "stereo"), config)
        if before is not None:
            take_map(pipeline, load_map(before), localize_only=True)
        for _ in pipeline.run(sensor_stream(seq, seq.frame_list[frames])):
            pass
        gt = seq.ground_truth_cam0()
    assert gt is not None
    return pipeline, gt


def _at(traj: Trajectory, t_ns: int) -> np.ndarray:
    return traj.poses[int(np.flatnonzero(traj.t_ns == t_ns)[0])]


def _fit(est: Trajectory, gt: Trajectory) -> Alignment:
    i, j = associate(est, gt)
    return align(subset(est, i), subset(gt, j), "se3")[1]


def _rmse(est: Trajectory, gt: Trajectory) -> float:
    i, j = associate(est, gt)
    return float(np.sqrt(np.mean(np.sum((est.poses[i, :3, 3] - gt.poses[j, :3, 3]) ** 2, axis=1))))


def _ate(est: Trajectory, gt: Trajectory) -> float:
    return _rmse(apply_alignment(est, _fit(est, gt)), gt)


@pytest.fixture(scope="module")
def closed(sim_loop: Path) -> tuple[SlamPipeline, Trajectory]:
    return _run(sim_loop, PipelineConfig())


def test_the_second_lap_closes_the_loop_and_the_correction_matches_the_ground_truth(
    sim_loop: Path, closed: tuple[SlamPipeline, Trajectory]
) -> None:
    pipeline, gt = closed
    report = pipeline.loop_closing_report()
    assert report["enabled"] is True
    loops = pipeline.loop_closer.loops if pipeline.loop_closer else []
    assert loops, report
    open_pipeline, _ = _run(sim_loop, PipelineConfig.model_validate({"loop": {"enabled": False}}))
    kf_closed, kf_open = pipeline.keyframe_trajectory(), open_pipeline.keyframe_trajectory()
    for loop in loops:
        assert loop.refined >= 50 and loop.fused > 0 and loop.loop_kf_id < loop.kf_id
        # the relative pose of the loop's two keyframes: the truth, what the corrected map says, and what
        # the same run without loop closing says (its drift over the lap)
        truth = se3_inverse(_at(gt, loop.loop_t_ns)) @ _at(gt, loop.t_ns)
        corrected = se3_inverse(_at(kf_closed, loop.loop_t_ns)) @ _at(kf_closed, loop.t_ns)
        drifted = se3_inverse(_at(kf_open, loop.loop_t_ns)) @ _at(kf_open, loop.t_ns)
        err_closed = np.linalg.norm(corrected[:3, 3] - truth[:3, 3])
        err_open = np.linalg.norm(drifted[:3, 3] - truth[:3, 3])
        assert err_closed < 0.02 and err_closed < 0.5 * err_open, (err_closed, err_open)
    # and the whole trajectory is better for it
    assert _ate(pipeline.trajectory(), gt) < 0.8 * _ate(open_pipeline.trajectory(), gt)


def test_the_second_part_is_localised_in_the_first_parts_map_without_changing_it(
    sim_loop: Path, tmp_path: Path
) -> None:
    first, gt = _run(sim_loop, PipelineConfig(), slice(0, SPLIT))
    path = tmp_path / "first.slammap"
    saved = map_from_pipeline(first, first.loop_closer.index, first.loop_closer.vocabulary)  # type: ignore[union-attr]
    save_map(saved, path)
    second, _ = _run(sim_loop, PipelineConfig(), slice(SPLIT, None), before=path)
    traj = second.trajectory()
    with open_sequence(sim_loop) as seq:
        frames = len(seq.frame_list) - SPLIT
    assert len(traj) >= 0.9 * frames  # relocalised at once, tracked to the end
    assert second.stats.keyframes == 0 and len(second.tracker.map.keyframes) == len(saved.kf_ids)
    # the map is as it was loaded
    again = map_from_pipeline(second, second.loop_closer.index, second.loop_closer.vocabulary)  # type: ignore[union-attr]
    np.testing.assert_array_equal(again.kf_T_w_c, saved.kf_T_w_c)
    np.testing.assert_array_equal(again.lm_p_w, saved.lm_p_w)
    np.testing.assert_array_equal(again.obs_lm_ids, saved.obs_lm_ids)
    # in the first part's frame: the alignment of the first part's trajectory to the truth, not a new one
    assert _rmse(apply_alignment(traj, _fit(first.trajectory(), gt)), gt) < 0.05


def test_a_map_of_another_sensor_or_vocabulary_is_refused(sim_loop: Path, tmp_path: Path) -> None:
    first, _ = _run(sim_loop, PipelineConfig(), slice(0, 20))
    path = tmp_path / "m.slammap"
    save_map(map_from_pipeline(first), path)  # no bags of words
    with open_sequence(sim_loop) as seq:
        p = SlamPipeline(sensor_setup(seq, "stereo"), PipelineConfig())
        with pytest.raises(PipelineError, match="holds no bags of words"):
            take_map(p, load_map(path), localize_only=True)
        mono = SlamPipeline(sensor_setup(seq, "mono"), PipelineConfig())
        with pytest.raises(PipelineError, match="a stereo map, but this run's sensor is mono"):
            take_map(mono, load_map(path), localize_only=True)
        orb = SlamPipeline(
            sensor_setup(seq, "stereo"), PipelineConfig.model_validate({"features": {"name": "orb"}})
        )
        with pytest.raises(PipelineError, match="features differ from this run's in name"):
            take_map(orb, load_map(path), localize_only=True)


def test_two_maps_of_the_same_place_are_merged_into_one_in_the_first_ones_frame(sim_loop: Path) -> None:
    first, gt = _run(sim_loop, PipelineConfig(), slice(0, SPLIT))
    second, _ = _run(sim_loop, PipelineConfig(), slice(SPLIT, None))  # its own map, in its own frame
    a = map_from_pipeline(first, first.loop_closer.index, first.loop_closer.vocabulary)  # type: ignore[union-attr]
    b = map_from_pipeline(second, second.loop_closer.index, second.loop_closer.vocabulary)  # type: ignore[union-attr]
    merged, report = merge_maps(a, b)
    assert len(merged.kf_ids) == len(a.kf_ids) + len(b.kf_ids) == report.keyframes
    assert report.fused > 100 and report.pairs_agreeing >= 3
    assert len(merged.lm_ids) == len(a.lm_ids) + len(b.lm_ids) - report.fused
    assert report.ba_cost_after <= report.ba_cost_before
    # the alignment found is the one the truth gives: each part's own fit to it, composed
    g_a, g_b = _fit(first.trajectory(), gt), _fit(second.trajectory(), gt)
    T_gt_a, T_gt_b = np.eye(4), np.eye(4)
    T_gt_a[:3, :3], T_gt_a[:3, 3] = g_a.R, g_a.t
    T_gt_b[:3, :3], T_gt_b[:3, 3] = g_b.R, g_b.t
    d = se3_inverse(se3_inverse(T_gt_a) @ T_gt_b) @ report.T_a_b
    assert np.linalg.norm(d[:3, 3]) < 0.05 and np.degrees(np.arccos((np.trace(d[:3, :3]) - 1) / 2)) < 2.0
    # one map: its keyframes fit the truth with one rigid motion
    assert _ate(Trajectory(merged.kf_t_ns, merged.keyframe_poses_c0()), gt) < 0.05
    assert map_from_bytes(map_bytes(merged)) == merged  # a valid map file
