"""The IMU factor kind: gtsam's ``CombinedImuFactor`` between consecutive keyframes, and the priors on a
keyframe's velocity and bias (DESIGN.md, "Sensor fusion"; notes 1.2, 1.3, 3.1.2).

Variables: ``X(k)`` stays the keyframe's camera pose ``T_w_c`` (as for every other kind), ``V(k)`` is the
velocity ``_W v_WB`` of the body (= IMU) origin in W and ``B(k)`` the IMU bias (gtsam's order:
accelerometer, then gyroscope). Gravity is along -z of W (DESIGN "Conventions") unless ``imu_params`` is
given gravity in W: the visual map's W is its first camera, and the initialisation's gravity enters the
factors as that vector (backend/inertial.py says why).

Why the preintegration stays in the body frame. gtsam can move the IMU to the camera
(``PreintegrationParams.setBodyPSensor``), but it then drops the lever arm's tangential acceleration
(angular acceleration x arm) and V(k) becomes the camera's velocity, which is not the velocity the IMU
integrates; on the simulator's quadrotor that is an error of centimetres per second. Instead the
measurements are preintegrated in B, the factor is gtsam's own ``CombinedImuFactor`` on body poses, and
a thin ``CustomFactor`` evaluates it at ``T_w_b = T_w_c T_c_b``: exact, with the Jacobian of a pose
chained through ``Ad(T_b_c)`` (a perturbation T_w_c exp(xi) is T_w_b exp(Ad(T_b_c) xi)). With
``T_b_c = I`` the plain gtsam factor is used.

Gravity as a variable (``gravity_key``): the map's W need not be gravity-aligned. The factor then also
constrains G = R_w_g, the rotation of a z-up gravity frame into W, and evaluates gtsam's factor in G:
``T_g_b = R_g_w T_w_c T_c_b``, ``v_g = R_g_w v_w``. With R_w_g exp(phi), T_g_b moves by the left
perturbation (-phi, 0), i.e. the right one Ad(T_b_g) (-phi, 0), and v_g by [v_g]x phi.

Integration (``timed``): the readings are linear between samples and each step uses its midpoint
reading; gtsam rotates the step's specific force with the attitude at the start of the step, so the
force is first turned to the step's mid attitude, ``exp(w dt / 2) f`` (both bias-corrected with the
preintegration's bias). That is second order in the step, like VINS-Mono's midpoint rule; gtsam's
noise propagation and bias Jacobians are unchanged (the rotation is a 1e-2 rad correction of f).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar, overload

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, V, X
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.kind import FactorError, FactorKind, FactorName
from slam_service.backend.factors.timed import step_weights
from slam_service.config import ImuConfig
from slam_service.geometry.gtsam_interop import pose_from_gtsam, pose_to_gtsam
from slam_service.geometry.lie import hat, se3_inverse, so3_exp
from slam_service.messages import ImuSample

FloatArray = NDArray[np.float64]

GRAVITY_KEY = G(0)  # R_w_g: the rotation of the z-up gravity frame into the map's W


def imu_params(config: ImuConfig, g_w: ArrayLike | None = None) -> gtsam.PreintegrationCombinedParams:
    """gtsam's preintegration parameters: gravity ``g_w`` in W [m/s^2] (None: W z up, ``MakeSharedU``),
    the configured continuous-time densities squared as covariances."""
    if g_w is None:
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(config.gravity)
    else:
        p = gtsam.PreintegrationCombinedParams(np.asarray(g_w, dtype=np.float64))
    I3 = np.eye(3)
    p.setAccelerometerCovariance(config.accel_noise_density**2 * I3)
    p.setGyroscopeCovariance(config.gyro_noise_density**2 * I3)
    p.setIntegrationCovariance(config.integration_sigma**2 * I3)
    p.setBiasAccCovariance(config.accel_random_walk**2 * I3)
    p.setBiasOmegaCovariance(config.gyro_random_walk**2 * I3)
    return p


def imu_params_no_bias_walk(config: ImuConfig) -> gtsam.PreintegrationParams:
    """The parameters of gtsam's plain ``ImuFactor`` (one bias for all intervals, as the initialisation
    estimates it): W z up, the white-noise densities of ``imu_params``."""
    p = gtsam.PreintegrationParams.MakeSharedU(config.gravity)
    I3 = np.eye(3)
    p.setAccelerometerCovariance(config.accel_noise_density**2 * I3)
    p.setGyroscopeCovariance(config.gyro_noise_density**2 * I3)
    p.setIntegrationCovariance(config.integration_sigma**2 * I3)
    return p


@overload
def preintegrate(  # type: ignore[overload-overlap]  # the combined params are plain params too
    samples: Sequence[ImuSample],
    t_i_ns: int,
    t_j_ns: int,
    params: gtsam.PreintegrationCombinedParams,
    bias: gtsam.imuBias.ConstantBias,
) -> gtsam.PreintegratedCombinedMeasurements: ...


@overload
def preintegrate(
    samples: Sequence[ImuSample],
    t_i_ns: int,
    t_j_ns: int,
    params: gtsam.PreintegrationParams,
    bias: gtsam.imuBias.ConstantBias,
) -> gtsam.PreintegratedImuMeasurements: ...


def preintegrate(
    samples: Sequence[ImuSample],
    t_i_ns: int,
    t_j_ns: int,
    params: gtsam.PreintegrationParams,
    bias: gtsam.imuBias.ConstantBias,
) -> gtsam.PreintegratedCombinedMeasurements | gtsam.PreintegratedImuMeasurements:
    """The IMU's motion from t_i to t_j, preintegrated in B with the bias estimate ``bias`` (module
    docstring). ``samples`` should start at or before t_i (the last sample of the previous interval) so
    that the reading at t_i is interpolated; a sample after t_j is used to interpolate at t_j, else the
    last reading is held. Plain ``PreintegrationParams`` give gtsam's ``PreintegratedImuMeasurements``."""
    t = np.array([s.t_ns for s in samples], dtype=np.int64)
    dt, M = step_weights(t, t_i_ns, t_j_ns)
    gyro = M @ np.array([s.gyro for s in samples], dtype=np.float64).reshape(-1, 3)
    accel = M @ np.array([s.accel for s in samples], dtype=np.float64).reshape(-1, 3)
    b_a, b_g = bias.accelerometer(), bias.gyroscope()
    # The specific force at the step's mid attitude (gtsam applies the start attitude to it).
    f_mid = np.einsum("sij,sj->si", so3_exp(0.5 * dt[:, None] * (gyro - b_g)), accel - b_a) + b_a
    pim: gtsam.PreintegratedCombinedMeasurements | gtsam.PreintegratedImuMeasurements = (
        gtsam.PreintegratedCombinedMeasurements(params, bias)
        if isinstance(params, gtsam.PreintegrationCombinedParams)
        else gtsam.PreintegratedImuMeasurements(params, bias)
    )
    for a, w, h in zip(f_mid, gyro, dt.tolist(), strict=True):
        if h > 0.0:
            pim.integrateMeasurement(a, w, h)
    return pim


