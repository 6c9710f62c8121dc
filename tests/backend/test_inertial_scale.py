"""Mono's inertial-only initialisation with scale (backend/inertial_scale.py) against the simulator's
quadrotor: camera poses from its exact body poses with the positions divided by a known scale factor
(a mono map's arbitrary unit), in a W turned away from gravity, and its IMU with the biases it draws;
the factor's Jacobians against central differences."""

from __future__ import annotations

import bisect
import itertools

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, G, S, V

from slam_service.backend.factors.imu import imu_params_no_bias_walk, preintegrate
from slam_service.backend.inertial_scale import (
    initialise_inertial_scaled,
    linear_scale_gravity,
    scaled_imu_factor,
)
from slam_service.config import ImuConfig
from slam_service.geometry.lie import se3_inverse, so3_exp
from slam_service.sim.sensors import ImuNoise, simulate_imu
from slam_service.sim.sequence import SimulationConfig, plan_simulation

CONFIG = ImuConfig()
R_W_SIM = so3_exp([1.2, -0.3, 0.4])  # the map's W: a camera frame, not gravity-aligned
GYRO_BIAS = (0.004, -0.006, 0.003)  # rad/s
ACCEL_BIAS = (0.06, -0.05, 0.08)  # m/s^2
SCALE = 2.7  # metres per map unit: the map's positions are the true ones / SCALE


def _T_b_c() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp([0.1, -1.5, 0.2])
    T[:3, 3] = [0.05, -0.02, 0.01]  # a lever arm, metric: not scaled with the map
    return T


@pytest.fixture(scope="module")
def flight() -> tuple[np.ndarray, np.ndarray, np.ndarray, list, np.ndarray]:
    """(keyframe times (K,), T_w_c (K, 4, 4) in map units, v_w (K, 3) metric, IMU samples, true biases
    (N, 6)): 3 s of the simulated quadrotor (seed 5), keyframes every 0.2 s."""
    cfg = SimulationConfig.model_validate({"sensor": "stereo", "duration_s": 3.0, "seed": 5})
    traj = plan_simulation(cfg).trajectory
    noise = ImuNoise(gyro_bias0=GYRO_BIAS, accel_bias0=ACCEL_BIAS)
    samples, biases = simulate_imu(traj, noise, np.random.default_rng(5))
    t_kf = np.array([s.t_ns for s in samples[::40]], dtype=np.int64)
    gt = traj.at(t_kf)
    T_w_b = np.repeat(np.eye(4)[None], len(t_kf), axis=0)
    T_w_b[:, :3, :3] = R_W_SIM @ gt.R_w_b
    T_w_b[:, :3, 3] = gt.p_w @ R_W_SIM.T
    T_w_c = T_w_b @ _T_b_c()
    T_w_c[:, :3, 3] /= SCALE
    return t_kf, T_w_c, gt.v_w @ R_W_SIM.T, samples, biases


def _pims(t_kf: np.ndarray, samples: list) -> list:
    params = imu_params_no_bias_walk(CONFIG)
    ts = [s.t_ns for s in samples]
    out = []
    for a, b in itertools.pairwise(t_kf.tolist()):
        i, j = max(bisect.bisect_right(ts, a) - 1, 0), bisect.bisect_right(ts, b)
        out.append(preintegrate(samples[i:j], a, b, params, gtsam.imuBias.ConstantBias()))
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_initialisation_recovers_scale_gravity_velocities_and_biases(flight) -> None:  # type: ignore[no-untyped-def]
    t_kf, T_w_c, v_true, samples, biases = flight
    res = initialise_inertial_scaled(t_kf, T_w_c, se3_inverse(_T_b_c()), _pims(t_kf, samples), CONFIG)
    assert res.ok, res.reason
    assert res.scale == pytest.approx(SCALE, rel=2e-3)
    assert res.scale_sigma < CONFIG.init_max_scale_sigma
    g_true = R_W_SIM @ np.array([0.0, 0.0, -CONFIG.gravity])
    assert _angle_deg(res.g_w, g_true) < 0.1
    b_mean = biases.mean(axis=0)  # (b_g, b_a)
    assert np.abs(res.gyro_bias - b_mean[:3]).max() < 5e-4
    assert np.abs(res.accel_bias - b_mean[3:]).max() < 0.03
    assert np.abs(res.v_w - v_true).max() < 0.01


