"""The projection kind: its numpy residual against gtsam's, for every calibration gtsam has."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import FactorError
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.projection import ProjectionFactor
from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp

NOISE = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)


@pytest.mark.parametrize(
    ("distortion", "factor_type"),
    [
        (RadTan(-0.2, 0.05, 0.001, -0.001), gtsam.GenericProjectionFactorCal3DS2),
        (Equidistant(0.01, -0.003, 0.0005, -0.0001), gtsam.GenericProjectionFactorCal3Fisheye),
        (None, gtsam.GenericProjectionFactorCal3_S2),
    ],
)
def test_squared_error_is_gtsams_residual(distortion: RadTan | Equidistant | None, factor_type: type) -> None:
    camera = CameraModel(640, 480, 460.0, 455.0, 318.0, 242.0, distortion=distortion)
    kind = ProjectionFactor(camera, NOISE)
    T = se3_exp(np.array([0.05, -0.1, 0.02, 0.3, -0.2, 0.1]))
    p_w = np.array([0.8, -0.4, 5.0])
    m = PixelObservation(1, 2, 330.0, 251.0, math.nan)
    f = kind.factor(m)
    assert isinstance(f, factor_type)
    values = gtsam.Values()
    values.insert(X(1), pose_to_gtsam(T))
    values.insert(L(2), p_w)
    e = f.unwhitenedError(values)
    p_c = T[:3, :3].T @ (p_w - T[:3, 3])
    assert kind.squared_error(p_c, np.array([m.u, m.v])) == pytest.approx(float(e @ e), rel=1e-9)


def test_a_calibration_gtsam_lacks_is_named() -> None:
    camera = CameraModel(640, 480, 460.0, 455.0, 318.0, 242.0, distortion=RadTan(0.1, 0.0, 0.0, 0.0, 0.01))
    with pytest.raises(FactorError, match=r"Rig\.camera\.distortion.*k3"):
        ProjectionFactor(camera, NOISE)
