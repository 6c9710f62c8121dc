"""The inertial-only initialisation (backend/inertial_init.py) against the simulator's quadrotor: its
exact body poses at keyframe times, in a map frame W turned away from gravity as a camera's is, and its
IMU with the biases the simulator draws; the factors' Jacobians against central differences."""

from __future__ import annotations

import bisect
import itertools

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, G, V, X

from slam_service.backend.factors.imu import (
    GRAVITY_KEY,
    ImuFactor,
    ImuInterval,
    imu_params,
    imu_params_no_bias_walk,
    preintegrate,
)
from slam_service.backend.inertial_init import gravity_imu_factor, initialise_inertial
from slam_service.config import ImuConfig
from slam_service.geometry.lie import so3_exp
from slam_service.messages import ImuSample
from slam_service.sim.sensors import ImuNoise, simulate_imu
from slam_service.sim.sequence import SimulationConfig, plan_simulation

CONFIG = ImuConfig()
# The map's W: a camera frame pitched and rolled away from the gravity-aligned simulator world.
R_W_SIM = so3_exp([1.2, -0.3, 0.4])
GYRO_BIAS = (0.004, -0.006, 0.003)  # rad/s
ACCEL_BIAS = (0.06, -0.05, 0.08)  # m/s^2


@pytest.fixture(scope="module")
def flight() -> tuple[np.ndarray, np.ndarray, np.ndarray, list, np.ndarray]:
    """(keyframe times (K,), T_w_b (K, 4, 4) in W, v_w (K, 3), IMU samples, true biases (N, 6)): 3 s of
    the simulated quadrotor (seed 5), keyframes every 0.2 s."""
    cfg = SimulationConfig.model_validate({"sensor": "stereo", "duration_s": 3.0, "seed": 5})
    traj = plan_simulation(cfg).trajectory
    noise = ImuNoise(gyro_bias0=GYRO_BIAS, accel_bias0=ACCEL_BIAS)
    samples, biases = simulate_imu(traj, noise, np.random.default_rng(5))
    t_kf = np.array([s.t_ns for s in samples[::40]], dtype=np.int64)
    gt = traj.at(t_kf)
    T = np.repeat(np.eye(4)[None], len(t_kf), axis=0)
    T[:, :3, :3] = R_W_SIM @ gt.R_w_b
    T[:, :3, 3] = gt.p_w @ R_W_SIM.T
    return t_kf, T, gt.v_w @ R_W_SIM.T, samples, biases


def _pims(t_kf: np.ndarray, samples: list, params: gtsam.PreintegrationParams) -> list:
    ts = [s.t_ns for s in samples]
    out = []
    for a, b in itertools.pairwise(t_kf.tolist()):
        i, j = max(bisect.bisect_right(ts, a) - 1, 0), bisect.bisect_right(ts, b)
        out.append(preintegrate(samples[i:j], a, b, params, gtsam.imuBias.ConstantBias()))
    return out


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


def test_initialisation_recovers_gravity_velocities_and_biases(flight) -> None:  # type: ignore[no-untyped-def]
    t_kf, T, v_true, samples, biases = flight
    res = initialise_inertial(t_kf, T, _pims(t_kf, samples, imu_params_no_bias_walk(CONFIG)), CONFIG)
    assert res.ok, res.reason
    g_true = R_W_SIM @ np.array([0.0, 0.0, -CONFIG.gravity])
    # tolerances: a few times what this 3 s flight resolves (its marginal tilt sigma is reported)
    assert _angle_deg(res.g_w, g_true) < 0.1
    assert res.tilt_sigma_deg < CONFIG.init_max_tilt_sigma_deg
    b_mean = biases.mean(axis=0)  # (b_g, b_a); the random walk moves them by ~1e-4 in 3 s
    assert np.abs(res.gyro_bias - b_mean[:3]).max() < 5e-4
    assert np.abs(res.accel_bias - b_mean[3:]).max() < 0.03
    assert np.abs(res.v_w - v_true).max() < 0.005
    # the first guess alone is further off: the estimate is what recovers them
    assert np.abs(res.gyro_bias).max() > 3e-3


