"""The IMU kind against the simulator's exact IMU and ground truth: preintegration over 1 s between
keyframe stamps that fall between samples, the factor through the camera extrinsic against gtsam's on
body poses and against finite differences, and small graphs (LM, iSAM2) that recover a set bias."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from slam_service.backend.factors.imu import (
    BiasAnchor,
    BiasMeasurement,
    BiasPrior,
    ImuFactor,
    ImuInterval,
    VelocityAnchor,
    VelocityMeasurement,
    VelocityPrior,
    imu_params,
    predict,
    preintegrate,
)
from slam_service.backend.factors.kind import FactorError
from slam_service.backend.factors.priors import PoseMeasurement, PosePrior
from slam_service.config import ImuConfig
from slam_service.geometry.gtsam_interop import pose_from_gtsam, pose_to_gtsam
from slam_service.geometry.lie import so3_left_jacobian, so3_log
from slam_service.messages import ImuSample
from slam_service.sim.sensors import ImuNoise, simulate_imu
from slam_service.sim.sequence import body_to_camera
from slam_service.sim.vehicle import VehicleTrajectory, fly_quadrotor

ZERO_BIAS = gtsam.imuBias.ConstantBias()
# the simulator's quadrotor camera: 0.1 m ahead of the IMU, 0.03 m below, pitched down 15 degrees
T_B_C = body_to_camera("quadrotor", 15.0)


@pytest.fixture(scope="module")
def quad() -> VehicleTrajectory:
    return fly_quadrotor(
        np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.5], [3.0, 3.0, 2.0], [0.0, 3.0, 1.0]]), seed=1
    )


def _interval(samples: list[ImuSample], t_i: int, t_j: int) -> list[ImuSample]:
    """What the backend has for [t_i, t_j]: the last sample at or before t_i (kept from the previous
    interval), then the samples of the interval, up to and including t_j (KeyframeMsg.samples)."""
    t = np.array([s.t_ns for s in samples])
    first = int(np.searchsorted(t, t_i, side="right")) - 1
    last = int(np.searchsorted(t, t_j, side="right"))
    return samples[max(first, 0) : last]


def _prediction_errors(
    quad: VehicleTrajectory, samples: list[ImuSample], starts: list[int], span_ns: int, zoh: bool = False
) -> np.ndarray:
    """(n, 3) errors |dp| [m], |dv| [m/s], |dR| [rad] of the camera pose and body velocity predicted over
    ``span_ns`` from the truth at each start, against the truth at the end."""
    params = imu_params(ImuConfig())
    out = []
    for t_i in starts:
        t_j = t_i + span_ns
        if zoh:  # gtsam's own rule, for comparison: each sample's reading held to the next stamp
            sel = _interval(samples, t_i, t_j)
            stamps = [t_i] + [s.t_ns for s in sel[1:]] + [t_j]
            pim = gtsam.PreintegratedCombinedMeasurements(params, ZERO_BIAS)
            for s, a, b in zip(sel, stamps[:-1], stamps[1:], strict=True):
                pim.integrateMeasurement(s.accel, s.gyro, (b - a) * 1e-9)
        else:
            pim = preintegrate(_interval(samples, t_i, t_j), t_i, t_j, params, ZERO_BIAS)
        gi, gj = quad.at([t_i, t_j]).T_w_b(), quad.at([t_i, t_j])
        T_pred, v_pred = predict(pim, gi[0] @ T_B_C, gj.v_w[0], ZERO_BIAS, T_B_C)
        T_true = gi[1] @ T_B_C
        out.append(
            [
                np.linalg.norm(T_pred[:3, 3] - T_true[:3, 3]),
                np.linalg.norm(v_pred - gj.v_w[1]),
                np.linalg.norm(so3_log(T_true[:3, :3].T @ T_pred[:3, :3])),
            ]
        )
    return np.array(out)


def test_preintegration_predicts_the_ground_truth_over_one_second(quad: VehicleTrajectory) -> None:
    samples, _ = simulate_imu(quad, ImuNoise.zero(200.0), np.random.default_rng(0))
    t = np.array([s.t_ns for s in samples])
    # keyframe stamps 1.7 ms after a sample and 1.0013 s later: both ends are partial sample intervals
    starts = [int(t[k]) + 1_700_000 for k in range(0, len(t) - 260, 50)]
    errs = _prediction_errors(quad, samples, starts, 1_001_300_000)
    assert len(starts) > 20 and np.abs(quad.omega_b).max() > 1.0  # a flight that turns
    p_max, v_max, r_max = errs.max(axis=0)
    assert p_max < 1e-3 and v_max < 3e-3 and r_max < 1e-3
    # the midpoint rule is what makes it this close: gtsam's held first reading is an order worse
    zoh = _prediction_errors(quad, samples, starts, 1_001_300_000, zoh=True)
    assert np.median(zoh[:, 0]) > 10 * np.median(errs[:, 0])


def test_a_keyframe_on_a_sample_and_the_reading_held_after_the_last_sample() -> None:
    # constant readings: the result cannot depend on how the interval is cut
    g, a = np.array([0.0, 0.0, 0.5]), np.array([0.2, 0.0, 9.81])
    samples = [ImuSample(t_ns=k * 5_000_000, gyro=g, accel=a) for k in range(11)]
    params = imu_params(ImuConfig())
    ref = gtsam.PreintegratedCombinedMeasurements(params, ZERO_BIAS)
    ref.integrateMeasurement(a, g, 0.0575)  # one step: gtsam's exact integration of constant readings
    pim = preintegrate(samples, 0, 57_500_000, params, ZERO_BIAS)  # 7.5 ms past the last sample
    assert pim.deltaTij() == pytest.approx(0.0575, abs=1e-12)
    np.testing.assert_allclose(pim.deltaRij().matrix(), ref.deltaRij().matrix(), atol=1e-12)
    # velocity: int_0^T exp(w s) f ds = T J_l(w T) f; the force turned to each step's mid attitude gets
    # it to second order, gtsam's step (the start attitude for the whole step) to first
    dv = 0.0575 * so3_left_jacobian(0.0575 * g) @ a
    err, err_gtsam = np.linalg.norm(pim.deltaVij() - dv), np.linalg.norm(ref.deltaVij() - dv)
    assert err < 1e-3 * err_gtsam
    with pytest.raises(FactorError, match="after"):
        preintegrate(samples, 10, 10, params, ZERO_BIAS)
    with pytest.raises(FactorError, match="increasing"):
        preintegrate(samples[::-1], 0, 10, params, ZERO_BIAS)


def _random_state(rng: np.random.Generator) -> tuple[gtsam.Values, gtsam.Values]:
    """The same six variables at camera poses and at body poses."""
    cam, body = gtsam.Values(), gtsam.Values()
    for k in (0, 1):
        T_w_b = pose_to_gtsam(np.eye(4)).expmap(rng.normal(0.0, 0.5, 6))
        T_w_b_m = pose_from_gtsam(T_w_b)
        body.insert(X(k), T_w_b)
        cam.insert(X(k), pose_to_gtsam(T_w_b_m @ T_B_C))
        v = rng.normal(0.0, 1.0, 3)
        b = gtsam.imuBias.ConstantBias(rng.normal(0, 0.1, 3), rng.normal(0, 0.01, 3))
        for vals in (cam, body):
            vals.insert(V(k), v)
            vals.insert(B(k), b)
    return cam, body


def _pim(rng: np.random.Generator) -> gtsam.PreintegratedCombinedMeasurements:
    pim = gtsam.PreintegratedCombinedMeasurements(imu_params(ImuConfig()), ZERO_BIAS)
    for _ in range(40):
        pim.integrateMeasurement(rng.normal([0, 0, 9.81], 1.0), rng.normal(0.0, 0.5, 3), 0.005)
    return pim


def test_the_factor_on_camera_poses_is_gtsams_on_body_poses_with_exact_jacobians() -> None:
    rng = np.random.default_rng(3)
    kind = ImuFactor(T_B_C)
    m = ImuInterval(0, 1, _pim(rng))
    cam, body = _random_state(rng)
    factor = kind.factor(m)
    assert isinstance(factor, gtsam.CustomFactor)
    assert factor.error(cam) == pytest.approx(kind.body_factor(m).error(body), rel=1e-9)
    # whitened Jacobians against central differences in gtsam's tangent spaces
    lin = factor.linearize(cam)
    A = lin.getA()
    dims = [6, 3, 6, 3, 6, 6]
    col = 0
    for key, d in zip(kind.keys(m), dims, strict=True):
        for i in range(d):
            dx = np.zeros(d)
            dx[i] = 1e-6
            vals = []
            for sign in (1.0, -1.0):
                v = gtsam.Values(cam)
                delta = gtsam.VectorValues()
                delta.insert(key, sign * dx)
                vals.append(factor.whitenedError(v.retract(delta)))
            numeric = (vals[0] - vals[1]) / 2e-6
            np.testing.assert_allclose(A[:, col + i], numeric, rtol=1e-4, atol=1e-3)
        col += d
    assert kind.name(m) == ("imu", 0, 1) and kind.keys(m) == (X(0), V(0), X(1), V(1), B(0), B(1))
    assert isinstance(ImuFactor(np.eye(4)).factor(m), gtsam.CombinedImuFactor)
    with pytest.raises(FactorError, match="T_b_c"):
        ImuFactor(np.eye(3))


def test_velocity_and_bias_priors_one_sigma_away() -> None:
    v = gtsam.Values()
    v.insert(V(2), np.array([1.0, 0.0, 0.0]))
    v.insert(B(2), gtsam.imuBias.ConstantBias(np.array([0.0, 0.0, 0.1]), np.zeros(3)))
    for kind in (VelocityPrior(), VelocityAnchor()):
        assert kind.factor(VelocityMeasurement(2, [1.0, 0.2, 0.0], 0.2)).error(v) == pytest.approx(0.5)
    for bkind in (BiasPrior(), BiasAnchor()):
        m = BiasMeasurement(2, np.zeros(3), np.zeros(3), 0.1, 0.01)
        assert bkind.factor(m).error(v) == pytest.approx(0.5)
    names = {VelocityPrior().name(VelocityMeasurement(2, [0, 0, 0], 1.0))}
    names.add(VelocityAnchor().name(VelocityMeasurement(2, [0, 0, 0], 1.0)))
    names.add(BiasPrior().name(BiasMeasurement(2, [0] * 3, [0] * 3, 1, 1)))
    names.add(BiasAnchor().name(BiasMeasurement(2, [0] * 3, [0] * 3, 1, 1)))
    assert len(names) == 4


# --- a small graph: poses as vision gives them, velocities and a bias only the IMU tells ---------------

BIAS_G = (0.01, -0.02, 0.015)  # rad/s
BIAS_A = (0.1, -0.05, 0.08)  # m/s^2


def _bias_graph(quad: VehicleTrajectory) -> tuple[list[tuple[gtsam.NonlinearFactorGraph, gtsam.Values]], int]:
    """One (factors, new values) per keyframe, every 0.25 s over 5 s: camera-pose priors at the truth
    (1 mrad, 1 mm: what vision gives), IMU factors with an IMU biased by BIAS_A, BIAS_G (no noise), weak
    priors on the first velocity and bias, starting from zero velocities and biases."""
    noise = ImuNoise(0.0, 0.0, 0.0, 0.0, 200.0, gyro_bias0=BIAS_G, accel_bias0=BIAS_A)
    samples, biases = simulate_imu(quad, noise, np.random.default_rng(0))
    np.testing.assert_allclose(biases, np.concatenate([BIAS_G, BIAS_A])[None, :].repeat(len(samples), 0))
    c = ImuConfig()
    params, kind = imu_params(c), ImuFactor(T_B_C)
    stamps = [int(quad.t_ns[0]) + 500_000_000 + k * 250_000_000 for k in range(21)]
    truth = quad.at(stamps).T_w_b() @ T_B_C
    sig = np.array([1e-3] * 6)
    steps = []
    for k, t_k in enumerate(stamps):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.add(PosePrior().factor(PoseMeasurement(k, truth[k], sig)))
        values.insert(X(k), pose_to_gtsam(truth[k]))
        values.insert(V(k), np.zeros(3))
        values.insert(B(k), ZERO_BIAS)
        if k == 0:
            graph.add(VelocityPrior().factor(VelocityMeasurement(0, np.zeros(3), c.prior_velocity_sigma)))
            graph.add(
                BiasPrior().factor(
                    BiasMeasurement(
                        0, np.zeros(3), np.zeros(3), c.prior_accel_bias_sigma, c.prior_gyro_bias_sigma
                    )
                )
            )
        else:
            pim = preintegrate(_interval(samples, stamps[k - 1], t_k), stamps[k - 1], t_k, params, ZERO_BIAS)
            graph.add(kind.factor(ImuInterval(k - 1, k, pim)))
        steps.append((graph, values))
    return steps, len(stamps)


def _check_recovered(estimate: gtsam.Values, quad: VehicleTrajectory, n: int) -> None:
    stamps = [int(quad.t_ns[0]) + 500_000_000 + k * 250_000_000 for k in range(n)]
    v_true = quad.at(stamps).v_w
    for k in range(n):
        b = estimate.atConstantBias(B(k))
        np.testing.assert_allclose(b.gyroscope(), BIAS_G, atol=5e-4)
        np.testing.assert_allclose(b.accelerometer(), BIAS_A, atol=1e-2)
        np.testing.assert_allclose(estimate.atVector(V(k)), v_true[k], atol=1e-2)


def test_levenberg_marquardt_recovers_a_set_bias(quad: VehicleTrajectory) -> None:
    steps, n = _bias_graph(quad)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for g, v in steps:
        graph.push_back(g)
        values.insert(v)
    assert values.atConstantBias(B(n - 1)).vector() == pytest.approx(np.zeros(6))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    _check_recovered(result, quad, n)


def test_isam2_recovers_the_same_bias_incrementally(quad: VehicleTrajectory) -> None:
    # DESIGN.md "Measured": iSAM2's default relinearisation threshold (0.1) left a velocity wrong;
    # 1e-3 with relinearizeSkip=1 matched LM
    steps, n = _bias_graph(quad)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e-3)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    for g, v in steps:
        isam.update(g, v)
        isam.update()
    _check_recovered(isam.calculateEstimate(), quad, n)
