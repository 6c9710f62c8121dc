"""Noise models and factor builders of the visual backend (issue 4, "Backend"; notes 2.1, 6; errata 5).

Variables are ``X(kf_id)`` (the pose ``T_w_c`` of a keyframe's left camera, a ``gtsam.Pose3``) and
``L(landmark_id)`` (a world point). An observation becomes

- mono rig: a projection factor through the rig's calibration, distortion included
  (``GenericProjectionFactorCal3DS2`` for radtan, ``...Cal3Fisheye`` for equidistant, ``...Cal3_S2``
  without distortion), residual (u, v), 2 dof;
- stereo rig: ``GenericStereoFactor3D`` on (u_left, u_right, v) with ``Cal3_S2Stereo``, 3 dof, when the
  observation has a right column with a positive disparity (stereo, or RGB-D as virtual stereo: see
  ``Rig``); otherwise a ``GenericProjectionFactorCal3_S2`` on (u, v) of the rectified left camera.

All of them wrap the same isotropic pixel noise in the configured robust kernel, and none throws on
cheirality: a point behind the camera gives a constant residual of 2 fx with zero Jacobians (gtsam's
``throwCheirality=False``), which the backend rejects before it reaches a solve (see ``smoother.py``).

``FactorBuilder.chi2`` evaluates the same residuals with numpy (our ``CameraModel``), vectorised over
observations, for the outlier test: chi2 = |e|^2 / sigma^2 of the whitened, un-robustified error.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import ArrayLike, NDArray

from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraError, CameraModel
from slam_service.geometry.gtsam_interop import pose_to_gtsam, to_gtsam_cal
from slam_service.messages import Rig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# gtsam.Symbol keeps 56 bits for the index under the character.
MAX_ID = (1 << 56) - 1


class FactorError(ValueError):
    """A rig or observation the factors cannot represent (the message names the field)."""


def _robust(base: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    if kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def pose_sigmas(sigma_rot: float, sigma_trans: float) -> FloatArray:
    """The 6 sigmas of a Pose3 prior in gtsam's tangent order (rotation first, then translation)."""
    return np.array([sigma_rot] * 3 + [sigma_trans] * 3, dtype=np.float64)


