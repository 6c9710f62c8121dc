"""The window's covariance on a short simulated stereo-inertial run (the benchmark's code, benchmarks/nees.py):
positive definite, a finite NEES against the simulator's ground truth, and the summary report.json gets."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.nees import latest_nees, run_pipeline
from slam_service.backend.covariance import covariance_summary, position_sigma
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

SIM = {
    "layout": "euroc",
    "sensor": "stereo",
    "duration_s": 6.0,
    "seed": 11,
    "camera": {"width": 376, "height": 240},
}


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_nees") / "seq"
    simulate_sequence(SimulationConfig.model_validate(SIM), out)
    return out


@pytest.mark.slow
def test_latest_keyframe_nees_is_finite_and_the_covariance_positive_definite(sim: Path) -> None:
    run = run_pipeline(sim, lag=40)
    r = latest_nees(run)
    assert r["reference_is_first"]  # the long window kept the world frame as the gauge
    assert np.isfinite(r["nees"]) and r["nees"] > 0.0
    assert r["imu_init_t_s"] is not None  # the IMU took part
    # the backend was told the simulator's own IMU noise (imu0/sensor.yaml)
    told = r["imu_noise_backend"]
    assert {k: r["imu_noise_file"][k] for k in told} == pytest.approx(told)
    covs = run.pipeline.keyframe_covariances()
    C = np.array(list(covs.values()))
    assert C.shape[1:] == (6, 6) and np.linalg.eigvalsh(C).min() > 0.0
    # the uncertainty grows away from the gauge: the first keyframe is pinned, the latest is not
    first, last = next(iter(covs.values())), next(reversed(covs.values()))
    assert position_sigma(first) < 1e-3 < position_sigma(last) < 0.5
    s = covariance_summary(
        covs, run.pipeline.covariance_reference_t_ns(), run.pipeline.backend.image_variance_factor()
    )
    assert s["keyframes"] == len(covs) and s["reference_t_ns"] == next(iter(covs))
    latest = s["latest"]
    assert isinstance(latest, dict)
    np.testing.assert_allclose(latest["sigma"], np.sqrt(np.diag(last)))
