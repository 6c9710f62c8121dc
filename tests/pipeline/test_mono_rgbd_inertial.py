"""Mono-inertial and rgbd-inertial runs over simulated quadrotor flights (seeded): the IMU is initialised
from vision; mono's map is taken to metres (its scale against the simulator's ground truth, its frontend
and backend scaled alike); report.json says when, the scale and each refinement."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_service.eval import evaluate
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import run_sequence, sensor_setup, sensor_stream
from slam_service.pipeline.slam import PipelineError, SlamPipeline
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

CAMERA = {"width": 376, "height": 240}
IMU = {"gyro_bias_sigma": 0.01, "accel_bias_sigma": 0.1}  # biases a few times EuRoC's
MONO = {"layout": "euroc", "sensor": "mono", "duration_s": 10.0, "seed": 7, "camera": CAMERA, "imu": IMU}
RGBD = {"layout": "tum", "sensor": "rgbd", "duration_s": 6.0, "seed": 3, "camera": CAMERA, "imu": IMU}


@pytest.fixture(scope="module")
def sim_mono(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_mono_imu") / "seq"
    simulate_sequence(SimulationConfig.model_validate(MONO), out)
    return out


@pytest.fixture(scope="module")
def sim_rgbd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_rgbd_imu") / "seq"
    simulate_sequence(SimulationConfig.model_validate(RGBD), out)
    return out


@pytest.fixture(scope="module")
def mono_run(sim_mono: Path) -> SlamPipeline:
    with open_sequence(sim_mono) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "mono-inertial"), inertial=True)
        for _ in pipeline.run(sensor_stream(seq, seq.frame_list)):
            pass
    return pipeline


def test_mono_inertial_map_is_metric(mono_run: SlamPipeline, sim_mono: Path) -> None:
    report = mono_run.backend.inertial_report()
    assert report is not None and report["initialised"], report
    # the map's unit before the initialisation is the frontend's (its first baseline): far from metres
    assert abs(report["init_scale"] - 1.0) > 0.05
    with open_sequence(sim_mono) as seq:
        gt = seq.ground_truth_cam0()
    assert gt is not None
    traj = mono_run.trajectory()
    sim3 = evaluate(traj, gt, align="sim3")
    se3 = evaluate(traj, gt, align="se3")
    assert sim3.alignment.s == pytest.approx(1.0, abs=0.02)  # metric: the best Sim(3) fit barely scales it
    assert se3.ate.stats["rmse"] < 0.05


def test_frontend_and_backend_hold_the_same_scaled_keyframes(mono_run: SlamPipeline) -> None:
    """Every keyframe, also those that left the window before the rescale, at one pose in both."""
    kf_ids, T_backend = mono_run.backend.keyframe_poses()
    front = mono_run.tracker.map.keyframes
    for k, T in zip(kf_ids.tolist(), T_backend, strict=True):
        np.testing.assert_allclose(front[k].T_w_c, T, atol=1e-9)


def test_mono_inertial_report_says_when_scale_and_refinements(sim_mono: Path, tmp_path: Path) -> None:
    r = run_sequence(sim_mono, "mono-inertial", tmp_path / "out", observe="thread")
    ine = r["inertial"]
    assert r["sensor"] == "mono-inertial" and ine["initialised"]
    assert r["evaluation"]["alignment"] == "se3"  # metric: scored without a scale fit
    assert r["evaluation"]["sim3_scale"] == pytest.approx(1.0, abs=0.02)
    assert (
        2.0 <= ine["init_after_map_start_s"] <= 3.0 and ine["init_after_s"] >= ine["init_after_map_start_s"]
    )
    assert set(ine) >= {
        "init_t_ns",
        "init_scale",
        "init_scale_sigma",
        "gravity_w",
        "accel_bias",
        "refinements",
    }
    # 10 s of flight: the 5 s refinement came, its scale close to 1 (the map is metric already)
    assert [a["refinement"] for a in ine["refinements"]] == [5.0]
    assert ine["refinements"][0]["scale"] == pytest.approx(1.0, abs=0.02)


def test_rgbd_inertial_tracks_and_initialises(sim_rgbd: Path, tmp_path: Path) -> None:
    r = run_sequence(sim_rgbd, "rgbd-inertial", tmp_path / "out", observe="thread")
    ine = r["inertial"]
    assert ine["initialised"], ine["attempts"]
    assert "init_scale" not in ine  # depth gives the scale
    assert r["tracked_ratio"] == 1.0 and r["segments"] <= 1
    assert r["evaluation"]["alignment"] == "se3" and r["evaluation"]["ate"]["rmse"] < 0.03


def test_inertial_sensors_need_an_imu(sim_rgbd: Path, tmp_path: Path) -> None:
    import shutil

    seq = tmp_path / "seq"
    shutil.copytree(sim_rgbd, seq)
    (seq / "imu.csv").unlink()
    with pytest.raises(PipelineError, match="rgbd-inertial needs IMU samples"):
        run_sequence(seq, "rgbd-inertial", tmp_path / "run")
