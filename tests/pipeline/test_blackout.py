"""A camera blackout bridged by the IMU (pipeline/imu_prediction.py, frontend/tracker.py): a simulated
stereo quadrotor with IMU (``slam-service simulate --sensor stereo --vehicle quadrotor --duration 6``,
smaller images) whose frames 70-89 (1 s at 20 Hz) are black in both cameras. Stereo-inertial places those
frames by the IMU (state inertial) close to the simulator's poses, starts no new map and tracks the old
map when the images return; stereo alone loses them."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_service.config import PipelineConfig
from slam_service.eval import evaluate
from slam_service.geometry.lie import se3_inverse, so3_log
from slam_service.io.sequence import open_sequence
from slam_service.messages import Trajectory
from slam_service.pipeline.run import sensor_setup, sensor_stream
from slam_service.pipeline.slam import SlamPipeline
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

SIM = {
    "layout": "euroc",
    "sensor": "stereo",
    "vehicle": "quadrotor",
    "duration_s": 6.0,
    "seed": 3,
    "camera": {"width": 376, "height": 240},
}
BLACK = range(70, 90)  # 3.5 s to 4.5 s: after the IMU's initialisation, 1 s without images
# a keyframe at least every 0.2 s, so that the IMU's initialisation (10 keyframes) comes before 3.5 s
# stereo alone: after the blackout the camera sees a part of the room no keyframe saw, so relocalisation
# fails and a new map starts 0.5 s later
CONFIG = PipelineConfig.model_validate(
    {"tracking": {"kf_max_interval_s": 0.2}, "loop": {"relocalise_s": 0.5}}
)


@pytest.fixture(scope="module")
def sim_blackout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_blackout") / "seq"
    simulate_sequence(SimulationConfig.model_validate(SIM), out)
    for cam in ("cam0", "cam1"):
        names = sorted((out / "mav0" / cam / "data").glob("*.png"))
        for k in BLACK:
            image = cv2.imread(str(names[k]), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(names[k]), np.zeros_like(image))
    return out


def _run(path: Path, sensor: str) -> tuple[SlamPipeline, dict[int, str], Trajectory]:
    """The pipeline after the whole sequence, each frame's tracking state by seq, and the ground truth."""
    inertial = sensor == "stereo-inertial"
    with open_sequence(path) as seq:
        setup = sensor_setup(seq, "stereo-inertial" if inertial else "stereo")
        pipeline = SlamPipeline(setup, CONFIG, inertial=inertial)
        states = {res.seq: res.state for res in pipeline.run(sensor_stream(seq, seq.frame_list))}
        gt = seq.ground_truth_cam0()
    assert gt is not None
    return pipeline, states, gt


@pytest.fixture(scope="module")
def inertial_run(sim_blackout: Path) -> tuple[SlamPipeline, dict[int, str], Trajectory]:
    return _run(sim_blackout, "stereo-inertial")


def test_black_frames_are_placed_by_the_imu_in_the_same_map(
    inertial_run: tuple[SlamPipeline, dict[int, str], Trajectory],
) -> None:
    pipeline, states, _gt = inertial_run
    report = pipeline.backend.inertial_report()
    assert report is not None and report["initialised"]
    t_black = pipeline.trajectory().t_ns[BLACK.start]
    assert report["init_t_ns"] < t_black  # the IMU was on before the images went
    assert [states[k] for k in BLACK] == ["inertial"] * len(BLACK)
    assert all(states[k] in ("ok", "weak") for k in states if k not in BLACK)
    st = pipeline.stats
    assert st.frames_inertial == len(BLACK) and st.frames_tracked == len(states) - len(BLACK)
    assert st.segments == 1 and st.losses == 0
    # the first frame after the blackout is tracked against landmarks of the keyframes before it
    kfs = sorted(pipeline.tracker.map.keyframes.values(), key=lambda k: k.t_ns)
    after = next(k for k in kfs if k.frame_seq >= BLACK.stop)
    before = [k for k in kfs if k.frame_seq < BLACK.start]
    old = np.concatenate([k.landmark_ids for k in before])
    assert after.frame_seq == BLACK.stop
    assert np.isin(after.landmark_ids, old).sum() >= CONFIG.tracking.min_inliers_weak


def test_the_imu_poses_follow_the_simulator_and_the_whole_run_stays_accurate(
    inertial_run: tuple[SlamPipeline, dict[int, str], Trajectory],
) -> None:
    pipeline, _states, gt = inertial_run
    traj = pipeline.trajectory()
    assert len(traj) == len(_states)  # every frame has a pose, the black ones too
    # relative to the last frame seen before the blackout, against the truth (no alignment needed)
    i0 = BLACK.start - 1
    j = [int(np.argmin(np.abs(gt.t_ns - t))) for t in traj.t_ns]
    T_est_0, T_gt_0 = se3_inverse(traj.poses[i0]), se3_inverse(gt.poses[j[i0]])
    errs = []
    for k in BLACK:
        d_est, d_gt = T_est_0 @ traj.poses[k], T_gt_0 @ gt.poses[j[k]]
        errs.append(
            (
                np.linalg.norm(d_est[:3, 3] - d_gt[:3, 3]),
                np.linalg.norm(so3_log(d_gt[:3, :3].T @ d_est[:3, :3])),
            )
        )
    dp, dR = np.max(errs, axis=0)
    assert dp < 0.05 and np.degrees(dR) < 0.5, errs
    # the keyframe after the blackout keeps its IMU factor to the one before (ImuConfig.max_interval_s):
    # the backend holds it where the IMU says, and the whole run stays at the accuracy of an unbroken one
    ev = evaluate(traj, gt, align="se3")
    assert ev.ate.stats["rmse"] < 0.01


def test_stereo_alone_loses_the_black_frames(sim_blackout: Path) -> None:
    pipeline, states, _gt = _run(sim_blackout, "stereo")
    assert all(states[k] == "lost" for k in BLACK)
    assert pipeline.stats.losses > 0 and pipeline.stats.frames_inertial == 0
