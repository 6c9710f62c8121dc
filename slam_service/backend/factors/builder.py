"""The factor kinds of one rig, with its noise models (notes 2.1, 6; errata 5).

An observation becomes, on a mono rig, a projection factor through the camera (distortion included); on
a stereo rig, a stereo factor on (u_left, u_right, v) when it has a right column with a positive
disparity (stereo, or RGB-D as virtual stereo), otherwise a projection factor of the rectified left
camera. All of them wrap the same isotropic pixel noise in the configured robust kernel.

``FactorBuilder.chi2`` evaluates the same residuals with numpy (our ``CameraModel``), vectorised over
observations, for the outlier test: chi2 = |e|^2 / sigma^2 of the whitened, un-robustified error.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.imu import (
    BiasAnchor,
    BiasPrior,
    ImuFactor,
    VelocityAnchor,
    VelocityPrior,
    imu_params,
)
from slam_service.backend.factors.kind import FactorError, FactorKind, pose_sigmas, robust
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.odometry import OdometryFactor
from slam_service.backend.factors.priors import (
    Anchor,
    DistanceMeasurement,
    LandmarkPrior,
    PointMeasurement,
    PoseMeasurement,
    PosePrior,
    ScalePrior,
)
from slam_service.backend.factors.projection import ProjectionFactor
from slam_service.backend.factors.stereo import StereoFactor
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel
from slam_service.messages import Rig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class FactorBuilder:
    """The kinds of factor of the graph for one rig, with calibrations and noise models built once."""

    def __init__(self, rig: Rig, config: BackendConfig, T_b_c: ArrayLike | None = None) -> None:
        if rig.kind not in ("mono", "stereo"):
            raise FactorError(f"Rig.kind must be 'mono' or 'stereo', got {rig.kind!r}")
        if not isinstance(rig.camera, CameraModel):
            raise FactorError(f"Rig.camera must be a CameraModel, got {type(rig.camera).__name__}")
        self.rig = rig
        self.config = config
        self.camera = rig.camera
        self.stereo = rig.kind == "stereo"
        s, kern, k = config.pixel_sigma, config.robust_kernel, config.robust_threshold
        # One pixel noise for every image measurement, robustified so that a mismatch pulls with a
        # bounded (Huber) or decaying (Cauchy) force until the chi2 test removes it.
        self.pixel_noise = robust(gtsam.noiseModel.Isotropic.Sigma(2, s), kern, k)
        self.stereo_pixel_noise = robust(gtsam.noiseModel.Isotropic.Sigma(3, s), kern, k)
        self.stereo_kind = (
            StereoFactor(rig.camera, rig.baseline, self.stereo_pixel_noise) if self.stereo else None
        )
        self.projection_kind = ProjectionFactor(rig.camera, self.pixel_noise)
        self.cal = self.projection_kind.cal
        self.pose_prior_kind = PosePrior()
        self.anchor_kind = Anchor()
        self.scale_prior_kind = ScalePrior()
        self.landmark_prior_kind = LandmarkPrior()
        # The other sensors' kinds need the camera's pose in the body (= IMU): given only by a rig that
        # opts in, so a visual-only backend builds exactly the kinds it did before.
        self.imu_kind = ImuFactor(T_b_c) if T_b_c is not None else None
        self.odometry_kind = OdometryFactor(T_b_c) if T_b_c is not None else None
        self.imu_params = imu_params(config.imu) if T_b_c is not None else None
        self.velocity_prior_kind, self.velocity_anchor_kind = VelocityPrior(), VelocityAnchor()
        self.bias_prior_kind, self.bias_anchor_kind = BiasPrior(), BiasAnchor()
        # The first keyframe is the world frame: its prior removes the 6 gauge freedoms.
        self.gauge_sigmas = pose_sigmas(config.gauge_sigma_rot, config.gauge_sigma_trans)
        # A keyframe that sees too few landmarks in the graph keeps its tracking guess, loosely, so the
        # system stays determinate.
        self.keyframe_prior_sigmas = pose_sigmas(
            config.keyframe_prior_sigma_rot, config.keyframe_prior_sigma_trans
        )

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

    def observation_kind(self, m: PixelObservation) -> FactorKind[PixelObservation]:
        """The kind of factor an observation gets (stereo when ``is_stereo``, else projection)."""
        if (
            self.stereo_kind is not None
            and math.isfinite(m.u_right)
            and m.u - m.u_right >= self.config.min_disparity_px
        ):
            return self.stereo_kind
        return self.projection_kind

    def observation(
        self, kf_id: int, landmark_id: int, u: float, v: float, u_right: float
    ) -> gtsam.NonlinearFactor:
        """The factor of one observation of L(landmark_id) in X(kf_id) (stereo when ``is_stereo``)."""
        m = PixelObservation(kf_id, landmark_id, u, v, u_right)
        return self.observation_kind(m).factor(m)

    # --- priors ------------------------------------------------------------------------------------------

    def pose_prior(self, kf_id: int, T_w_c: ArrayLike, sigmas: ArrayLike) -> gtsam.PriorFactorPose3:
        """A prior on X(kf_id) at T_w_c with the given 6 sigmas (rotation first)."""
        return self.pose_prior_kind.factor(PoseMeasurement(kf_id, T_w_c, sigmas))

    def scale_prior(self, kf_a: int, kf_b: int, distance: float, sigma: float) -> gtsam.RangeFactorPose3:
        """Mono: the distance between the centres of X(kf_a) and X(kf_b), which fixes the map's scale."""
        return self.scale_prior_kind.factor(DistanceMeasurement(kf_a, kf_b, distance, sigma))

    def landmark_prior(self, landmark_id: int, p_w: ArrayLike, sigma: float) -> gtsam.PriorFactorPoint3:
        """A weak prior on a new landmark's guess (see ``priors.LandmarkPrior``)."""
        return self.landmark_prior_kind.factor(PointMeasurement(landmark_id, p_w, sigma))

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
            if self.stereo_kind is not None:
                e2 = self.stereo_kind.squared_error(p_c, uv_a, ur, stereo)
            else:
                e2 = self.projection_kind.squared_error(p_c, uv_a)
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
