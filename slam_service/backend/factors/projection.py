"""The projection factor: one image observation (u, v) of a landmark through the camera (notes 2.1).

gtsam has one projection factor class per calibration: ``GenericProjectionFactorCal3DS2`` for radtan,
``...Cal3Fisheye`` for equidistant, ``...Cal3_S2`` without distortion; residual (u, v), 2 dof. It does
not throw on cheirality: a point behind the camera gives a constant residual of 2 fx with zero
Jacobians (``throwCheirality=False``), which the backend rejects before it reaches a solve.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray

from slam_service.backend.factors.kind import FactorError
from slam_service.backend.factors.observation import ImageObservationKind, PixelObservation
from slam_service.geometry.camera import CameraError, CameraModel
from slam_service.geometry.gtsam_interop import to_gtsam_cal

FloatArray = NDArray[np.float64]


class ProjectionFactor(ImageObservationKind):
    """(u, v) of L(j) in X(k) through the camera's calibration, distortion included."""

    def __init__(self, camera: CameraModel, noise: gtsam.noiseModel.Base) -> None:
        self.camera = camera
        self.noise = noise
        try:
            self.cal = to_gtsam_cal(camera)
        except CameraError as e:
            raise FactorError(f"Rig.camera.distortion: {e}") from e
        self._make: Callable[..., gtsam.NoiseModelFactor]
        if isinstance(self.cal, gtsam.Cal3DS2):
            self._make = gtsam.GenericProjectionFactorCal3DS2
        elif isinstance(self.cal, gtsam.Cal3Fisheye):
            self._make = gtsam.GenericProjectionFactorCal3Fisheye
        else:
            self._make = gtsam.GenericProjectionFactorCal3_S2

    def factor(self, m: PixelObservation) -> gtsam.NoiseModelFactor:
        return self._make(
            np.array([m.u, m.v], dtype=np.float64),
            self.noise,
            X(m.kf_id),
            L(m.landmark_id),
            self.cal,
            False,  # throwCheirality: a point behind the camera is handled by the backend
            False,
        )

    def squared_error(self, p_c: FloatArray, uv: FloatArray) -> FloatArray:
        """|(u, v) - project(p_c)|^2 [px^2] per observation (NaN where the point does not project)."""
        pixels, _valid = self.camera.project(p_c)
        return np.asarray(np.sum((pixels - uv) ** 2, axis=-1), dtype=np.float64)