class FactorBuilder:
    """Calibrations and noise models built once per rig; one method per factor kind of the graph."""

    def __init__(self, rig: Rig, config: BackendConfig) -> None:
        if rig.kind not in ("mono", "stereo"):
            raise FactorError(f"Rig.kind must be 'mono' or 'stereo', got {rig.kind!r}")
        if not isinstance(rig.camera, CameraModel):
            raise FactorError(f"Rig.camera must be a CameraModel, got {type(rig.camera).__name__}")
        self.rig = rig
        self.config = config
        self.camera = rig.camera
        self.stereo = rig.kind == "stereo"
        if self.stereo:
            # A stereo factor is on a rectified pair: gtsam's StereoCamera ignores skew and distortion.
            if rig.camera.distortion is not None or rig.camera.skew != 0.0:
                raise FactorError("Rig.camera of a stereo rig must be rectified: no distortion and skew 0")
            if not (math.isfinite(rig.baseline) and rig.baseline > 0.0):
                raise FactorError(f"Rig.baseline must be > 0 for a stereo rig, got {rig.baseline}")
            c = rig.camera
            self.cal_stereo = gtsam.Cal3_S2Stereo(c.fu, c.fv, 0.0, c.cu, c.cv, rig.baseline)
        try:
            self.cal = to_gtsam_cal(self.camera)
        except CameraError as e:
            raise FactorError(f"Rig.camera.distortion: {e}") from e
        # The projection factor of the calibration in use (gtsam has one class per calibration).
        self._projection_factor: Callable[..., gtsam.NoiseModelFactor]
        if isinstance(self.cal, gtsam.Cal3DS2):
            self._projection_factor = gtsam.GenericProjectionFactorCal3DS2
        elif isinstance(self.cal, gtsam.Cal3Fisheye):
            self._projection_factor = gtsam.GenericProjectionFactorCal3Fisheye
        else:
            self._projection_factor = gtsam.GenericProjectionFactorCal3_S2

        s, kern, k = config.pixel_sigma, config.robust_kernel, config.robust_threshold
        # One pixel noise for every image measurement, robustified so that a mismatch pulls with a
        # bounded (Huber) or decaying (Cauchy) force until the chi2 test removes it.
        self.pixel_noise = _robust(gtsam.noiseModel.Isotropic.Sigma(2, s), kern, k)
        self.stereo_pixel_noise = _robust(gtsam.noiseModel.Isotropic.Sigma(3, s), kern, k)
        # The first keyframe is the world frame: this prior removes the 6 gauge freedoms.
        self.gauge_sigmas = pose_sigmas(config.gauge_sigma_rot, config.gauge_sigma_trans)
        self.gauge_noise = gtsam.noiseModel.Diagonal.Sigmas(self.gauge_sigmas)
        # A keyframe that sees too few landmarks in the graph keeps its tracking guess, loosely, so the
        # system stays determinate.
        self.keyframe_prior_sigmas = pose_sigmas(
            config.keyframe_prior_sigma_rot, config.keyframe_prior_sigma_trans
        )
        self.keyframe_prior_noise = gtsam.noiseModel.Diagonal.Sigmas(self.keyframe_prior_sigmas)

    # --- observations ------------------------------------------------------------------------------------

    def is_stereo(self, uv: ArrayLike, u_right: ArrayLike) -> BoolArray:
        """True where an observation is used as stereo: stereo rig, u_right finite, disparity large enough."""
        uv_a = np.asarray(uv, dtype=np.float64)
        ur = np.asarray(u_right, dtype=np.float64)
        if not self.stereo:
            return np.zeros(ur.shape, dtype=np.bool_)
        with np.errstate(invalid="ignore"):
            return np.asarray(
                np.isfinite(ur) & (uv_a[..., 0] - ur >= self.config.min_disparity_px), dtype=np.bool_
            )

    def observation(
        self, kf_id: int, landmark_id: int, u: float, v: float, u_right: float
    ) -> gtsam.NoiseModelFactor:
        """The factor of one observation of L(landmark_id) in X(kf_id) (stereo when ``is_stereo``)."""
        if self.stereo and math.isfinite(u_right) and u - u_right >= self.config.min_disparity_px:
            return gtsam.GenericStereoFactor3D(
                gtsam.StereoPoint2(u, u_right, v),
                self.stereo_pixel_noise,
                X(kf_id),
                L(landmark_id),
                self.cal_stereo,
                False,  # throwCheirality: a point behind the camera is handled by the backend
                False,
            )
        return self._projection_factor(
            np.array([u, v], dtype=np.float64),
            self.pixel_noise,
            X(kf_id),
            L(landmark_id),
            self.cal,
            False,
            False,
        )

    # --- priors ------------------------------------------------------------------------------------------

    def pose_prior(self, kf_id: int, T_w_c: ArrayLike, sigmas: ArrayLike) -> gtsam.PriorFactorPose3:
        """A prior on X(kf_id) at T_w_c with the given 6 sigmas (rotation first)."""
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=np.float64))
        return gtsam.PriorFactorPose3(X(kf_id), pose_to_gtsam(T_w_c), noise)

    def scale_prior(self, kf_a: int, kf_b: int, distance: float, sigma: float) -> gtsam.RangeFactorPose3:
        """Mono: the distance between the centres of X(kf_a) and X(kf_b), which fixes the map's scale."""
        return gtsam.RangeFactorPose3(
            X(kf_a), X(kf_b), float(distance), gtsam.noiseModel.Isotropic.Sigma(1, sigma)
        )

    def landmark_prior(self, landmark_id: int, p_w: ArrayLike, sigma: float) -> gtsam.PriorFactorPoint3:
        """A weak prior on a new landmark's guess: it keeps the depth of a low-parallax point determinate
        (gtsam's Cholesky stops on a near-singular landmark block otherwise) and barely moves the others."""
        return gtsam.PriorFactorPoint3(
            L(landmark_id), np.asarray(p_w, dtype=np.float64), gtsam.noiseModel.Isotropic.Sigma(3, sigma)
        )

    # --- residuals in numpy --------------------------------------------------------------------------------

    def chi2(
        self, T_w_c: ArrayLike, p_w: ArrayLike, uv: ArrayLike, u_right: ArrayLike
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(chi2, bound, depth) per observation: chi2 = |e|^2 / sigma^2 of the observation's factor residual
        at poses T_w_c (..., 4, 4) and points p_w (..., 3); bound is the configured chi2 bound of its dof;
        depth is z in the camera. chi2 is +inf where the point is not in front (errata 5)."""
        T = np.asarray(T_w_c, dtype=np.float64)
        p = np.asarray(p_w, dtype=np.float64)
        uv_a = np.asarray(uv, dtype=np.float64)
        ur = np.asarray(u_right, dtype=np.float64)
        R = T[..., :3, :3]
        p_c = np.einsum("...ji,...j->...i", R, p - T[..., :3, 3])  # R_c_w (p_w - p_w_c), errata 5
        depth = p_c[..., 2]
        stereo = self.is_stereo(uv_a, ur)
        with np.errstate(invalid="ignore", divide="ignore"):
            if self.stereo:
                # Rectified pinhole, as gtsam's StereoCamera (no skew, no distortion).
                z = np.where(depth > 0.0, depth, np.nan)
                u_hat = self.camera.fu * p_c[..., 0] / z + self.camera.cu
                v_hat = self.camera.fv * p_c[..., 1] / z + self.camera.cv
                ur_hat = u_hat - self.camera.fu * self.rig.baseline / z
                e2 = (u_hat - uv_a[..., 0]) ** 2 + (v_hat - uv_a[..., 1]) ** 2
                e2 = e2 + np.where(stereo, (ur_hat - np.where(stereo, ur, 0.0)) ** 2, 0.0)
            else:
                pixels, _valid = self.camera.project(p_c)
                e2 = np.sum((pixels - uv_a) ** 2, axis=-1)
            chi2 = e2 / self.config.pixel_sigma**2
        chi2 = np.where(np.isfinite(chi2) & (depth > 0.0), chi2, np.inf)
        bound = np.where(stereo, self.config.outlier_chi2_stereo, self.config.outlier_chi2_mono)
        return chi2, bound, depth

    def bearings_w(self, T_w_c: ArrayLike, uv: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Unit viewing rays (..., 3) of pixels in the world frame (notes 2.2) and their validity."""
        rays_c, ok = self.camera.unproject(uv)
        T = np.asarray(T_w_c, dtype=np.float64)
        return np.einsum("...ij,...j->...i", T[..., :3, :3], rays_c), ok


def max_parallax_deg(bearings_w: ArrayLike) -> float:
    """Largest angle [deg] between any two of (n, 3) unit rays (0 for fewer than two)."""
    b = np.asarray(bearings_w, dtype=np.float64).reshape(-1, 3)
    if b.shape[0] < 2:
        return 0.0
    cos = np.clip(b @ b.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos.min())))