def test_initialisation_refuses_a_body_at_rest() -> None:
    """At rest, an accelerometer bias reads as a tilt of gravity: the tilt's sigma is the bias prior's
    over |g|, and the estimate is refused rather than taken."""
    t = np.arange(0, 2_000_000_001, 5_000_000, dtype=np.int64)
    f_b = R_W_SIM.T @ np.array([0.0, 0.0, CONFIG.gravity]) + np.array(ACCEL_BIAS)
    rng = np.random.default_rng(1)
    samples = [
        ImuSample(
            int(ti), np.array(GYRO_BIAS) + 2e-3 * rng.standard_normal(3), f_b + 2e-2 * rng.standard_normal(3)
        )
        for ti in t
    ]
    t_kf = t[::40]
    T = np.repeat(np.eye(4)[None], len(t_kf), axis=0)
    res = initialise_inertial(t_kf, T, _pims(t_kf, samples, imu_params_no_bias_walk(CONFIG)), CONFIG)
    assert not res.ok
    assert "tilt" in res.reason
    assert res.tilt_sigma_deg == pytest.approx(
        np.degrees(CONFIG.prior_accel_bias_sigma / CONFIG.gravity), rel=0.05
    )


def _numeric_jacobian(f: gtsam.NonlinearFactor, values: gtsam.Values) -> np.ndarray:
    """Central differences of the whitened error over every key of ``f``, in gtsam's tangent."""
    cols = []
    h = 1e-6
    for key in f.keys():
        sym = gtsam.Symbol(key).chr()
        d = {ord("x"): 6, ord("b"): 6}.get(sym, 3)
        for a in range(d):
            dx = np.zeros(d)
            dx[a] = h
            errs = []
            for sgn in (1.0, -1.0):
                v = gtsam.Values(values)
                if sym == ord("x"):
                    v.update(key, values.atPose3(key).retract(sgn * dx))
                elif sym == ord("g"):
                    v.update(key, values.atRot3(key).retract(sgn * dx))
                elif sym == ord("b"):
                    v.update(key, values.atConstantBias(key).retract(sgn * dx))
                else:
                    v.update(key, values.atVector(key) + sgn * dx)
                errs.append(f.whitenedError(v))
            cols.append((errs[0] - errs[1]) / (2 * h))
    return np.array(cols).T


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3))
    T[:3, 3] = rng.normal(size=3)
    return T


def _pim(params: gtsam.PreintegrationParams, rng: np.random.Generator):  # type: ignore[no-untyped-def]
    pim = (
        gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
        if isinstance(params, gtsam.PreintegrationCombinedParams)
        else gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    )
    for _ in range(20):
        pim.integrateMeasurement(
            rng.normal(size=3) + np.array([0.0, 0.0, 9.8]), 0.3 * rng.normal(size=3), 0.005
        )
    return pim


def test_gravity_factor_jacobians_match_central_differences() -> None:
    rng = np.random.default_rng(3)
    f = gravity_imu_factor(
        _pim(imu_params_no_bias_walk(CONFIG), rng), _random_pose(rng), _random_pose(rng), 1, 2
    )
    values = gtsam.Values()
    values.insert(G(0), gtsam.Rot3(so3_exp(rng.normal(size=3))))
    values.insert(V(1), rng.normal(size=3))
    values.insert(V(2), rng.normal(size=3))
    values.insert(B(0), gtsam.imuBias.ConstantBias(0.1 * rng.normal(size=3), 0.01 * rng.normal(size=3)))
    A, _ = f.linearize(values).jacobian()
    Hn = _numeric_jacobian(f, values)
    assert np.abs(A - Hn).max() < 1e-5 * np.abs(A).max()


def test_window_imu_factor_with_gravity_variable_jacobians_and_value() -> None:
    """ImuFactor(gravity_key): the Jacobians, and at R_w_g = I the error of the factor without it."""
    rng = np.random.default_rng(4)
    T_b_c = _random_pose(rng)
    m = ImuInterval(1, 2, _pim(imu_params(CONFIG), rng))
    f = ImuFactor(T_b_c, gravity_key=GRAVITY_KEY).factor(m)
    values = gtsam.Values()
    for k in (1, 2):
        values.insert(X(k), gtsam.Pose3(_random_pose(rng)))
        values.insert(V(k), rng.normal(size=3))
        values.insert(B(k), gtsam.imuBias.ConstantBias(0.1 * rng.normal(size=3), 0.01 * rng.normal(size=3)))
    values.insert(GRAVITY_KEY, gtsam.Rot3(so3_exp(rng.normal(size=3))))
    A, _ = f.linearize(values).jacobian()
    Hn = _numeric_jacobian(f, values)
    assert np.abs(A - Hn).max() < 1e-5 * np.abs(A).max()
    values.update(GRAVITY_KEY, gtsam.Rot3())
    plain = ImuFactor(T_b_c).factor(m)
    assert f.error(values) == pytest.approx(plain.error(values), rel=1e-9)
