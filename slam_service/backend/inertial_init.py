"""Inertial-only initialisation: gravity, velocities and one IMU bias with the visual trajectory fixed
(DESIGN.md, "Sensor fusion"; ORB-SLAM3's ``InitializeIMU``, stereo: the scale is known).

A small gtsam Levenberg-Marquardt problem. Variables: ``G``, the rotation ``R_w_g`` of a gravity-aligned
frame G (z up) into the map's W; ``V(k)`` every keyframe's body velocity in W; ``B(0)`` one bias for the
whole span (its random walk over a few seconds is below what the span can resolve). Factors: gtsam's
``ImuFactor`` of each interval evaluated at the fixed body poses and velocities taken into G,
``T_g_b = R_g_w T_w_b``, ``v_g = R_g_w v_w``; a prior on the bias about zero (as ORB-SLAM3, which would
otherwise trade accelerometer bias for a tilt of gravity while the body barely rotates); and a tight
prior on the rotation about gravity, which no measurement sees (ORB-SLAM3 updates R_w_g in two
directions only).

Why it can fail: while the body barely rotates, an accelerometer bias and a tilt of gravity explain the
same readings, and the tilt is then only as good as the bias prior (a bias b reads as a tilt of b / |g|
rad; the rendered V1_02 rests for its first seconds). The estimate is accepted only once the tilt's
marginal sigma is below ``init_max_tilt_sigma_deg``: the window refines gravity (it is a variable there,
with this estimate as its prior), but a bias taken for a tilt would bend the first keyframes.

The first guesses: velocities from the visual positions (central differences), gravity from the
velocity changes the IMU does not explain, as ORB-SLAM3 (``dirG -= R_w_b_i dv_ij``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, V
from numpy.typing import ArrayLike, NDArray

from slam_service.config import ImuConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import hat, so3_exp

FloatArray = NDArray[np.float64]

# The rotation about gravity is unobservable: held at its guess, 1e-6 rad; the two tilts are free.
YAW_SIGMA = 1e-6
TILT_SIGMA = 1e3


@dataclass(frozen=True)
class InertialInit:
    """The initialisation's estimate: R_w_g (gravity g_w = R_w_g (0, 0, -|g|)), each keyframe's body
    velocity v_w (K, 3), the bias (accelerometer, gyroscope), LM's final error and whether it passed;
    mono (``inertial_scale``): the scale s that takes the map's units to metres and its relative sigma."""

    R_w_g: FloatArray
    g_w: FloatArray
    v_w: FloatArray
    accel_bias: FloatArray
    gyro_bias: FloatArray
    error: float
    iterations: int
    tilt_sigma_deg: float
    ok: bool
    reason: str
    scale: float = 1.0
    scale_sigma: float = 0.0


def gravity_rotation(dir_g_w: ArrayLike) -> FloatArray:
    """R_w_g that takes G's down (0, 0, -1) to the unit direction ``dir_g_w`` of gravity in W."""
    d = np.asarray(dir_g_w, dtype=np.float64)
    d = d / np.linalg.norm(d)
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(down, d)
    s, c = float(np.linalg.norm(axis)), float(down @ d)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return so3_exp(axis / s * np.arctan2(s, c))


def gravity_imu_factor(
    pim: gtsam.PreintegratedImuMeasurements, T_w_b_i: FloatArray, T_w_b_j: FloatArray, i: int, j: int
) -> gtsam.CustomFactor:
    """gtsam's ImuFactor of interval i -> j on (G, V(i), V(j), B(0)) at fixed body poses (module docstring).

    With R_w_g exp(phi), R_g_w becomes exp(-phi) R_g_w: T_g_b moves by the left perturbation (-phi, 0),
    which is the right perturbation Ad(T_b_g) (-phi, 0) of gtsam's tangent, and v_g by [v_g]x phi."""
    inner = gtsam.ImuFactor(0, 1, 2, 3, 4, pim)
    Pi, Pj = pose_to_gtsam(T_w_b_i), pose_to_gtsam(T_w_b_j)
    keys = [G(0), V(i), V(j), B(0)]

    def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
        R_g_w = values.atRot3(G(0)).inverse()
        Rgw = R_g_w.matrix()
        Tg = gtsam.Pose3(R_g_w, np.zeros(3))
        Ti, Tj = Tg.compose(Pi), Tg.compose(Pj)
        vi, vj = Rgw @ values.atVector(V(i)), Rgw @ values.atVector(V(j))
        bias = values.atConstantBias(B(0))
        if H is None:
            return np.asarray(inner.evaluateError(Ti, vi, Tj, vj, bias), dtype=np.float64)
        Hs = [np.zeros((9, d), order="F") for d in (6, 3, 6, 3, 6)]
        e = np.asarray(inner.evaluateError(Ti, vi, Tj, vj, bias, *Hs), dtype=np.float64)
        dTi = -Ti.inverse().AdjointMap()[:, :3]
        dTj = -Tj.inverse().AdjointMap()[:, :3]
        H[0] = Hs[0] @ dTi + Hs[1] @ hat(vi) + Hs[2] @ dTj + Hs[3] @ hat(vj)
        H[1], H[2], H[3] = Hs[1] @ Rgw, Hs[3] @ Rgw, Hs[4]
        return e

    return gtsam.CustomFactor(inner.noiseModel(), keys, error)


