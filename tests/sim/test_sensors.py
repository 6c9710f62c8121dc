"""Sensors: the noise-free IMU integrates back to the trajectory; noise and bias statistics match the
continuous-time densities; odometry and GPS against the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from slam_service.geometry.lie import so3_exp, so3_log
from slam_service.geometry.quaternion import quat_from_matrix, quat_multiply, quat_normalize, quat_to_matrix
from slam_service.sim.sensors import (
    ImuNoise,
    SensorError,
    sample_times,
    simulate_gps,
    simulate_imu,
    simulate_odometry,
)
from slam_service.sim.vehicle import VehicleTrajectory, fly_ground_robot, fly_quadrotor

G_W = np.array([0.0, 0.0, -9.81])


@pytest.fixture(scope="module")
def quad() -> VehicleTrajectory:
    return fly_quadrotor(
        np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.5], [3.0, 3.0, 2.0], [0.0, 3.0, 1.0]]), seed=1
    )


@pytest.fixture(scope="module")
def ground() -> VehicleTrajectory:
    return fly_ground_robot(np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [1.0, 4.0]]), seed=1)


def _deriv(x: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """Strapdown kinematics of (q_w_b, v_w, p_w): q' = q (x) [0, w] / 2, v' = R f + g, p' = v."""
    q, v = x[:4], x[4:7]
    qd = 0.5 * quat_multiply(q, np.concatenate([[0.0], gyro]))
    return np.concatenate([qd, quat_to_matrix(q) @ accel + G_W, v])


