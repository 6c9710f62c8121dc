"""The GPS kind: its error against the closed form through the lever arm and the alignment, the Huber
kernel's loss and the estimate it gives with an outlier (closed form), and the world-to-ENU alignment
from the simulator's fixes of a ground robot."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_service.backend.factors.gps import GpsFactor, GpsFix, WorldToEnu, align_world_to_enu, fix_near
from slam_service.backend.factors.kind import FactorError
from slam_service.config import GpsConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp, se3_inverse, so3_exp
from slam_service.sim.sensors import simulate_gps
from slam_service.sim.sequence import body_to_camera
from slam_service.sim.vehicle import fly_ground_robot

K = GpsConfig().huber_k


def test_the_error_is_the_antennas_offset_from_the_fix_in_w() -> None:
    T_b_c = se3_exp(np.array([0.2, -0.1, 0.3, 0.1, 0.05, -0.2]))
    p_b_a = np.array([0.3, -0.2, 0.5])
    align = WorldToEnu(so3_exp(np.array([0.0, 0.0, 0.7])), np.array([100.0, -50.0, 3.0]), 2.0)
    kind = GpsFactor(T_b_c, align, huber_k=1e6, p_b_a=p_b_a)  # k this large: plain least squares
    T_w_c = se3_exp(np.array([0.3, -0.4, 1.0, 2.0, 1.0, 0.5]))
    z_e = np.array([104.0, -47.0, 5.0])
    m = GpsFix(7, 123, z_e, 0.4)
    values = gtsam.Values()
    values.insert(X(7), pose_to_gtsam(T_w_c))
    antenna_w = (T_w_c @ se3_inverse(T_b_c) @ np.append(p_b_a, 1.0))[:3]
    expected = antenna_w - align.R.T @ (z_e - align.t) / align.s
    np.testing.assert_allclose(kind.factor(m).unwhitenedError(values), expected, atol=1e-12)
    np.testing.assert_allclose(kind.antenna_w(T_w_c), antenna_w, atol=1e-12)
    # sigma in W is sigma / s
    r = np.linalg.norm(expected) / (0.4 / align.s)
    assert kind.factor(m).error(values) == pytest.approx(0.5 * r**2, rel=1e-9)
    assert kind.name(m) == ("gps", 7, 123) and kind.keys(m) == (X(7),)
    with pytest.raises(FactorError, match="sigma"):
        kind.factor(GpsFix(7, 0, z_e, 0.0))


def test_the_huber_loss_is_quadratic_inside_k_sigmas_and_linear_outside() -> None:
    kind = GpsFactor(np.eye(4), WorldToEnu(), K)
    values = gtsam.Values()
    values.insert(X(0), pose_to_gtsam(np.eye(4)))
    sigma = 0.5
    for r in (0.5 * K, 2.0 * K, 20.0 * K):  # the residual in sigmas
        f = kind.factor(GpsFix(0, 0, [r * sigma, 0.0, 0.0], sigma))
        expected = 0.5 * r**2 if r <= K else K * r - 0.5 * K**2
        assert f.error(values) == pytest.approx(expected, rel=1e-9)


def test_an_outlier_is_down_weighted_to_the_huber_estimate() -> None:
    # five fixes of one position, one 20 sigma off along x; the rotation held by a prior. Least squares
    # moves by d / 5; Huber balances the four inliers' 4 x / sigma^2 against the outlier's constant k / sigma
    sigma, d = 0.3, 20.0 * 0.3
    fixes = [np.zeros(3)] * 4 + [np.array([d, 0.0, 0.0])]
    hold_rotation = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-6] * 3 + [1e6] * 3))
    estimates = []
    for k in (1e6, K):
        kind = GpsFactor(np.eye(4), WorldToEnu(), k)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), hold_rotation))
        for i, z in enumerate(fixes):
            graph.add(kind.factor(GpsFix(0, i, z, sigma)))
        values = gtsam.Values()
        values.insert(X(0), gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 1.0, 1.0])))
        params = gtsam.LevenbergMarquardtParams()
        params.setRelativeErrorTol(1e-12)
        params.setAbsoluteErrorTol(1e-15)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        estimates.append(result.atPose3(X(0)).translation())
    np.testing.assert_allclose(estimates[0], [d / 5.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(estimates[1], [K * sigma / 4.0, 0.0, 0.0], atol=1e-6)


def test_the_world_to_enu_alignment_from_the_simulators_fixes() -> None:
    robot = fly_ground_robot(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]), seed=2)
    rng = np.random.default_rng(5)
    # fixes of the body origin in the simulator's W, which plays E here (GpsSample.p_w is in the fixes' frame)
    fixes = simulate_gps(robot, 5.0, 0.05, rng)
    T_b_c = body_to_camera("ground", 0.0)
    # the map's W: the first camera pose is the origin, as the visual backend's first keyframe is
    T_w_c0 = robot.T_w_b()[0] @ T_b_c
    t = np.array([f.t_ns for f in fixes])
    T_map_c = se3_inverse(T_w_c0) @ robot.at(t).T_w_b() @ T_b_c
    kind = GpsFactor(T_b_c, WorldToEnu(), K)
    align = align_world_to_enu(kind.antenna_w(T_map_c[:40]), np.array([f.p_w for f in fixes[:40]]))
    np.testing.assert_allclose(align.R, T_w_c0[:3, :3], atol=0.02)
    np.testing.assert_allclose(align.t, T_w_c0[:3, 3], atol=0.05)
    # every later fix, brought into the map, lands on its antenna within the noise
    later = np.array([f.p_w for f in fixes[40:]])
    err = np.linalg.norm(align.to_world(later) - kind.antenna_w(T_map_c[40:]), axis=1)
    assert np.sqrt(np.mean(err**2)) < 0.15  # 3-D rms of 0.05 m per axis is 0.087 m
    assert fix_near(fixes, int(t[3]) + 4_000_000, 10_000_000) is fixes[3]
    assert fix_near(fixes, int(t[3]) + 40_000_000, 10_000_000) is None


def test_the_aligned_factor_is_gtsams_gps_factor_arm_through_the_alignment() -> None:
    """With E(0) = T_e_w the residual is R_e_w times GPSFactorArm's on the fix brought into W (so the
    same whitened norm: isotropic noise), and its Jacobians are the central differences of its error."""
    from slam_service.backend.factors.gps import ALIGNMENT_KEY, AlignedGpsFactor

    T_b_c = se3_exp(np.array([0.2, -0.1, 0.3, 0.1, 0.05, -0.2]))
    p_b_a = np.array([0.3, -0.2, 0.5])
    kind = AlignedGpsFactor(T_b_c, "huber", 1e6, p_b_a)
    T_w_c = se3_exp(np.array([0.3, -0.4, 1.0, 2.0, 1.0, 0.5]))
    T_e_w = se3_exp(np.array([0.1, 0.2, 0.7, 5.0, -3.0, 1.0]))
    m = GpsFix(4, 9, np.array([4.0, -2.0, 5.0]), 0.4)
    values = gtsam.Values()
    values.insert(X(4), pose_to_gtsam(T_w_c))
    values.insert(ALIGNMENT_KEY, pose_to_gtsam(T_e_w))
    f = kind.factor(m)
    z_w = se3_inverse(T_e_w)[:3, :3] @ m.p_e + se3_inverse(T_e_w)[:3, 3]
    arm = gtsam.GPSFactorArm(X(4), z_w, kind.p_c_a, gtsam.noiseModel.Isotropic.Sigma(3, 0.4))
    np.testing.assert_allclose(
        f.unwhitenedError(values), T_e_w[:3, :3] @ arm.unwhitenedError(values), atol=1e-12
    )
    np.testing.assert_allclose(kind.residual(T_w_c, T_e_w, m), f.unwhitenedError(values), atol=1e-12)
    J = f.linearize(values).jacobian()[0] * 0.4  # unwhitened
    h, cols = 1e-6, []
    for key in (X(4), ALIGNMENT_KEY):
        for i in range(6):
            d = np.zeros(6)
            d[i] = h
            plus, minus = gtsam.Values(values), gtsam.Values(values)
            plus.update(key, values.atPose3(key).retract(d))
            minus.update(key, values.atPose3(key).retract(-d))
            cols.append((f.unwhitenedError(plus) - f.unwhitenedError(minus)) / (2 * h))
    np.testing.assert_allclose(J, np.stack(cols, axis=1), atol=1e-7)
    assert kind.keys(m) == (X(4), ALIGNMENT_KEY)
