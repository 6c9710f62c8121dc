"""Mono's inertial-only initialisation: metric scale, gravity, velocities and one IMU bias with the
visual trajectory fixed up to scale (DESIGN.md, "Sensor fusion"; ORB-SLAM3's ``InitializeIMU`` for a
monocular map).

As ``inertial_init`` with one more variable, ``S(0)``: the log of the scale s that takes the map's
units to metres. The body poses are those of the cameras with their positions scaled,
``T_w_b(s) = [R_w_c, s t_w_c] T_c_b`` (the camera-body lever arm is metric already). A log, as ORB-SLAM3
does, so that s stays positive.

The first guess is linear (the visual-inertial alignment of VINS-Mono, Martinelli's closed form): with
the biases at zero, each interval's preintegrated position and velocity changes are linear in s, g_w and
the velocities; least squares over all of them. Levenberg-Marquardt then refines s, the gravity
direction, velocities and the bias on the manifold, with |g| fixed. The estimate is accepted as in
``inertial_init`` (gravity tilt, biases) and when the scale's relative marginal sigma is below
``init_max_scale_sigma``.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, S, V
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.inertial_init import (
    TILT_SIGMA,
    YAW_SIGMA,
    InertialInit,
    gravity_rotation,
    tilt_sigma_deg,
)
from slam_service.config import ImuConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import hat

FloatArray = NDArray[np.float64]


def scaled_body_pose(T_w_c: FloatArray, T_c_b: FloatArray, s: float) -> FloatArray:
    """T_w_b of a camera pose whose position is in map units, the map scaled by s (module docstring)."""
    T = T_w_c.copy()
    T[:3, 3] *= s
    return T @ T_c_b


def scaled_imu_factor(
    pim: gtsam.PreintegratedImuMeasurements,
    T_w_c_i: FloatArray,
    T_w_c_j: FloatArray,
    T_c_b: FloatArray,
    i: int,
    j: int,
) -> gtsam.CustomFactor:
    """gtsam's ImuFactor of interval i -> j on (G, S, V(i), V(j), B(0)) at camera poses fixed up to scale.

    Gravity's Jacobian is ``inertial_init.gravity_imu_factor``'s. The log-scale's: d t_w_b = s t_w_c dS,
    in gtsam's right tangent of T_g_b the translation part R_w_b^T s t_w_c."""
    inner = gtsam.ImuFactor(0, 1, 2, 3, 4, pim)
    keys = [G(0), S(0), V(i), V(j), B(0)]
    t_i, t_j = T_w_c_i[:3, 3].copy(), T_w_c_j[:3, 3].copy()

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
        R_g_w = values.atRot3(G(0)).inverse()
        Rgw = R_g_w.matrix()
        s = float(np.exp(values.atVector(S(0))[0]))
        Pi = scaled_body_pose(T_w_c_i, T_c_b, s)
        Pj = scaled_body_pose(T_w_c_j, T_c_b, s)
        Tg = gtsam.Pose3(R_g_w, np.zeros(3))
        Ti, Tj = Tg.compose(pose_to_gtsam(Pi)), Tg.compose(pose_to_gtsam(Pj))
        vi, vj = Rgw @ values.atVector(V(i)), Rgw @ values.atVector(V(j))
        bias = values.atConstantBias(B(0))
        if H is None:
            return np.asarray(inner.evaluateError(Ti, vi, Tj, vj, bias), dtype=np.float64)
        Hs = [np.zeros((9, d), order="F") for d in (6, 3, 6, 3, 6)]
        e = np.asarray(inner.evaluateError(Ti, vi, Tj, vj, bias, *Hs), dtype=np.float64)
        dTi = -Ti.inverse().AdjointMap()[:, :3]
        dTj = -Tj.inverse().AdjointMap()[:, :3]
        H[0] = Hs[0] @ dTi + Hs[1] @ hat(vi) + Hs[2] @ dTj + Hs[3] @ hat(vj)
        dsi = Pi[:3, :3].T @ (s * t_i)
        dsj = Pj[:3, :3].T @ (s * t_j)
        H[1] = (Hs[0][:, 3:] @ dsi + Hs[2][:, 3:] @ dsj).reshape(9, 1)
        H[2], H[3], H[4] = Hs[1] @ Rgw, Hs[3] @ Rgw, Hs[4]
        return e

    return gtsam.CustomFactor(inner.noiseModel(), keys, error)


def linear_scale_gravity(
    t_s: FloatArray,
    T_w_c: FloatArray,
    T_c_b: FloatArray,
    pims: Sequence[gtsam.PreintegratedImuMeasurements],
) -> tuple[float, FloatArray, FloatArray]:
    """(s, g_w, v_w (K, 3)): the linear least-squares alignment with zero biases (module docstring).

    Per interval, with c = t_w_c, R_i = R_w_b_i, p_b = s c + R_w_c t_c_b:
      s (c_j - c_i) - v_i dt - g dt^2 / 2 = R_i dp_ij - (R_w_c_j - R_w_c_i) t_c_b
      v_j - v_i - g dt                    = R_i dv_ij
    Rows of each interval are divided by dt, so long and short intervals weigh alike."""
    K = T_w_c.shape[0]
    n = 4 + 3 * K  # s, g (3), v_0 .. v_{K-1}
    rows, rhs = [], []
    t_c_b = T_c_b[:3, 3]
    for k, pim in enumerate(pims):
        dt = float(t_s[k + 1] - t_s[k])
        R_i = T_w_c[k, :3, :3] @ T_c_b[:3, :3]
        A = np.zeros((6, n))
        A[:3, 0] = T_w_c[k + 1, :3, 3] - T_w_c[k, :3, 3]
        A[:3, 1:4] = -0.5 * dt * dt * np.eye(3)
        A[:3, 4 + 3 * k : 7 + 3 * k] = -dt * np.eye(3)
        b_p = R_i @ np.asarray(pim.deltaPij()) - (T_w_c[k + 1, :3, :3] - T_w_c[k, :3, :3]) @ t_c_b
        A[3:, 1:4] = -dt * np.eye(3)
        A[3:, 4 + 3 * k : 7 + 3 * k] = -np.eye(3)
        A[3:, 7 + 3 * k : 10 + 3 * k] = np.eye(3)
        b_v = R_i @ np.asarray(pim.deltaVij())
        rows.append(A / dt)
        rhs.append(np.concatenate([b_p, b_v]) / dt)
    x, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    return float(x[0]), x[1:4].copy(), x[4:].reshape(K, 3).copy()