def _strapdown_rk4(t_s: np.ndarray, gyro: np.ndarray, accel: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """RK4 over pairs of IMU intervals, the middle sample as the midpoint; states at even samples."""
    x = x0.copy()
    out = [x.copy()]
    for i in range(0, len(t_s) - 2, 2):
        H = t_s[i + 2] - t_s[i]
        k1 = _deriv(x, gyro[i], accel[i])
        k2 = _deriv(x + 0.5 * H * k1, gyro[i + 1], accel[i + 1])
        k3 = _deriv(x + 0.5 * H * k2, gyro[i + 1], accel[i + 1])
        k4 = _deriv(x + H * k3, gyro[i + 2], accel[i + 2])
        x = x + H / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        x[:4] = quat_normalize(x[:4])
        out.append(x.copy())
    return np.stack(out)


def _imu_arrays(samples) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([s.t_ns for s in samples], dtype=np.int64)
    return t, np.stack([s.gyro for s in samples]), np.stack([s.accel for s in samples])


@pytest.mark.parametrize("imu_rate", [200.0, 400.0])
def test_noise_free_imu_integrates_back_to_the_trajectory(quad: VehicleTrajectory, imu_rate: float) -> None:
    samples, biases = simulate_imu(quad, ImuNoise.zero(imu_rate), np.random.default_rng(0))
    np.testing.assert_array_equal(biases, 0.0)
    t, gyro, accel = _imu_arrays(samples)
    x0 = np.concatenate([quat_from_matrix(quad.R_w_b[0]), quad.v_w[0], quad.p_w[0]])
    X = _strapdown_rk4(t * 1e-9, gyro, accel, x0)
    truth = quad.at(t[::2][: len(X)])
    p_err = np.linalg.norm(X[:, 7:] - truth.p_w, axis=1).max()
    v_err = np.linalg.norm(X[:, 4:7] - truth.v_w, axis=1).max()
    R_err = np.linalg.norm(so3_log(np.swapaxes(truth.R_w_b, 1, 2) @ quat_to_matrix(X[:, :4])), axis=1).max()
    assert t[-1] - t[0] > 7e9  # several seconds of 3-D flight
    # At the trajectory's own rate the samples are exact; at 400 Hz they come from `at` (Hermite).
    tol = {200.0: (2e-5, 1e-5, 1e-6), 400.0: (1e-4, 5e-5, 5e-6)}[imu_rate]
    assert p_err < tol[0] and v_err < tol[1] and R_err < tol[2], (p_err, v_err, R_err)


def test_gyro_integrated_on_so3_matches_the_attitude(ground: VehicleTrajectory) -> None:
    """Rotation about a fixed axis: the product of exp(Simpson-integrated rate) is exact up to quadrature."""
    samples, _ = simulate_imu(ground, ImuNoise.zero(), np.random.default_rng(0))
    t, gyro, _ = _imu_arrays(samples)
    R = ground.R_w_b[0].copy()
    err = 0.0
    for i in range(0, len(t) - 2, 2):
        h = (t[i + 2] - t[i]) * 1e-9 / 2
        R = R @ so3_exp(h / 3.0 * (gyro[i] + 4 * gyro[i + 1] + gyro[i + 2]))
        err = max(err, float(np.linalg.norm(so3_log(R.T @ ground.R_w_b[i + 2]))))
    assert err < 1e-7


def test_accelerometer_measures_specific_force(quad: VehicleTrajectory) -> None:
    samples, _ = simulate_imu(quad, ImuNoise.zero(), np.random.default_rng(0))
    # Hovering at the start: a_w = 0, level, so the accelerometer reads +g along body z.
    np.testing.assert_allclose(samples[0].accel, [0.0, 0.0, 9.81], atol=1e-12)
    np.testing.assert_allclose(samples[0].gyro, 0.0, atol=1e-15)
    k = len(samples) // 2
    expected = quad.R_w_b[k].T @ (quad.a_w[k] - G_W)
    np.testing.assert_allclose(samples[k].accel, expected, rtol=1e-14, atol=1e-14)
    assert samples[k].t_ns == quad.t_ns[k]


def _static(duration_s: float, rate_hz: float) -> VehicleTrajectory:
    n = round(duration_s * rate_hz) + 1
    z = np.zeros((n, 3))
    t = np.round(np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    return VehicleTrajectory(t, z, z, z, np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), z, z)


def test_imu_noise_and_bias_random_walk_statistics() -> None:
    noise = ImuNoise(gyro_bias0=(0.01, -0.02, 0.03), accel_bias0=(0.1, 0.0, -0.1))
    traj = _static(100.0, noise.rate_hz)
    samples, biases = simulate_imu(traj, noise, np.random.default_rng(7))
    _, gyro, accel = _imu_arrays(samples)
    np.testing.assert_allclose(biases[0], [0.01, -0.02, 0.03, 0.1, 0.0, -0.1])
    white_g = gyro - biases[:, :3]
    white_a = accel - np.array([0.0, 0.0, 9.81]) - biases[:, 3:]
    sq = np.sqrt(noise.rate_hz)
    np.testing.assert_allclose(white_g.std(axis=0), noise.gyro_noise_density * sq, rtol=0.03)
    np.testing.assert_allclose(white_a.std(axis=0), noise.accel_noise_density * sq, rtol=0.03)
    steps = np.diff(biases, axis=0)
    np.testing.assert_allclose(steps[:, :3].std(axis=0), noise.gyro_random_walk / sq, rtol=0.03)
    np.testing.assert_allclose(steps[:, 3:].std(axis=0), noise.accel_random_walk / sq, rtol=0.03)
    scale = np.repeat([noise.gyro_random_walk, noise.accel_random_walk], 3) / sq
    assert np.all(np.abs(steps.mean(axis=0)) / scale * np.sqrt(len(steps)) < 4.0)  # zero-mean steps


def test_imu_defaults_are_the_euroc_sensor_yaml(shared_data: Path) -> None:
    y = yaml.safe_load((shared_data / "euroc_v102" / "imu0" / "sensor.yaml").read_text())
    n = ImuNoise()
    assert n.gyro_noise_density == y["gyroscope_noise_density"]
    assert n.gyro_random_walk == y["gyroscope_random_walk"]
    assert n.accel_noise_density == y["accelerometer_noise_density"]
    assert n.accel_random_walk == y["accelerometer_random_walk"]
    assert n.rate_hz == y["rate_hz"]


def test_odometry_against_ground_truth(ground: VehicleTrajectory) -> None:
    clean = simulate_odometry(ground, 100.0, 0.0, 0.0, np.random.default_rng(0))
    t = np.array([o.t_ns for o in clean])
    np.testing.assert_array_equal(t, ground.t_ns[::2])
    v = np.array([o.v for o in clean])
    om = np.array([o.omega for o in clean])
    # |forward speed| is the speed (no side slip); it is positive while driving (the PI speed loop may
    # undershoot to a slight reverse when braking at the end).
    np.testing.assert_allclose(np.abs(v), np.linalg.norm(ground.v_w[::2], axis=1), atol=1e-12)
    assert np.all(v[1 : len(v) // 2] > 0)
    np.testing.assert_allclose(om, ground.omega_b[::2, 2], atol=0)
    noisy = simulate_odometry(ground, 100.0, 0.05, 0.01, np.random.default_rng(1))
    dv = np.array([o.v for o in noisy]) - v
    dom = np.array([o.omega for o in noisy]) - om
    assert dv.std() == pytest.approx(0.05, rel=0.06) and dom.std() == pytest.approx(0.01, rel=0.06)


def test_gps_noise_and_outliers(ground: VehicleTrajectory) -> None:
    fixes = simulate_gps(ground, 10.0, 0.5, np.random.default_rng(2), outlier_ratio=0.1)
    t = np.array([f.t_ns for f in fixes])
    np.testing.assert_array_equal(np.diff(t), 100_000_000)
    err = np.linalg.norm(np.stack([f.p_w for f in fixes]) - ground.at(t).p_w, axis=1)
    out = err > 4.0  # 10 sigma = 5 m minimum displacement; inliers are 3-D Gaussian with sigma 0.5
    n = len(fixes)
    assert abs(out.sum() - 0.1 * n) < 3 * np.sqrt(0.1 * 0.9 * n)
    assert np.all((err[out] >= 5.0) & (err[out] <= 25.0))
    # Inlier errors: |e|^2 / sigma^2 is chi-square with 3 dof (mean 3).
    assert np.mean(err[~out] ** 2) / 0.25 == pytest.approx(3.0, rel=0.15)
    assert all(f.sigma == 0.5 for f in fixes)


def test_sample_times_and_bad_parameters(ground: VehicleTrajectory) -> None:
    np.testing.assert_array_equal(sample_times(ground, 200.0), ground.t_ns)
    assert sample_times(ground, 3.0)[-1] <= ground.t_ns[-1]
    with pytest.raises(SensorError, match="rate"):
        sample_times(ground, 0.0)
    with pytest.raises(SensorError, match="outlier_ratio"):
        simulate_gps(ground, 1.0, 0.5, np.random.default_rng(0), outlier_ratio=1.5)
    with pytest.raises(SensorError, match="gyro_noise_density"):
        ImuNoise(gyro_noise_density=-1.0)
    with pytest.raises(SensorError, match="sigma_v"):
        simulate_odometry(ground, 10.0, -0.1, 0.0, np.random.default_rng(0))
