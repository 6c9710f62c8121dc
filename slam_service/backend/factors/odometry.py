"""The wheel-odometry factor kind: forward speed and yaw rate integrated between keyframes into a relative
pose with its covariance, a ``BetweenFactorPose3`` on the keyframes' camera poses (DESIGN.md, "Sensor
fusion"; notes 3.1, 3.1.1, 3.1.2, 4.2).

The odometry frame O (x forward, z up: the wheel base; ``T_b_o`` in the body) moves as a unicycle,
x' = v cos(theta), y' = v sin(theta), theta' = omega, in the plane of O at keyframe i. Each step of
``timed.step_weights`` (midpoint readings) is integrated exactly as an arc of constant v and omega. The
covariance is the first-order propagation of the notes (4.2, P' = F P F^T + ...), written over the
readings: J = d(x, y, theta)/d(readings) accumulates J' = F J + G dm/du step by step (a sample's noise
enters the two steps it borders), and Sigma = sigma_v^2 J_v J_v^T + sigma_omega^2 J_w J_w^T, with the
configured per-sample sigmas. What a unicycle does not measure (height, roll, pitch) is held by the
configured out-of-plane sigmas (flat ground).

The factor is on X(i), X(j) = T_w_c: the camera's relative motion is T_c_o dT T_o_c, and a perturbation
dT exp(xi) of the odometry is that motion times exp(Ad(T_c_o) xi), so Sigma_c = Ad Sigma Ad^T.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.kind import FactorError, FactorKind, FactorName
from slam_service.backend.factors.timed import step_weights
from slam_service.config import OdometryConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_adjoint, se3_inverse
from slam_service.messages import OdometrySample

FloatArray = NDArray[np.float64]

# Below this turn per step [rad] the arc's coefficients are their Taylor series (no 0 / 0).
_SMALL_TURN = 1e-4


def _arc(phi: float) -> tuple[float, float, float, float]:
    """(s1, s2, ds1, ds2): the step's displacement in its start heading is v h (s1, s2) for a turn phi,
    s1 = sin(phi) / phi, s2 = (1 - cos(phi)) / phi, and their derivatives in phi."""
    if abs(phi) < _SMALL_TURN:
        p2 = phi * phi
        return 1.0 - p2 / 6.0, phi / 2.0 - phi * p2 / 24.0, -phi / 3.0, 0.5 - p2 / 8.0
    s, c = np.sin(phi), np.cos(phi)
    return s / phi, (1.0 - c) / phi, (phi * c - s) / phi**2, (phi * s - (1.0 - c)) / phi**2


@dataclass(frozen=True)
class OdometryDelta:
    """The odometry frame's motion from keyframe i to j: planar (x, y, theta) in O_i with its covariance
    and the Jacobian in the readings (3, 2N) = [d/dv | d/domega]; ``T_oi_oj`` and its 6x6 covariance in
    gtsam's tangent (rotation first, right perturbation), the out-of-plane sigmas included."""

    planar: FloatArray
    planar_covariance: FloatArray
    jacobian: FloatArray
    T_oi_oj: FloatArray
    covariance: FloatArray


def integrate_odometry(
    samples: Sequence[OdometrySample], t_i_ns: int, t_j_ns: int, config: OdometryConfig
) -> OdometryDelta:
    """The unicycle's motion from t_i to t_j and its first-order covariance (module docstring). Like
    ``imu.preintegrate``, ``samples`` should start at or before t_i."""
    t = np.array([s.t_ns for s in samples], dtype=np.int64)
    dt, M = step_weights(t, t_i_ns, t_j_ns)
    v_s = M @ np.array([s.v for s in samples], dtype=np.float64)
    w_s = M @ np.array([s.omega for s in samples], dtype=np.float64)
    n = t.size
    x = np.zeros(3)
    J_v, J_w = np.zeros((3, n)), np.zeros((3, n))
    for h, v, w, m in zip(dt.tolist(), v_s.tolist(), w_s.tolist(), M, strict=True):
        s1, s2, ds1, ds2 = _arc(w * h)
        c, s = np.cos(x[2]), np.sin(x[2])
        dl = v * h * np.array([s1, s2])  # the step's displacement in its start heading
        d = np.array([c * dl[0] - s * dl[1], s * dl[0] + c * dl[1]])
        F = np.eye(3)
        F[:2, 2] = [-d[1], d[0]]  # a heading error swings the step's displacement
        g_v = np.array([h * (c * s1 - s * s2), h * (s * s1 + c * s2), 0.0])
        dl_w = v * h * h * np.array([ds1, ds2])
        g_w = np.array([c * dl_w[0] - s * dl_w[1], s * dl_w[0] + c * dl_w[1], h])
        J_v = F @ J_v + np.outer(g_v, m)
        J_w = F @ J_w + np.outer(g_w, m)
        x = x + np.array([d[0], d[1], w * h])
    P = config.sigma_v**2 * J_v @ J_v.T + config.sigma_omega**2 * J_w @ J_w.T
    c, s = np.cos(x[2]), np.sin(x[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = x[:2]
    # (x, y, theta) perturbed additively in O_i is T exp(xi) with xi_trans = R^T (dx, dy), xi_rot_z = dtheta
    A = np.zeros((6, 3))
    A[3:5, :2] = T[:2, :2].T
    A[2, 2] = 1.0
    C = A @ P @ A.T
    C[0, 0] = C[1, 1] = config.out_of_plane_sigma_rot**2
    C[5, 5] = config.out_of_plane_sigma_trans**2
    return OdometryDelta(x, P, np.concatenate([J_v, J_w], axis=1), T, C)


@dataclass(frozen=True)
class OdometryInterval:
    """The odometry between keyframes ``kf_i`` and ``kf_j`` (``integrate_odometry``)."""

    kf_i: int
    kf_j: int
    delta: OdometryDelta


class OdometryFactor(FactorKind[OdometryInterval]):
    """A BetweenFactorPose3 on X(i), X(j) with the odometry's motion moved to the camera."""

    tag: ClassVar[str] = "odom"

    def __init__(self, T_b_c: ArrayLike, T_b_o: ArrayLike | None = None) -> None:
        Ts = [np.asarray(T, dtype=np.float64) for T in (T_b_c, np.eye(4) if T_b_o is None else T_b_o)]
        for name, T in zip(("T_b_c", "T_b_o"), Ts, strict=True):
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise FactorError(f"{name} must be a finite 4x4 pose, got shape {T.shape}")
        self.T_c_o = se3_inverse(Ts[0]) @ Ts[1]
        self.T_o_c = se3_inverse(self.T_c_o)
        self.Ad_c_o = se3_adjoint(self.T_c_o)

    def name(self, m: OdometryInterval) -> FactorName:
        return (self.tag, m.kf_i, m.kf_j)

    def keys(self, m: OdometryInterval) -> tuple[int, ...]:
        return (X(m.kf_i), X(m.kf_j))

    def measured(self, m: OdometryInterval) -> tuple[FloatArray, FloatArray]:
        """(T_ci_cj, its 6x6 covariance): the odometry's motion seen from the camera."""
        C = self.Ad_c_o @ m.delta.covariance @ self.Ad_c_o.T
        return self.T_c_o @ m.delta.T_oi_oj @ self.T_o_c, 0.5 * (C + C.T)

    def factor(self, m: OdometryInterval) -> gtsam.BetweenFactorPose3:
        T, C = self.measured(m)
        return gtsam.BetweenFactorPose3(
            X(m.kf_i), X(m.kf_j), pose_to_gtsam(T), gtsam.noiseModel.Gaussian.Covariance(C)
        )