def predict(
    pim: gtsam.PreintegratedCombinedMeasurements,
    T_w_c_i: ArrayLike,
    v_w_i: ArrayLike,
    bias: gtsam.imuBias.ConstantBias,
    T_b_c: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """(T_w_c_j, v_w_j): keyframe j's camera pose and body velocity predicted from keyframe i's by the
    preintegrated IMU with the bias estimate ``bias`` (the tracker's prior between keyframes)."""
    T_bc = np.asarray(T_b_c, dtype=np.float64)
    T_w_b_i = np.asarray(T_w_c_i, dtype=np.float64) @ se3_inverse(T_bc)
    state_i = gtsam.NavState(pose_to_gtsam(T_w_b_i), np.asarray(v_w_i, dtype=np.float64))
    state_j = pim.predict(state_i, bias)
    return pose_from_gtsam(state_j.pose()) @ T_bc, np.asarray(state_j.velocity(), dtype=np.float64)


@dataclass(frozen=True)
class ImuInterval:
    """The IMU between keyframes ``kf_i`` and ``kf_j``, preintegrated (``preintegrate``)."""

    kf_i: int
    kf_j: int
    pim: gtsam.PreintegratedCombinedMeasurements


class ImuFactor(FactorKind[ImuInterval]):
    """gtsam's CombinedImuFactor on X(i), V(i), X(j), V(j), B(i), B(j) (and the gravity rotation
    ``gravity_key``, if given), through the camera extrinsic."""

    tag: ClassVar[str] = "imu"

    def __init__(self, T_b_c: ArrayLike, gravity_key: int | None = None) -> None:
        self.gravity_key = gravity_key
        T = np.asarray(T_b_c, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise FactorError(f"T_b_c must be a finite 4x4 pose, got shape {T.shape}")
        self.T_b_c = T
        self.identity = bool(np.array_equal(T, np.eye(4)))
        self.T_c_b = pose_to_gtsam(se3_inverse(T))
        self.Ad_b_c = pose_to_gtsam(T).AdjointMap()  # d T_w_b / d T_w_c in gtsam's tangent

    def name(self, m: ImuInterval) -> FactorName:
        return (self.tag, m.kf_i, m.kf_j)

    def keys(self, m: ImuInterval) -> tuple[int, ...]:
        keys = (X(m.kf_i), V(m.kf_i), X(m.kf_j), V(m.kf_j), B(m.kf_i), B(m.kf_j))
        return keys if self.gravity_key is None else (*keys, self.gravity_key)

    def body_factor(self, m: ImuInterval) -> gtsam.CombinedImuFactor:
        """gtsam's factor with the same keys, on body poses T_w_b."""
        x_i, v_i, x_j, v_j, b_i, b_j = self.keys(m)[:6]
        return gtsam.CombinedImuFactor(x_i, v_i, x_j, v_j, b_i, b_j, m.pim)

    def factor(self, m: ImuInterval) -> gtsam.NonlinearFactor:
        inner = self.body_factor(m)
        if self.gravity_key is not None:
            return self._gravity_factor(m, inner)
        if self.identity:
            return inner
        T_c_b, Ad = self.T_c_b, self.Ad_b_c
        x_i, v_i, x_j, v_j, b_i, b_j = self.keys(m)

        def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
            args = (
                values.atPose3(x_i).compose(T_c_b),
                values.atVector(v_i),
                values.atPose3(x_j).compose(T_c_b),
                values.atVector(v_j),
                values.atConstantBias(b_i),
                values.atConstantBias(b_j),
            )
            if H is None:
                return np.asarray(inner.evaluateError(*args), dtype=np.float64)
            # gtsam fills column-major (Fortran-ordered) arrays in place
            Hs = [np.zeros((15, d), order="F") for d in (6, 3, 6, 3, 6, 6)]
            e = np.asarray(inner.evaluateError(*args, *Hs), dtype=np.float64)
            H[0], H[2] = Hs[0] @ Ad, Hs[2] @ Ad
            H[1], H[3], H[4], H[5] = Hs[1], Hs[3], Hs[4], Hs[5]
            return e

        return gtsam.CustomFactor(inner.noiseModel(), list(self.keys(m)), error)

    def _gravity_factor(self, m: ImuInterval, inner: gtsam.CombinedImuFactor) -> gtsam.NonlinearFactor:
        """The factor in the gravity frame G, with G = R_w_g a variable (module docstring)."""
        T_c_b, Ad = self.T_c_b, self.Ad_b_c
        x_i, v_i, x_j, v_j, b_i, b_j, g = self.keys(m)

        def error(_: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
            R_g_w = values.atRot3(g).inverse()
            Rgw, T_g_w = R_g_w.matrix(), gtsam.Pose3(R_g_w, np.zeros(3))
            Ti = T_g_w.compose(values.atPose3(x_i).compose(T_c_b))
            Tj = T_g_w.compose(values.atPose3(x_j).compose(T_c_b))
            vi, vj = Rgw @ values.atVector(v_i), Rgw @ values.atVector(v_j)
            args = (Ti, vi, Tj, vj, values.atConstantBias(b_i), values.atConstantBias(b_j))
            if H is None:
                return np.asarray(inner.evaluateError(*args), dtype=np.float64)
            Hs = [np.zeros((15, d), order="F") for d in (6, 3, 6, 3, 6, 6)]
            e = np.asarray(inner.evaluateError(*args, *Hs), dtype=np.float64)
            H[0], H[2] = Hs[0] @ Ad, Hs[2] @ Ad
            H[1], H[3], H[4], H[5] = Hs[1] @ Rgw, Hs[3] @ Rgw, Hs[4], Hs[5]
            H[6] = (
                -Hs[0] @ Ti.inverse().AdjointMap()[:, :3]
                + Hs[1] @ hat(vi)
                - Hs[2] @ Tj.inverse().AdjointMap()[:, :3]
                + Hs[3] @ hat(vj)
            )
            return e

        return gtsam.CustomFactor(inner.noiseModel(), list(self.keys(m)), error)


# --- priors on a keyframe's velocity and bias --------------------------------------------------------


@dataclass(frozen=True)
class VelocityMeasurement:
    """Keyframe ``kf_id``'s body velocity ``v_w`` [m/s] with an isotropic sigma."""

    kf_id: int
    v_w: ArrayLike
    sigma: float


@dataclass(frozen=True)
class BiasMeasurement:
    """Keyframe ``kf_id``'s IMU bias: accelerometer [m/s^2] and gyroscope [rad/s], with their sigmas."""

    kf_id: int
    accel: ArrayLike
    gyro: ArrayLike
    sigma_accel: float
    sigma_gyro: float


class VelocityPrior(FactorKind[VelocityMeasurement]):
    """A prior on V(kf_id): the first keyframe's (weak), since no image measures a velocity."""

    tag: ClassVar[str] = "vprior"

    def name(self, m: VelocityMeasurement) -> FactorName:
        return (self.tag, m.kf_id, 0)

    def keys(self, m: VelocityMeasurement) -> tuple[int, ...]:
        return (V(m.kf_id),)

    def factor(self, m: VelocityMeasurement) -> gtsam.PriorFactorVector:
        noise = gtsam.noiseModel.Isotropic.Sigma(3, float(m.sigma))
        return gtsam.PriorFactorVector(V(m.kf_id), np.asarray(m.v_w, dtype=np.float64), noise)


class BiasPrior(FactorKind[BiasMeasurement]):
    """A prior on B(kf_id): the first keyframe's, about zero with the bias's spread."""

    tag: ClassVar[str] = "bprior"

    def name(self, m: BiasMeasurement) -> FactorName:
        return (self.tag, m.kf_id, 0)

    def keys(self, m: BiasMeasurement) -> tuple[int, ...]:
        return (B(m.kf_id),)

    def factor(self, m: BiasMeasurement) -> gtsam.PriorFactorConstantBias:
        sigmas = np.array([m.sigma_accel] * 3 + [m.sigma_gyro] * 3, dtype=np.float64)
        bias = gtsam.imuBias.ConstantBias(
            np.asarray(m.accel, dtype=np.float64), np.asarray(m.gyro, dtype=np.float64)
        )
        return gtsam.PriorFactorConstantBias(B(m.kf_id), bias, gtsam.noiseModel.Diagonal.Sigmas(sigmas))


class VelocityAnchor(VelocityPrior):
    """The velocity prior that holds the window's oldest keyframe at its estimate."""

    tag: ClassVar[str] = "vanchor"


class BiasAnchor(BiasPrior):
    """The bias prior that holds the window's oldest keyframe at its estimate."""

    tag: ClassVar[str] = "banchor"


@dataclass(frozen=True)
class GravityMeasurement:
    """R_w_g with a sigma [rad] on its two tilts and one on the rotation about gravity (unobservable)."""

    R_w_g: ArrayLike
    sigma_tilt: float
    sigma_yaw: float


class GravityPrior(FactorKind[GravityMeasurement]):
    """A prior on G = R_w_g: the initialisation's gravity, and the gauge of the rotation about it."""

    tag: ClassVar[str] = "gprior"

    def name(self, m: GravityMeasurement) -> FactorName:
        return (self.tag, 0, 0)

    def keys(self, m: GravityMeasurement) -> tuple[int, ...]:
        return (GRAVITY_KEY,)

    def factor(self, m: GravityMeasurement) -> gtsam.PriorFactorRot3:
        # gtsam's error is Logmap(R0^-1 R): x, y tilt G's z axis, z turns about it
        sigmas = np.array([m.sigma_tilt, m.sigma_tilt, m.sigma_yaw], dtype=np.float64)
        R = gtsam.Rot3(np.asarray(m.R_w_g, dtype=np.float64))
        return gtsam.PriorFactorRot3(GRAVITY_KEY, R, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
