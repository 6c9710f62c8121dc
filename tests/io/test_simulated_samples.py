"""The simulator's IMU, odometry and GPS samples read back through open_sequence exactly (the files print
each float's shortest round-trip repr), for the quadrotor and the ground robot in the TUM layout and the
ground robot in the EuRoC layout; and data/sample, the bundled sequence.

Oracle: the samples the simulator generated, captured from its sensor functions while it writes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from slam_service.io.sequence import open_sequence
from slam_service.messages import GpsSample, ImuSample, OdometrySample
from slam_service.sim import sequence as sim_sequence
from slam_service.sim.sequence import simulate_sequence
from slam_service.sim.settings import SimulationConfig

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"
TINY: dict[str, Any] = {
    "duration_s": 1.0,
    "camera": {"width": 32, "height": 24, "rate_hz": 5.0},
    "world": {"texel_size": 0.05, "n_landmarks": 50, "n_boxes": 2},
    "render": {"noise_sigma": 0.0, "png_compression": 1},
}
RUNS = {
    "tum-quadrotor": {"layout": "tum", "sensor": "rgbd", "vehicle": "quadrotor"},
    "tum-ground": {"layout": "tum", "sensor": "rgbd", "vehicle": "ground"},
    "euroc-ground": {"layout": "euroc", "sensor": "mono", "vehicle": "ground"},
}


def _simulate(out: Path, **kw: Any) -> tuple[SimulationConfig, dict[str, list[Any]]]:
    """Simulate into ``out``; returns the config and the samples the simulator's sensors produced."""
    cfg = SimulationConfig.model_validate({**TINY, **kw})
    made: dict[str, list[Any]] = {"imu": [], "odometry": [], "gps": []}
    imu, odo, gps = sim_sequence.simulate_imu, sim_sequence.simulate_odometry, sim_sequence.simulate_gps

    def capture_imu(*a: Any, **k: Any) -> Any:
        samples, biases = imu(*a, **k)
        made["imu"] = samples
        return samples, biases

    def capture_odometry(*a: Any, **k: Any) -> Any:
        made["odometry"] = odo(*a, **k)
        return made["odometry"]

    def capture_gps(*a: Any, **k: Any) -> Any:
        made["gps"] = gps(*a, **k)
        return made["gps"]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim_sequence, "simulate_imu", capture_imu)
        mp.setattr(sim_sequence, "simulate_odometry", capture_odometry)
        mp.setattr(sim_sequence, "simulate_gps", capture_gps)
        summary = simulate_sequence(cfg, out)
    assert (summary.n_imu, summary.n_odometry, summary.n_gps) == tuple(len(v) for v in made.values())
    return cfg, made


@pytest.fixture(scope="module", params=sorted(RUNS))
def simulated(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp(request.param)
    cfg, made = _simulate(out, **RUNS[request.param])
    return request.param, cfg, out, made


def test_the_simulators_samples_read_back_exactly(simulated) -> None:
    _, cfg, out, made = simulated
    imu: list[ImuSample] = made["imu"]
    odo: list[OdometrySample] = made["odometry"]
    gps: list[GpsSample] = made["gps"]
    assert imu and gps and (bool(odo) == (cfg.vehicle == "ground"))
    with open_sequence(out) as seq:
        assert seq.format == cfg.layout and seq.warnings == []
        read = seq.imu()
        assert [s.t_ns for s in read] == [s.t_ns for s in imu]
        np.testing.assert_array_equal(seq.imu_gyro, np.array([s.gyro for s in imu]))
        np.testing.assert_array_equal(seq.imu_accel, np.array([s.accel for s in imu]))
        assert seq.odometry() == odo  # dataclass equality of floats: exact
        got = seq.gps()
        assert [(g.t_ns, g.sigma) for g in got] == [(g.t_ns, g.sigma) for g in gps]
        np.testing.assert_array_equal(np.array([g.p_w for g in got]), np.array([g.p_w for g in gps]))
        # the noise the sequence says: imu0/sensor.yaml (EuRoC) or simulation.json (TUM); odometry's
        assert seq.imu_noise is not None
        noise = cfg.imu
        assert (seq.imu_noise.gyro_noise_density, seq.imu_noise.accel_random_walk, seq.imu_noise.rate_hz) == (
            noise.gyro_noise_density,
            noise.accel_random_walk,
            noise.rate_hz,
        )
        if odo:
            assert seq.odometry_noise is not None
            assert (seq.odometry_noise.sigma_v, seq.odometry_noise.sigma_omega) == (
                cfg.odometry.sigma_v,
                cfg.odometry.sigma_omega,
            )
        else:
            assert seq.odometry_noise is None
        assert seq.sensor_kind == {"tum": "rgbd", "euroc": "mono-inertial"}[cfg.layout]
        stream = list(seq.measurements())
        assert [m.t_ns for m in stream] == sorted(m.t_ns for m in stream)
        n = len(imu) + len(odo) + len(gps) + len(seq) + len(seq.ground_truth_poses())
        assert len(stream) == n


def test_data_sample_reads_its_imu_and_gps() -> None:
    with open_sequence(SAMPLE) as seq:
        assert seq.format == "tum" and seq.sensor_kind == "rgbd" and seq.warnings == []
        imu = np.loadtxt(SAMPLE / "imu.csv", delimiter=",", comments="#")
        t_imu = np.loadtxt(SAMPLE / "imu.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
        np.testing.assert_array_equal(seq.imu_t_ns, t_imu)
        np.testing.assert_array_equal(np.c_[seq.imu_gyro, seq.imu_accel], imu[:, 1:])
        gps = np.loadtxt(SAMPLE / "gps.csv", delimiter=",", comments="#")
        assert [g.t_ns for g in seq.gps()] == gps[:, 0].astype(np.int64).tolist()
        np.testing.assert_array_equal(seq.gps_p_w, gps[:, 1:4])
        np.testing.assert_array_equal(seq.gps_sigma, gps[:, 4])
        assert seq.odometry() == [] and seq.odometry_noise is None  # a quadrotor: no odometry.csv
        assert seq.imu_noise is not None and seq.imu_noise.rate_hz == 200.0
        assert (len(seq.imu()), len(seq.gps()), len(seq)) == (601, 16, 61)
