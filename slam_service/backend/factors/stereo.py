"""The stereo factor: one rectified stereo observation (u_left, u_right, v) of a landmark (notes 2.1).

``GenericStereoFactor3D`` with ``Cal3_S2Stereo``, 3 dof, on a rectified, distortion-free pair. RGB-D
uses it too, as virtual stereo: a depth d becomes u_right = u_left - fu b / d for a virtual baseline b,
so that depth is weighed in pixels like disparity (see ``messages.Rig``). Like the projection factor it
does not throw on cheirality.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray

from slam_service.backend.factors.kind import FactorError
from slam_service.backend.factors.observation import ImageObservationKind, PixelObservation
from slam_service.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class StereoFactor(ImageObservationKind):
    """(u_left, u_right, v) of L(j) in X(k) through the rectified pair of ``camera`` and ``baseline``."""

    def __init__(self, camera: CameraModel, baseline: float, noise: gtsam.noiseModel.Base) -> None:
        # gtsam's StereoCamera ignores skew and distortion: the pair must be rectified.
        if camera.distortion is not None or camera.skew != 0.0:
            raise FactorError("Rig.camera of a stereo rig must be rectified: no distortion and skew 0")
        if not (math.isfinite(baseline) and baseline > 0.0):
            raise FactorError(f"Rig.baseline must be > 0 for a stereo rig, got {baseline}")
        self.camera = camera
        self.baseline = baseline
        self.noise = noise
        self.cal = gtsam.Cal3_S2Stereo(camera.fu, camera.fv, 0.0, camera.cu, camera.cv, baseline)

    def factor(self, m: PixelObservation) -> gtsam.NoiseModelFactor:
        return gtsam.GenericStereoFactor3D(
            gtsam.StereoPoint2(m.u, m.u_right, m.v),
            self.noise,
            X(m.kf_id),
            L(m.landmark_id),
            self.cal,
            False,  # throwCheirality: a point behind the camera is handled by the backend
            False,
        )

    def squared_error(self, p_c: FloatArray, uv: FloatArray, ur: FloatArray, stereo: BoolArray) -> FloatArray:
        """|e|^2 [px^2] per observation through the rectified pinhole (as gtsam's StereoCamera): the
        (u, v) rows, plus the u_right row where ``stereo`` (elsewhere the observation is a projection
        factor of the rectified left camera). NaN where the point is not in front."""
        c = self.camera
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(p_c[..., 2] > 0.0, p_c[..., 2], np.nan)
            u_hat = c.fu * p_c[..., 0] / z + c.cu
            v_hat = c.fv * p_c[..., 1] / z + c.cv
            ur_hat = u_hat - c.fu * self.baseline / z
            e2 = (u_hat - uv[..., 0]) ** 2 + (v_hat - uv[..., 1]) ** 2
            return np.asarray(e2 + np.where(stereo, (ur_hat - np.where(stereo, ur, 0.0)) ** 2, 0.0))