def initialise_inertial_scaled(
    t_ns: ArrayLike,
    T_w_c: ArrayLike,
    T_c_b: ArrayLike,
    pims: Sequence[gtsam.PreintegratedImuMeasurements],
    config: ImuConfig,
    max_iterations: int = 100,
) -> InertialInit:
    """The inertial-only estimate with scale over keyframes at ``t_ns`` (K,) with camera poses ``T_w_c``
    (K, 4, 4) in map units, ``T_c_b`` the body in the camera, and the K - 1 intervals between them,
    preintegrated with zero bias (module docstring). ``v_w`` is metric."""
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(np.asarray(t_ns)[0])).astype(np.float64) * 1e-9
    T = np.asarray(T_w_c, dtype=np.float64).reshape(-1, 4, 4)
    Tcb = np.asarray(T_c_b, dtype=np.float64)
    K = T.shape[0]
    if K < 3 or len(pims) != K - 1:
        raise ValueError(f"need >= 3 keyframes and K - 1 intervals, got {K} and {len(pims)}")
    nan3, nan = np.full(3, np.nan), float("nan")

    def failed(reason: str, R: FloatArray) -> InertialInit:
        return InertialInit(
            R, nan3, np.full((K, 3), np.nan), nan3, nan3, nan, 0, nan, False, reason, nan, nan
        )

    s0, g0, v0 = linear_scale_gravity(t_s, T, Tcb, pims)
    R0 = gravity_rotation(g0) if np.linalg.norm(g0) > 0 else np.eye(3)
    if not (np.isfinite(s0) and s0 > 0.0):
        return failed(f"linear alignment: scale {s0:.4g} is not positive", R0)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(G(0), gtsam.Rot3(R0))
    values.insert(S(0), np.array([np.log(s0)]))
    for k in range(K):
        values.insert(V(k), v0[k])
    values.insert(B(0), gtsam.imuBias.ConstantBias())
    for k, pim in enumerate(pims):
        graph.add(scaled_imu_factor(pim, T[k], T[k + 1], Tcb, k, k + 1))
    bias_sigmas = np.array([config.prior_accel_bias_sigma] * 3 + [config.prior_gyro_bias_sigma] * 3)
    graph.add(
        gtsam.PriorFactorConstantBias(
            B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)
        )
    )
    # the rotation about gravity is unobservable: held at the guess (inertial_init)
    yaw = gtsam.noiseModel.Diagonal.Sigmas(np.array([TILT_SIGMA, TILT_SIGMA, YAW_SIGMA]))
    graph.add(gtsam.PriorFactorRot3(G(0), gtsam.Rot3(R0), yaw))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    try:
        est = opt.optimize()
    except RuntimeError as e:
        return failed(f"gtsam: {e}", R0)
    R_w_g = est.atRot3(G(0)).matrix()
    s = float(np.exp(est.atVector(S(0))[0]))
    bias = est.atConstantBias(B(0))
    ba, bg = np.asarray(bias.accelerometer()), np.asarray(bias.gyroscope())
    v = np.array([est.atVector(V(k)) for k in range(K)])
    err, its = float(graph.error(est)), int(opt.iterations())
    g_w = R_w_g @ np.array([0.0, 0.0, -config.gravity])
    tilt = tilt_sigma_deg(graph, est)
    s_sigma = log_scale_sigma(graph, est)
    reason = ""
    if not (np.all(np.isfinite(v)) and np.isfinite(s) and np.isfinite(err)):
        reason = "not finite"
    elif its >= max_iterations:
        reason = f"no convergence in {max_iterations} iterations"
    elif not s_sigma <= config.init_max_scale_sigma:
        reason = f"scale sigma {s_sigma:.4f} (relative) > {config.init_max_scale_sigma} (too little motion)"
    elif not tilt <= config.init_max_tilt_sigma_deg:
        reason = f"gravity tilt sigma {tilt:.3f} deg > {config.init_max_tilt_sigma_deg} (too little motion)"
    elif float(np.linalg.norm(ba)) > config.init_max_accel_bias:
        reason = f"accelerometer bias {np.linalg.norm(ba):.3f} m/s^2 > {config.init_max_accel_bias}"
    elif float(np.linalg.norm(bg)) > config.init_max_gyro_bias:
        reason = f"gyroscope bias {np.linalg.norm(bg):.4f} rad/s > {config.init_max_gyro_bias}"
    return InertialInit(R_w_g, g_w, v, ba, bg, err, its, tilt, not reason, reason or "ok", s, s_sigma)


def log_scale_sigma(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values) -> float:
    """The marginal sigma of log s (the scale's relative sigma); inf when gtsam cannot compute it."""
    try:
        cov = gtsam.Marginals(graph, est).marginalCovariance(S(0))
    except RuntimeError:
        return float("inf")
    return float(np.sqrt(max(float(cov[0, 0]), 0.0)))
