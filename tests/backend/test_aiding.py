"""Wheel odometry and GPS in the backend's window (backend/odometry_window.py, gps_window.py): an
odometry-only chain against the closed-form integration and the simulator's ground truth, dropouts, and
a GPS outlier against the kernel (the least-squares shift of one outlier among N fixes is its offset / N)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_service.backend.factors.gps import ALIGNMENT_KEY
from slam_service.backend.factors.odometry import integrate_odometry
from slam_service.backend.gps_window import GpsWindow, rotation_sigma
from slam_service.backend.graph import Batch
from slam_service.backend.odometry_window import OdometryWindow
from slam_service.config import GpsConfig, OdometryConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp, se3_inverse, se3_log
from slam_service.messages import GpsSample, OdometrySample
from slam_service.sim.sensors import simulate_gps, simulate_odometry
from slam_service.sim.sequence import body_to_camera
from slam_service.sim.vehicle import VehicleTrajectory, fly_ground_robot

WAYPOINTS = np.array([[0.0, 0.0], [4.0, 0.0], [5.0, 3.0], [1.0, 4.0], [-1.0, 1.0]])
T_B_C = body_to_camera("ground", 0.0)


@pytest.fixture(scope="module")
def robot() -> VehicleTrajectory:
    return fly_ground_robot(WAYPOINTS, rate_hz=200.0, speed=0.8, seed=2)


def _kf_times(truth: VehicleTrajectory, step_s: float, n: int) -> list[int]:
    # keyframe stamps on the 50 Hz odometry times (t0 + multiples of 20 ms)
    return [int(truth.t_ns[0] + round(k * step_s * 1e9)) for k in range(n)]


def _interval(samples: list[OdometrySample], t_prev: int | None, t: int) -> tuple[OdometrySample, ...]:
    return tuple(s for s in samples if (t_prev is None or s.t_ns > t_prev) and s.t_ns <= t)


def test_an_odometry_only_chain_reproduces_the_integration_and_the_ground_truth(
    robot: VehicleTrajectory,
) -> None:
    samples = simulate_odometry(robot, 50.0, 0.0, 0.0, np.random.default_rng(0))  # exact readings
    rng = np.random.default_rng(1)
    config = OdometryConfig()
    window = OdometryWindow(config, T_B_C)
    ts = _kf_times(robot, 0.5, 17)  # 8 s
    truth = robot.at(np.array(ts)).T_w_b() @ T_B_C
    batch = Batch()
    values = gtsam.Values()
    prev: int | None = None
    for k, t in enumerate(ts):
        window.record(k, t, _interval(samples, ts[k - 1] if k else None, t))
        window.add_keyframe(batch, k, prev)
        values.insert(X(k), pose_to_gtsam(truth[k] @ se3_exp(rng.normal(0.0, 0.05, 6))))  # a rough guess
        prev = k
    assert window.report() == {"intervals_used": 16, "intervals_skipped": {}}
    graph = batch.graph
    graph.add(
        gtsam.PriorFactorPose3(X(0), pose_to_gtsam(truth[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
    )
    est = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    T_end = est.atPose3(X(16)).matrix()
    # closed form: the whole span integrated at once, moved to the camera (same steps: stamps on samples)
    d = integrate_odometry(samples, ts[0], ts[-1], config)
    T_c_o = se3_inverse(T_B_C)
    np.testing.assert_allclose(T_end, truth[0] @ T_c_o @ d.T_oi_oj @ se3_inverse(T_c_o), atol=1e-6)
    # the simulator: the camera 8 s and ~6 m on, to the midpoint integration's error of exact readings
    err = se3_log(se3_inverse(truth[-1]) @ T_end)
    assert np.linalg.norm(err[3:]) < 0.01 and np.linalg.norm(err[:3]) < 0.002


def test_an_odometry_dropout_leaves_its_interval_without_a_factor(robot: VehicleTrajectory) -> None:
    samples = simulate_odometry(robot, 50.0, 0.02, 0.01, np.random.default_rng(1))
    t0 = int(robot.t_ns[0])
    gap = (t0 + int(1.1e9), t0 + int(1.6e9))  # 0.5 s without samples, inside the second interval
    samples = [s for s in samples if not gap[0] < s.t_ns < gap[1]]
    window = OdometryWindow(OdometryConfig(), T_B_C)
    batch = Batch()
    ts = _kf_times(robot, 1.0, 4)
    for k, t in enumerate(ts):
        window.record(k, t, _interval(samples, ts[k - 1] if k else None, t))
        window.add_keyframe(batch, k, k - 1 if k else None)
    assert window.report() == {"intervals_used": 2, "intervals_skipped": {"a gap in the samples": 1}}
    assert [n[1:] for n in batch.names] == [(0, 1), (2, 3)]


def _gps_run(
    robot: VehicleTrajectory, fixes: list[GpsSample], config: GpsConfig, T_e_w: np.ndarray
) -> tuple[GpsWindow, gtsam.Values]:
    """Keyframes at the fixes' times held at their true poses in W (tight priors), the fixes through
    ``GpsWindow`` (no odometry), then Levenberg-Marquardt over E(0)."""
    window = GpsWindow(config, T_B_C)
    ts = [f.t_ns for f in fixes]
    T_w_c = se3_inverse(T_e_w) @ robot.at(np.array(ts)).T_w_b() @ T_B_C
    poses = {k: T_w_c[k] for k in range(len(ts))}
    batch = Batch()
    tight = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    for k, t in enumerate(ts):
        batch.values.insert(X(k), pose_to_gtsam(T_w_c[k]))
        batch.graph.add(gtsam.PriorFactorPose3(X(k), pose_to_gtsam(T_w_c[k]), tight))
        window.record(k, t, tuple(f for f in fixes if f.t_ns == t))
        window.add_keyframe(batch, set(range(k + 1)), poses)
    # the last keyframes' fixes are decided once the stream has passed their time
    window.record(len(ts), ts[-1] + int(1e9), ())
    window.add_keyframe(batch, set(range(len(ts))), poses)
    assert window.aligned
    est = gtsam.LevenbergMarquardtOptimizer(batch.graph, batch.values).optimize()
    window.set_estimate(est, list(range(len(ts))))
    return window, est


def test_a_gps_outlier_is_rejected_by_the_kernel(robot: VehicleTrajectory) -> None:
    sigma = 0.3
    fixes = simulate_gps(robot, 2.0, sigma, np.random.default_rng(3))
    j = len(fixes) // 2
    offset = np.array([0.0, 30.0 * sigma, 0.0])  # a 30-sigma jump (multipath)
    fixes[j] = GpsSample(fixes[j].t_ns, fixes[j].p_w + offset, sigma)
    T_e_w = se3_exp(np.array([0.0, 0.0, 0.8, 10.0, -5.0, 1.0]))
    n = len(fixes)
    errors = {}
    for kernel, k in (("huber", GpsConfig().huber_k), ("huber", 1e6)):  # k = 1e6: least squares
        config = GpsConfig(kernel=kernel, huber_k=k)  # type: ignore[arg-type]
        window, est = _gps_run(robot, fixes, config, T_e_w)
        # the alignment's error: the RMS displacement it gives the path (in E)
        D = est.atPose3(ALIGNMENT_KEY).matrix() @ se3_inverse(T_e_w)
        errors[k] = float(np.sqrt(np.mean(np.sum((robot.p_w @ D[:3, :3].T + D[:3, 3] - robot.p_w) ** 2, 1))))
        report = window.report()
        assert report["fixes_used"] == n and report["fixes_rejected"] == 1  # the outlier, over the bound
    # least squares moves the alignment by about offset / n (here ~0.1 m); the kernel bounds the
    # outlier's pull to k sigma / n, below the noise's own sigma / sqrt(n)
    assert errors[1e6] > 0.5 * np.linalg.norm(offset) / n
    assert errors[GpsConfig().huber_k] < 3.0 * sigma / np.sqrt(n) + GpsConfig().huber_k * sigma / n
    assert errors[GpsConfig().huber_k] < 0.5 * errors[1e6]


def test_the_alignment_waits_for_fixes_that_fix_its_rotation() -> None:
    # collinear points: the rotation about their line is free
    line = np.stack([np.linspace(0.0, 10.0, 20), np.zeros(20), np.zeros(20)], axis=1)
    assert rotation_sigma(line, 0.3) == np.inf
    # a square of side 4 m, 40 points: the closed form sigma / sqrt(sum of squared distances off the axis)
    t = np.linspace(0.0, 4.0, 10, endpoint=False)
    sq = np.concatenate(
        [np.stack([t, 0 * t], 1), np.stack([4 + 0 * t, t], 1), np.stack([4 - t, 4 + 0 * t], 1),
         np.stack([0 * t, 4 - t], 1)]
    )  # fmt: skip
    q = np.concatenate([sq, np.zeros((40, 1))], axis=1)
    c = q - q.mean(axis=0)
    about_x = 0.3 / np.sqrt(np.sum(c[:, 1] ** 2 + c[:, 2] ** 2))
    assert rotation_sigma(q, 0.3) == pytest.approx(about_x)
