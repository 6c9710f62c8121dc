"""The tracker's IMU prior (pipeline/imu_prediction.py) against the simulator's exact IMU and ground truth:
frame-to-frame predictions over 1 s from a true state land on the true pose, in a map frame that is not
gravity-aligned, with the bias corrected; a wrong bias or a missing gravity rotation is visibly worse; what
it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.config import ImuConfig
from slam_service.geometry.lie import so3_exp, so3_log
from slam_service.messages import ImuSample
from slam_service.pipeline.imu_prediction import ImuPredictor, NavState
from slam_service.sim.sensors import ImuNoise, simulate_imu
from slam_service.sim.sequence import body_to_camera
from slam_service.sim.vehicle import VehicleTrajectory, fly_quadrotor

T_B_C = body_to_camera("quadrotor", 15.0)  # 0.1 m ahead of the IMU, pitched down: a real lever arm
FRAME_NS = 50_000_000  # 20 Hz
GYRO_BIAS = np.array([0.02, -0.015, 0.01])  # rad/s: 1.1 deg/s, a degree over the second if ignored
ACCEL_BIAS = np.array([0.1, -0.08, 0.05])  # m/s^2: 5 cm over the second if ignored
# the map's W is the first camera in the simulator, not gravity-aligned: W = world rotated by R_world_w
R_WORLD_W = so3_exp(np.array([0.3, -0.2, 1.1]))


@pytest.fixture(scope="module")
def flight() -> tuple[VehicleTrajectory, list[ImuSample]]:
    quad = fly_quadrotor(
        np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.5], [3.0, 3.0, 2.0], [0.0, 3.0, 1.0]]), seed=1
    )
    noise = ImuNoise(0.0, 0.0, 0.0, 0.0, 200.0, tuple(GYRO_BIAS), tuple(ACCEL_BIAS))  # exact readings
    samples, _ = simulate_imu(quad, noise, np.random.default_rng(0))
    return quad, samples


def _truth_w(quad: VehicleTrajectory, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """(T_w_c, v_w) of the camera and body at ``t_ns`` in the map frame W."""
    s = quad.at([t_ns])
    T_world_c = s.T_w_b()[0] @ T_B_C
    T_w_world = np.eye(4)
    T_w_world[:3, :3] = R_WORLD_W.T
    return T_w_world @ T_world_c, R_WORLD_W.T @ s.v_w[0]


def _predictor(
    quad: VehicleTrajectory, samples: list[ImuSample], t0: int, bias: np.ndarray, R_w_g: np.ndarray
) -> ImuPredictor:
    p = ImuPredictor(ImuConfig(), T_B_C, max_bridge_s=1.5)
    for s in samples:
        if s.t_ns <= t0 + 2_000_000_000:
            p.add(s)
    T0, v0 = _truth_w(quad, t0)
    p.reset(t0, T0, v0, bias, R_w_g)
    return p


def _chain(p: ImuPredictor, t0: int, frames: int) -> NavState:
    """Predict ``frames`` frames one after the other, each placed at its prediction (no image)."""
    state = p.state
    for k in range(1, frames + 1):
        pred = p.predict(t0 + k * FRAME_NS)
        assert pred is not None
        assert pred.blind_s == pytest.approx(k * FRAME_NS * 1e-9)
        state = pred.state
        p.advance(state, seen=False)
    assert state is not None
    return state


def _errors(quad: VehicleTrajectory, state: NavState) -> tuple[float, float, float]:
    T_true, v_true = _truth_w(quad, state.t_ns)
    dp = float(np.linalg.norm(state.T_w_c[:3, 3] - T_true[:3, 3]))
    dv = float(np.linalg.norm(state.v_w - v_true))
    dR = float(np.linalg.norm(so3_log(T_true[:3, :3].T @ state.T_w_c[:3, :3])))
    return dp, dv, dR


def _starts(quad: VehicleTrajectory) -> list[int]:
    # starts 1.7 ms after a sample, so that every frame stamp falls between two IMU samples
    return [int(quad.t_ns[0]) + 1_000_000_000 * k + 1_700_000 for k in range(1, 6)]


def test_twenty_frames_predicted_over_one_second_land_on_the_truth(
    flight: tuple[VehicleTrajectory, list[ImuSample]],
) -> None:
    quad, samples = flight
    R_w_g = R_WORLD_W.T  # the gravity frame is the simulator's z-up world
    bias = np.concatenate([ACCEL_BIAS, GYRO_BIAS])
    errs = []
    for t0 in _starts(quad):
        errs.append(_errors(quad, _chain(_predictor(quad, samples, t0, bias, R_w_g), t0, 20)))
    p_max, v_max, r_max = np.max(errs, axis=0)
    assert np.abs(quad.omega_b).max() > 1.0  # a flight that turns
    assert p_max < 2e-3 and v_max < 5e-3 and r_max < 1e-3, errs


def test_the_bias_and_the_gravity_rotation_are_used(
    flight: tuple[VehicleTrajectory, list[ImuSample]],
) -> None:
    quad, samples = flight
    t0 = _starts(quad)[1]
    bias = np.concatenate([ACCEL_BIAS, GYRO_BIAS])
    good = _errors(quad, _chain(_predictor(quad, samples, t0, bias, R_WORLD_W.T), t0, 20))
    no_bias = _errors(quad, _chain(_predictor(quad, samples, t0, np.zeros(6), R_WORLD_W.T), t0, 20))
    no_gravity = _errors(quad, _chain(_predictor(quad, samples, t0, bias, np.eye(3)), t0, 20))
    # the ignored gyro bias turns the camera by |b_g| x 1 s; the accelerometer's moves it ~ |b_a| / 2
    assert no_bias[2] == pytest.approx(np.linalg.norm(GYRO_BIAS), rel=0.1)
    assert no_bias[0] > 10 * good[0] and no_bias[0] > 0.02
    assert no_gravity[0] > 1.0  # gravity along W's -z instead of the world's: metres in a second


def test_what_it_refuses(flight: tuple[VehicleTrajectory, list[ImuSample]]) -> None:
    quad, samples = flight
    t0 = _starts(quad)[0]
    p = ImuPredictor(ImuConfig(), T_B_C, max_bridge_s=0.5)
    assert not p.active and p.predict(t0) is None  # no state before the backend's estimate
    for s in samples[:1000]:
        p.add(s)
    T0, v0 = _truth_w(quad, t0)
    p.reset(t0, T0, v0, np.zeros(6), R_WORLD_W.T)
    assert p.predict(t0) is None  # not after the state
    assert p.predict(t0 + 10 * FRAME_NS) is not None  # 0.5 s: still bridged
    assert p.predict(t0 + 11 * FRAME_NS) is None  # beyond max_bridge_s
    pred = p.predict(t0 + FRAME_NS)
    assert pred is not None
    p.advance(pred.state, seen=True)  # the images placed it: the blind time starts again
    later = p.predict(t0 + 11 * FRAME_NS)
    assert later is not None and later.blind_s == pytest.approx(0.5)
    with pytest.raises(ValueError, match="T_b_c must be a finite 4x4 pose"):
        ImuPredictor(ImuConfig(), np.eye(3), 1.0)
    with pytest.raises(ValueError, match="max_bridge_s must be > 0"):
        ImuPredictor(ImuConfig(), np.eye(4), 0.0)
