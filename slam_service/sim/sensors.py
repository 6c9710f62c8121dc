"""Inertial, wheel-odometry and GPS sensor models with ground truth (notes 2; DESIGN "Conventions").

IMU (B = IMU frame, W gravity-aligned with g_w = (0, 0, -g)):
    gyro  = omega_b + b_g + n_g,              accel = R_w_b^T (a_w - g_w) + b_a + n_a,
with continuous-time densities as in EuRoC's sensor.yaml: the discrete white-noise standard deviation
is ``density * sqrt(rate)`` and the bias random walk steps by ``random_walk / sqrt(rate)`` per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam_service.messages import GpsSample, ImuSample, OdometrySample
from slam_service.sim.vehicle import VehicleTrajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class SensorError(ValueError):
    """Bad sensor parameters (non-positive rate, negative noise, outlier ratio outside [0, 1])."""


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise (EuRoC sensor.yaml units); defaults are EuRoC's ADIS16448 at 200 Hz."""

    gyro_noise_density: float = 1.6968e-04  # rad / s / sqrt(Hz)
    gyro_random_walk: float = 1.9393e-05  # rad / s^2 / sqrt(Hz)
    accel_noise_density: float = 2.0e-3  # m / s^2 / sqrt(Hz)
    accel_random_walk: float = 3.0e-3  # m / s^3 / sqrt(Hz)
    rate_hz: float = 200.0
    gyro_bias0: tuple[float, float, float] = (0.0, 0.0, 0.0)  # rad / s, bias at the first sample
    accel_bias0: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m / s^2

    def __post_init__(self) -> None:
        for name in ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise SensorError(f"ImuNoise.{name} must be finite and >= 0, got {v}")
        _check_rate(self.rate_hz, "ImuNoise.rate_hz")

    @staticmethod
    def zero(rate_hz: float = 200.0) -> ImuNoise:
        """A noise-free, bias-free IMU."""
        return ImuNoise(0.0, 0.0, 0.0, 0.0, rate_hz)


def _check_rate(rate_hz: float, name: str) -> None:
    if not (np.isfinite(rate_hz) and rate_hz > 0):
        raise SensorError(f"{name} must be a positive rate in Hz, got {rate_hz}")


def _check_sigma(sigma: float, name: str) -> None:
    if not (np.isfinite(sigma) and sigma >= 0):
        raise SensorError(f"{name} must be a finite standard deviation >= 0, got {sigma}")


def sample_times(traj: VehicleTrajectory, rate_hz: float) -> IntArray:
    """Sensor timestamps t0 + round(k 1e9 / rate) [ns] inside the trajectory's time span."""
    _check_rate(rate_hz, "rate_hz")
    if len(traj) < 2:
        raise SensorError("the trajectory needs at least two samples")
    span = int(traj.t_ns[-1] - traj.t_ns[0])
    n = int(np.floor(span * rate_hz * 1e-9 + 1e-9)) + 1
    t = traj.t_ns[0] + np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    return t[t <= traj.t_ns[-1]]


def simulate_imu(
    traj: VehicleTrajectory, noise: ImuNoise, rng: np.random.Generator, gravity: float = 9.81
) -> tuple[list[ImuSample], FloatArray]:
    """IMU samples at ``noise.rate_hz`` and the ground-truth biases (N, 6) = (b_g, b_a) of each sample.

    The trajectory is sampled exactly where the IMU times fall on its samples, else through
    ``traj.at`` (Hermite interpolation).
    """
    t = sample_times(traj, noise.rate_hz)
    s = traj.at(t)
    n = len(t)
    g_w = np.array([0.0, 0.0, -gravity])
    gyro_true = s.omega_b
    accel_true = np.einsum("nji,nj->ni", s.R_w_b, s.a_w - g_w)  # R_w_b^T (a_w - g_w)
    sq = np.sqrt(noise.rate_hz)
    # Bias random walk: b_0 given, b_{k+1} = b_k + rw / sqrt(rate) * N(0, I).
    steps = rng.standard_normal((n, 6))
    steps[0] = 0.0
    steps[:, :3] *= noise.gyro_random_walk / sq
    steps[:, 3:] *= noise.accel_random_walk / sq
    biases = np.concatenate([noise.gyro_bias0, noise.accel_bias0])[None, :] + np.cumsum(steps, axis=0)
    white = rng.standard_normal((n, 6))
    gyro = gyro_true + biases[:, :3] + white[:, :3] * (noise.gyro_noise_density * sq)
    accel = accel_true + biases[:, 3:] + white[:, 3:] * (noise.accel_noise_density * sq)
    samples = [ImuSample(t_ns=int(t[k]), gyro=gyro[k].copy(), accel=accel[k].copy()) for k in range(n)]
    return samples, biases


def simulate_odometry(
    traj: VehicleTrajectory, rate_hz: float, sigma_v: float, sigma_omega: float, rng: np.random.Generator
) -> list[OdometrySample]:
    """Wheel odometry: forward speed along body x, (R_w_b^T v_w)_x, and yaw rate omega_b,z, plus
    white Gaussian noise of standard deviations sigma_v [m/s] and sigma_omega [rad/s]."""
    _check_sigma(sigma_v, "sigma_v")
    _check_sigma(sigma_omega, "sigma_omega")
    t = sample_times(traj, rate_hz)
    s = traj.at(t)
    v_fwd = np.einsum("ni,ni->n", s.R_w_b[:, :, 0], s.v_w) + sigma_v * rng.standard_normal(len(t))
    om = s.omega_b[:, 2] + sigma_omega * rng.standard_normal(len(t))
    return [OdometrySample(t_ns=int(t[k]), v=float(v_fwd[k]), omega=float(om[k])) for k in range(len(t))]


def simulate_gps(
    traj: VehicleTrajectory,
    rate_hz: float,
    sigma: float,
    rng: np.random.Generator,
    outlier_ratio: float = 0.0,
    outlier_range: tuple[float, float] = (10.0, 50.0),
) -> list[GpsSample]:
    """GPS fixes p_w + N(0, sigma^2 I); a fraction ``outlier_ratio`` of them (chosen at random) is instead
    displaced in a random direction by a distance uniform in ``outlier_range`` times sigma (in metres
    when sigma is 0). Each sample reports the nominal sigma."""
    _check_sigma(sigma, "sigma")
    if not (0.0 <= outlier_ratio <= 1.0):
        raise SensorError(f"outlier_ratio must lie in [0, 1], got {outlier_ratio}")
    lo, hi = outlier_range
    if not (0 < lo <= hi):
        raise SensorError(f"outlier_range must be 0 < lo <= hi, got {outlier_range}")
    t = sample_times(traj, rate_hz)
    p = traj.at(t).p_w
    n = len(t)
    z = p + sigma * rng.standard_normal((n, 3))
    is_out = rng.random(n) < outlier_ratio
    direction = rng.standard_normal((n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    scale = sigma if sigma > 0 else 1.0
    dist = rng.uniform(lo, hi, n) * scale
    z = np.where(is_out[:, None], p + direction * dist[:, None], z)
    return [GpsSample(t_ns=int(t[k]), p_w=z[k].copy(), sigma=float(sigma)) for k in range(n)]
