"""Stereo-inertial runs over a simulated stereo + IMU sequence (EuRoC layout, seeded): the IMU is
initialised from vision, gravity and the simulator's biases are recovered, the window's velocities and
biases follow the truth, report.json says when and what; visual runs are unchanged by the IMU."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from slam_service.geometry.lie import se3_inverse
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import run_sequence, sensor_setup, sensor_stream
from slam_service.pipeline.slam import PipelineError, SlamPipeline
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

SIM = {
    "layout": "euroc",
    "sensor": "stereo",
    "duration_s": 8.0,
    "seed": 7,
    "camera": {"width": 376, "height": 240},
    # biases a few times EuRoC's, so that recovering them is not recovering zero
    "imu": {"gyro_bias_sigma": 0.01, "accel_bias_sigma": 0.1},
}


@pytest.fixture(scope="module")
def sim_vio(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_vio") / "seq"
    simulate_sequence(SimulationConfig.model_validate(SIM), out)
    return out


def _truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The ground truth file's rows: (t_ns (N,), columns (N, 16): p, q wxyz, v, b_g, b_a)."""
    rows = np.loadtxt(path / "mav0/state_groundtruth_estimate0/data.csv", delimiter=",", comments="#")
    return rows[:, 0].astype(np.int64), rows[:, 1:]


@pytest.fixture(scope="module")
def vio_run(sim_vio: Path) -> SlamPipeline:
    with open_sequence(sim_vio) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "stereo-inertial"), inertial=True)
        for _ in pipeline.run(sensor_stream(seq, seq.frame_list)):
            pass
    return pipeline


def _R_world_w(pipeline: SlamPipeline, sim_vio: Path) -> np.ndarray:
    """The rotation of the map's W (the first keyframe's rectified left camera) in the simulator's
    gravity-aligned world, from the ground truth."""
    with open_sequence(sim_vio) as seq:
        gt, T_b_c0 = seq.ground_truth, np.asarray(seq.T_b_c[0])
    assert gt is not None
    t_first = min(k.t_ns for k in pipeline.tracker.map.keyframes.values())
    i = int(np.argmin(np.abs(gt.t_ns - t_first)))
    T = gt.poses[i] @ T_b_c0 @ se3_inverse(pipeline.T_rect_c0)
    return T[:3, :3]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_initialisation_recovers_gravity_and_the_simulator_biases(
    vio_run: SlamPipeline, sim_vio: Path
) -> None:
    report = vio_run.backend.inertial_report()
    assert report is not None and report["initialised"], report
    R = _R_world_w(vio_run, sim_vio)
    g_true_w = R.T @ np.array([0.0, 0.0, -9.81])
    assert _angle_deg(np.array(report["gravity_w"]), g_true_w) < 0.3
    t, truth = _truth(sim_vio)
    i = int(np.searchsorted(t, report["init_t_ns"]))
    b_g, b_a = truth[i, 10:13], truth[i, 13:16]
    assert np.abs(np.array(report["init_gyro_bias"]) - b_g).max() < 2e-3
    assert np.abs(np.array(report["init_accel_bias"]) - b_a).max() < 0.1
    assert np.abs(b_g).max() > 5e-3  # the simulator's biases are not near zero


def test_window_velocities_and_biases_follow_the_truth(vio_run: SlamPipeline, sim_vio: Path) -> None:
    kf_ids, v_w, biases = vio_run.backend.velocities_biases()
    assert kf_ids.size >= 5
    R = _R_world_w(vio_run, sim_vio)
    t, truth = _truth(sim_vio)
    t_kf = np.array([vio_run.backend.global_map.keyframes[k].t_ns for k in kf_ids.tolist()])
    rows = truth[np.searchsorted(t, t_kf)]
    v_true_w = rows[:, 7:10] @ R  # R^T v for each row
    assert np.abs(v_w - v_true_w).max() < 0.05
    assert np.abs(biases[-1, 3:] - rows[-1, 10:13]).max() < 1.5e-3  # gyroscope
    accel_err = np.abs(biases[-1, :3] - rows[-1, 13:16]).max()
    # the window refines the initialisation's accelerometer bias (the gyroscope's is already good)
    report = vio_run.backend.inertial_report()
    assert report is not None
    i = int(np.searchsorted(t, report["init_t_ns"]))
    assert accel_err < np.abs(np.array(report["init_accel_bias"]) - truth[i, 13:16]).max()
    assert accel_err < 0.06


def test_report_says_when_and_what(sim_vio: Path, tmp_path: Path) -> None:
    r = run_sequence(sim_vio, "stereo-inertial", tmp_path / "out", observe="thread")
    ine = r["inertial"]
    assert r["sensor"] == "stereo-inertial" and ine["initialised"]
    assert ine["attempts"][-1]["ok"] and all(not a["ok"] for a in ine["attempts"][:-1])
    assert len(ine["gravity_w"]) == 3 and np.linalg.norm(ine["gravity_w"]) == pytest.approx(9.81)
    assert set(ine) >= {
        "init_t_ns",
        "init_kf",
        "init_accel_bias",
        "init_gyro_bias",
        "accel_bias",
        "gyro_bias",
    }
    assert r["evaluation"]["ate"]["rmse"] < 0.05


def test_stereo_inertial_needs_an_imu(tmp_path: Path) -> None:
    out = tmp_path / "seq"
    simulate_sequence(SimulationConfig.model_validate({**SIM, "duration_s": 0.5}), out)
    shutil.rmtree(out / "mav0/imu0")
    with pytest.raises(PipelineError, match="needs IMU samples"):
        run_sequence(out, "stereo-inertial", tmp_path / "run")