def first_guess(
    t_s: FloatArray, T_w_b: FloatArray, pims: Sequence[gtsam.PreintegratedImuMeasurements]
) -> tuple[FloatArray, FloatArray]:
    """(v_w (K, 3), R_w_g): velocities by central differences of the body positions, and gravity's
    direction from the velocity change the IMU does not explain (module docstring)."""
    p = T_w_b[:, :3, 3]
    v = (
        np.gradient(p, t_s, axis=0)
        if len(t_s) > 2
        else np.repeat(((p[-1] - p[0]) / (t_s[-1] - t_s[0]))[None], 2, 0)
    )
    # v_j - v_i = g dt_ij + R_w_b_i dv_ij: summed, g T = (v_K - v_0) - sum R_i dv_ij.
    dv = sum((T_w_b[k, :3, :3] @ np.asarray(pims[k].deltaVij()) for k in range(len(pims))), np.zeros(3))
    g_dir = (v[-1] - v[0]) - dv
    return v, gravity_rotation(g_dir)


def initialise_inertial(
    t_ns: ArrayLike,
    T_w_b: ArrayLike,
    pims: Sequence[gtsam.PreintegratedImuMeasurements],
    config: ImuConfig,
    max_iterations: int = 100,
) -> InertialInit:
    """The inertial-only estimate over keyframes at ``t_ns`` (K,) with fixed body poses ``T_w_b`` (K, 4, 4)
    and the K - 1 intervals between them, preintegrated with zero bias (module docstring)."""
    t_s = (np.asarray(t_ns, dtype=np.int64) - int(np.asarray(t_ns)[0])).astype(np.float64) * 1e-9
    T = np.asarray(T_w_b, dtype=np.float64).reshape(-1, 4, 4)
    K = T.shape[0]
    if K < 3 or len(pims) != K - 1:
        raise ValueError(f"need >= 3 keyframes and K - 1 intervals, got {K} and {len(pims)}")
    v0, R0 = first_guess(t_s, T, pims)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(G(0), gtsam.Rot3(R0))
    for k in range(K):
        values.insert(V(k), v0[k])
    values.insert(B(0), gtsam.imuBias.ConstantBias())
    for k, pim in enumerate(pims):
        graph.add(gravity_imu_factor(pim, T[k], T[k + 1], k, k + 1))
    bias_sigmas = np.array([config.prior_accel_bias_sigma] * 3 + [config.prior_gyro_bias_sigma] * 3)
    graph.add(
        gtsam.PriorFactorConstantBias(
            B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(bias_sigmas)
        )
    )
    # gtsam's Rot3 prior error is Logmap(R0^-1 R): its z is the rotation about G's z, i.e. about gravity.
    yaw = gtsam.noiseModel.Diagonal.Sigmas(np.array([TILT_SIGMA, TILT_SIGMA, YAW_SIGMA]))
    graph.add(gtsam.PriorFactorRot3(G(0), gtsam.Rot3(R0), yaw))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    try:
        est = opt.optimize()
    except RuntimeError as e:
        n = np.full(3, np.nan)
        nan = float("nan")
        return InertialInit(R0, n, np.full((K, 3), np.nan), n, n, nan, 0, nan, False, f"gtsam: {e}")
    R_w_g = est.atRot3(G(0)).matrix()
    bias = est.atConstantBias(B(0))
    ba, bg = np.asarray(bias.accelerometer()), np.asarray(bias.gyroscope())
    v = np.array([est.atVector(V(k)) for k in range(K)])
    err, its = float(graph.error(est)), int(opt.iterations())
    g_w = R_w_g @ np.array([0.0, 0.0, -config.gravity])
    tilt = tilt_sigma_deg(graph, est)
    reason = ""
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(R_w_g)) and np.isfinite(err)):
        reason = "not finite"
    elif its >= max_iterations:
        reason = f"no convergence in {max_iterations} iterations"
    elif not tilt <= config.init_max_tilt_sigma_deg:
        reason = f"gravity tilt sigma {tilt:.3f} deg > {config.init_max_tilt_sigma_deg} (too little motion)"
    elif float(np.linalg.norm(ba)) > config.init_max_accel_bias:
        reason = f"accelerometer bias {np.linalg.norm(ba):.3f} m/s^2 > {config.init_max_accel_bias}"
    elif float(np.linalg.norm(bg)) > config.init_max_gyro_bias:
        reason = f"gyroscope bias {np.linalg.norm(bg):.4f} rad/s > {config.init_max_gyro_bias}"
    return InertialInit(R_w_g, g_w, v, ba, bg, err, its, tilt, not reason, reason or "ok")


def tilt_sigma_deg(graph: gtsam.NonlinearFactorGraph, est: gtsam.Values) -> float:
    """The larger marginal sigma [deg] of the two tilts of gravity (x and y of G's tangent; z is the
    rotation about gravity); inf when gtsam cannot compute the marginals."""
    try:
        cov = gtsam.Marginals(graph, est).marginalCovariance(G(0))
    except RuntimeError:
        return float("inf")
    return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:2, :2]).max(), 0.0))))