def test_linear_first_guess_is_near_but_not_the_estimate(flight) -> None:  # type: ignore[no-untyped-def]
    """The zero-bias linear alignment lands near the truth; the biases it leaves out keep it off."""
    t_kf, T_w_c, _v, samples, _b = flight
    t_s = (t_kf - t_kf[0]) * 1e-9
    s0, g0, _ = linear_scale_gravity(t_s, T_w_c, se3_inverse(_T_b_c()), _pims(t_kf, samples))
    assert s0 == pytest.approx(SCALE, rel=0.1)
    assert _angle_deg(g0, R_W_SIM @ np.array([0.0, 0.0, -1.0])) < 5.0


def test_a_constant_velocity_gives_no_scale() -> None:
    """Without acceleration the IMU cannot tell the scale: refused, not guessed."""
    t = np.arange(0, 2_000_000_001, 5_000_000, dtype=np.int64)
    rng = np.random.default_rng(2)
    f_b = np.array([0.0, 0.0, CONFIG.gravity])
    from slam_service.messages import ImuSample

    samples = [
        ImuSample(int(ti), 1e-4 * rng.standard_normal(3), f_b + 1e-3 * rng.standard_normal(3)) for ti in t
    ]
    t_kf = t[::40]
    T = np.repeat(np.eye(4)[None], len(t_kf), axis=0)
    T[:, 0, 3] = 0.3 * (t_kf - t_kf[0]) * 1e-9  # 0.3 map units / s, straight
    res = initialise_inertial_scaled(t_kf, T, np.eye(4), _pims(t_kf, samples), CONFIG)
    assert not res.ok
    assert "scale" in res.reason


def test_scaled_factor_jacobians_match_central_differences() -> None:
    rng = np.random.default_rng(3)
    pim = gtsam.PreintegratedImuMeasurements(imu_params_no_bias_walk(CONFIG), gtsam.imuBias.ConstantBias())
    for _ in range(20):
        pim.integrateMeasurement(
            rng.normal(size=3) + np.array([0.0, 0.0, 9.8]), 0.3 * rng.normal(size=3), 0.005
        )

    def pose() -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = so3_exp(rng.normal(size=3))
        T[:3, 3] = rng.normal(size=3)
        return T

    f = scaled_imu_factor(pim, pose(), pose(), pose(), 1, 2)
    values = gtsam.Values()
    values.insert(G(0), gtsam.Rot3(so3_exp(rng.normal(size=3))))
    values.insert(S(0), np.array([0.3]))
    values.insert(V(1), rng.normal(size=3))
    values.insert(V(2), rng.normal(size=3))
    values.insert(B(0), gtsam.imuBias.ConstantBias(0.1 * rng.normal(size=3), 0.01 * rng.normal(size=3)))
    A, _ = f.linearize(values).jacobian()
    h, cols = 1e-6, []
    for key in f.keys():
        chr_ = gtsam.Symbol(key).chr()
        d = {ord("b"): 6, ord("s"): 1}.get(chr_, 3)
        for a in range(d):
            dx = np.zeros(d)
            dx[a] = h
            errs = []
            for sgn in (1.0, -1.0):
                v = gtsam.Values(values)
                if chr_ == ord("g"):
                    v.update(key, values.atRot3(key).retract(sgn * dx))
                elif chr_ == ord("b"):
                    v.update(key, values.atConstantBias(key).retract(sgn * dx))
                else:
                    v.update(key, values.atVector(key) + sgn * dx)
                errs.append(f.whitenedError(v))
            cols.append((errs[0] - errs[1]) / (2 * h))
    Hn = np.array(cols).T
    assert np.abs(A - Hn).max() < 1e-5 * np.abs(A).max()
