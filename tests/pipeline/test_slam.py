"""The pipeline (pipeline/slam.py): each sensor wired to its observer, tracker and rig; observer errors
as PipelineError; timed samples routed to their keyframes; and whole monocular runs against independent oracles: the simulator's exact poses and
ray-cast depths, evo's Sim(3) alignment, and the ground truth of short slices of the shared KITTI and
7-Scenes sequences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from evo.core import geometry as evo_geometry

from slam_service.frontend.mono import MonoTracker
from slam_service.frontend.observe_mono import MonoObserver
from slam_service.frontend.observe_rgbd import RgbdObserver
from slam_service.frontend.observe_stereo import StereoObserver
from slam_service.frontend.tracker import FrameObservation, Tracker
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.geometry.lie import se3_inverse
from slam_service.io.sequence import open_sequence
from slam_service.messages import BackendUpdate, Frame, ImageRef, KeyframeMsg, OdometrySample, Trajectory
from slam_service.pipeline.run import sensor_setup
from slam_service.pipeline.slam import PipelineError, SensorSetup, SlamPipeline
from slam_service.sim.render import cast_rays
from slam_service.sim.sequence import SimulationConfig, plan_simulation, simulate_sequence

CAM = CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0, distortion=RadTan(-0.1, 0.01))
T_B_C1 = np.array([[1.0, 0, 0, 0.1], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])

SIM = {
    "layout": "euroc",
    "sensor": "mono",
    "duration_s": 3.0,
    "seed": 2,
    "camera": {"width": 376, "height": 240},
}


@pytest.fixture(scope="module")
def sim_mono(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """61 frames (20 Hz) of the quadrotor turning in the simulated room, 376 x 240 with EuRoC's radtan
    distortion (seed 2: R_H of its first views is 0.46-0.50, where ORB-SLAM's 0.45 rule took a wrong
    homography)."""
    out = tmp_path_factory.mktemp("sim_mono") / "seq"
    simulate_sequence(SimulationConfig.model_validate(SIM), out)
    return out


def _run(path: Path, frames: slice | None = None, blank: range = range(0)) -> SlamPipeline:
    """The pipeline over the sequence (frames in ``blank`` replaced by a uniform grey image)."""
    with open_sequence(path) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "mono"))
        for frame in seq.frame_list[frames or slice(None)]:
            obs = pipeline.observe(frame)
            if frame.seq in blank:
                assert obs.image is not None
                grey = np.full_like(obs.image, 128)
                feats = pipeline.observer.detector.detect(grey)
                obs = FrameObservation(obs.seq, obs.t_ns, feats, np.zeros(0), np.zeros(0), image=grey)
            pipeline.track(obs)
    return pipeline


def _truth(path: Path) -> Trajectory:
    with open_sequence(path) as seq:
        gt = seq.ground_truth_cam0()
    assert gt is not None
    return gt


def _sim3(est: Trajectory, gt: Trajectory) -> tuple[float, float, np.ndarray, np.ndarray]:
    """evo's Umeyama Sim(3) of the estimated positions onto the truth at the same timestamps: (ATE RMSE,
    scale, R, t) with p_gt ~ s R p_est + t."""
    index = {int(t): i for i, t in enumerate(gt.t_ns.tolist())}
    rows = [index[int(t)] for t in est.t_ns.tolist()]
    p_est, p_gt = est.poses[:, :3, 3], gt.poses[rows, :3, 3]
    R, t, s = evo_geometry.umeyama_alignment(p_est.T, p_gt.T, True)
    err = p_gt - (s * p_est @ R.T + t)
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), float(s), R, t


# --- wiring ----------------------------------------------------------------------------------------------


def test_each_sensor_gets_its_observer_tracker_rig_and_camera() -> None:
    mono = SlamPipeline(SensorSetup("mono", (CAM,), (np.eye(4),)))
    rgbd = SlamPipeline(SensorSetup("rgbd", (CAM,), (np.eye(4),)))
    stereo = SlamPipeline(SensorSetup("stereo", (CAM, CAM), (np.eye(4), T_B_C1)))
    for p, observer, tracker, kind in (
        (mono, MonoObserver, MonoTracker, "mono"),
        (rgbd, RgbdObserver, Tracker, "stereo"),
        (stereo, StereoObserver, Tracker, "stereo"),
    ):
        assert type(p.observer) is observer and type(p.tracker) is tracker
        assert p.rig is p.observer.rig and p.rig.kind == kind and p.backend.rig is p.rig
        assert p.camera is p.observer.camera and p.tracker.camera is p.camera
        assert p.T_rect_c0 is p.observer.T_c_c0
        assert p.observer.stage_ms is p.stats.stage_ms
    assert mono.camera is CAM and rgbd.camera.distortion is None
    assert isinstance(stereo.observer, StereoObserver)
    np.testing.assert_array_equal(stereo.T_rect_c0, stereo.observer.stereo.T_rect_c0)


def test_what_an_observer_refuses_is_a_pipeline_error_with_its_message() -> None:
    with pytest.raises(PipelineError, match=r"^stereo needs two cameras \(cam0 and cam1\)$"):
        SlamPipeline(SensorSetup("stereo", (CAM,), (np.eye(4),)))
    p = SlamPipeline(SensorSetup("mono", (CAM,), (np.eye(4),)))
    bad = Frame(3, 3, ImageRef("cam0/3.png", lambda: b"not a png"))
    with pytest.raises(PipelineError, match=r"^cam0/3\.png: not a decodable image \(9 bytes\)$"):
        p.observe(bad)
    with pytest.raises(PipelineError, match="not a decodable image"):
        p.process(bad)
    assert p.stats.frames_in == 0


# --- the simulator: exact truth ----------------------------------------------------------------------------


def test_simulated_sequence_every_frame_tracked_accurately(sim_mono: Path) -> None:
    p = _run(sim_mono)
    traj = p.trajectory()
    with open_sequence(sim_mono) as seq:
        frame_t = seq.frame_t_ns
    # every frame, also those before the initialisation (localised once the map exists)
    assert p.stats.frames_tracked == p.stats.frames_in == len(frame_t) == 61
    np.testing.assert_array_equal(traj.t_ns, frame_t)
    assert p.tracker.losses == 0 and p.tracker.segments == 1
    assert set(p.stats.backend_status) == {"ok"}
    ate, _s, _R, _t = _sim3(traj, _truth(sim_mono))
    # 1 px of noise at 376 px is about 2 mm at 2 m: the bound is several times what that gives
    assert ate < 0.015


def test_simulated_landmarks_lie_on_the_world(sim_mono: Path) -> None:
    """Each keyframe's landmarks, brought to metric scale by the trajectory's Sim(3), lie at the distance
    the simulator's ray cast finds along the same pixel's true ray: triangulation (and the map the
    backend refined) is right, not only the poses."""
    p = _run(sim_mono)
    gt = _truth(sim_mono)
    _ate, s, _R, _t = _sim3(p.trajectory(), gt)
    plan = plan_simulation(SimulationConfig.model_validate(SIM))
    cam = plan.camera
    index = {int(t): i for i, t in enumerate(gt.t_ns.tolist())}
    ratios = []
    for kf in p.tracker.map.keyframes.values():
        alive = p.tracker.map.alive[kf.landmark_ids]
        ids, uv = kf.landmark_ids[alive], kf.uv[alive]
        if len(ids) == 0:
            continue
        T_c_w = se3_inverse(kf.T_w_c)
        est = np.linalg.norm(p.tracker.map.p_w[ids] @ T_c_w[:3, :3].T + T_c_w[:3, 3], axis=1) * s
        T_true = gt.poses[index[kf.t_ns]]
        rays, ok = cam.unproject(uv)
        dist, _plane = cast_rays(plan.world, T_true[:3, 3], rays[ok] @ T_true[:3, :3].T)
        ratios.append(est[ok] / dist)
    r = np.concatenate(ratios)
    assert len(r) > 500
    assert abs(np.median(r) - 1.0) < 0.01
    assert np.mean(np.abs(r - 1.0) < 0.05) > 0.9


def test_loss_reinitialises_in_the_same_world_at_the_same_scale(sim_mono: Path) -> None:
    """Four grey frames lose every track; the tracker re-initialises at the motion model's prediction
    with the baseline of its speed, so one Sim(3) still fits both parts of the trajectory."""
    p = _run(sim_mono, blank=range(25, 29))
    assert p.tracker.losses == 1 and p.tracker.segments == 1
    traj = p.trajectory()
    seqs = {int(t) for t in traj.t_ns.tolist()}
    with open_sequence(sim_mono) as seq:
        t_of = {f.seq: f.t_ns for f in seq.frame_list}
    assert not any(t_of[i] in seqs for i in range(25, 29))
    assert all(t_of[i] in seqs for i in range(40, 61))  # tracked again after the re-initialisation
    ate, _s, _R, _t = _sim3(traj, _truth(sim_mono))
    # one alignment for both parts: a scale jump at the re-initialisation would exceed the bound
    assert ate < 0.1


def test_run_is_deterministic(sim_mono: Path) -> None:
    a = _run(sim_mono, slice(0, 25)).trajectory()
    b = _run(sim_mono, slice(0, 25)).trajectory()
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_array_equal(a.poses, b.poses)


# --- real sequences --------------------------------------------------------------------------------------


def test_kitti_slice_is_tracked(shared_data: Path) -> None:
    """The first 16 frames (18 m) of the KITTI fragment: forward motion at 1.2 m a frame."""
    path = shared_data / "kitti_frag_1"
    p = _run(path, slice(0, 16))
    assert p.stats.frames_tracked == 16
    ate, _s, _R, _t = _sim3(p.trajectory(), _truth(path))
    # the whole fragment's target is 0.6 m over 60 m; a slice of 18 m must do far better
    assert ate < 0.1


def test_7scenes_slice_is_tracked_from_its_first_frame(shared_data: Path) -> None:
    """The first 60 frames of 7-Scenes redkitchen: the initialisation waits ~40 frames for parallax, the
    frames before it are localised against the initial map once it exists."""
    path = shared_data / "tum_7scenes_a"
    p = _run(path, slice(0, 60))
    assert p.stats.frames_tracked == 60
    assert len(p.tracker.map.keyframes) >= 2
    first_kf = min(k.frame_seq for k in p.tracker.map.keyframes.values())
    assert first_kf == 0
    ate, _s, _R, _t = _sim3(p.trajectory(), _truth(path))
    # the ground truth of the whole sequence is good to ~0.03 m (shared/data/README.md), less over a slice
    assert ate < 0.015


# --- timed samples: routed to the keyframe of their interval ---------------------------------------------


def _odometry(t_ns: int) -> OdometrySample:
    return OdometrySample(t_ns, v=1e-9 * t_ns, omega=0.0)


def test_each_keyframe_carries_the_samples_of_its_interval_and_nothing_else_changes(sim_mono: Path) -> None:
    """Odometry at 100 Hz between the 20 Hz frames (and one at each frame's time): every keyframe the
    backend gets holds exactly the samples after the previous keyframe up to its own time (the oracle:
    the timestamps the backend saw), also the two keyframes a mono initialisation makes at once; the
    trajectory is the same, bit for bit, as without samples."""
    with open_sequence(sim_mono) as seq:
        frames = seq.frame_list[:40]
        setup = sensor_setup(seq, "mono")
        plain = SlamPipeline(setup)
        list(plain.run(frames))
        samples = [_odometry(t) for t in range(frames[0].t_ns - 20_000_000, frames[-1].t_ns + 1, 10_000_000)]
        stream = sorted([*samples, *frames], key=lambda x: (x.t_ns, isinstance(x, Frame)))
        p = SlamPipeline(setup)
        seen: list[KeyframeMsg] = []
        add = p.backend.add_keyframe

        def spy(msg: KeyframeMsg) -> BackendUpdate:
            seen.append(msg)
            return add(msg)

        p.backend.add_keyframe = spy  # type: ignore[method-assign]
        results = list(p.run(stream))
    assert len(results) == len(frames) and p.stats.samples_in == len(samples)
    assert len(seen) >= 3 and sum(len(m.samples) for m in seen) > 20
    previous = -1
    for msg in seen:
        want = [s.t_ns for s in samples if previous < s.t_ns <= msg.t_ns]
        assert [s.t_ns for s in msg.samples] == want and all(
            isinstance(s, OdometrySample) for s in msg.samples
        )
        previous = msg.t_ns
    a, b = plain.trajectory(), p.trajectory()
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_array_equal(a.poses, b.poses)


def test_samples_and_frames_out_of_time_order_are_refused(sim_mono: Path) -> None:
    with open_sequence(sim_mono) as seq:
        frames = seq.frame_list[:30]
        p = SlamPipeline(sensor_setup(seq, "mono"))
        p.route(_odometry(frames[0].t_ns + 5))
        with pytest.raises(PipelineError, match=r"OdometrySample at t_ns \d+ is before the previous sample"):
            p.add_sample(_odometry(frames[0].t_ns))
        with pytest.raises(PipelineError, match=r"FrameObservation at t_ns \d+ comes after one at t_ns \d+"):
            p.route(p.observe(frames[0]))
        for f in frames[1:]:
            p.route(p.observe(f))
        last_kf = max(k.t_ns for k in p.tracker.map.keyframes.values())
        with pytest.raises(
            PipelineError, match=rf"OdometrySample at t_ns {last_kf} is not after the last keyframe"
        ):
            p.add_sample(_odometry(last_kf))
