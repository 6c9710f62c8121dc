"""The stereo kind: its numpy residual against gtsam's StereoCamera, and the rigs it refuses."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import FactorError
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.stereo import StereoFactor
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp

CAM = CameraModel(640, 480, 450.0, 452.0, 321.0, 239.0)
NOISE = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)


def test_squared_error_is_gtsams_residual() -> None:
    kind = StereoFactor(CAM, 0.12, NOISE)
    T = se3_exp(np.array([0.02, 0.1, -0.05, 0.4, 0.1, -0.3]))
    p_w = np.array([-0.5, 0.3, 4.0])
    m = PixelObservation(5, 6, 300.0, 250.0, 288.0)
    values = gtsam.Values()
    values.insert(X(5), pose_to_gtsam(T))
    values.insert(L(6), p_w)
    e = kind.factor(m).unwhitenedError(values)
    p_c = T[:3, :3].T @ (p_w - T[:3, 3])
    got = kind.squared_error(p_c, np.array([m.u, m.v]), np.array(m.u_right), np.array(True))
    assert float(got) == pytest.approx(float(e @ e), rel=1e-9)
    # Without a right column the rows are the rectified left camera's projection.
    e2 = (450.0 * p_c[0] / p_c[2] + 321.0 - m.u) ** 2 + (452.0 * p_c[1] / p_c[2] + 239.0 - m.v) ** 2
    mono = kind.squared_error(p_c, np.array([m.u, m.v]), np.array(math.nan), np.array(False))
    assert float(mono) == pytest.approx(e2, rel=1e-12)
    assert math.isnan(
        float(kind.squared_error(-p_c, np.array([m.u, m.v]), np.array(m.u_right), np.array(True)))
    )


@pytest.mark.parametrize(
    ("camera", "baseline", "match"),
    [
        (CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0, distortion=RadTan(0.1)), 0.1, "rectified"),
        (CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0, skew=0.5), 0.1, "rectified"),
        (CAM, -0.1, r"Rig\.baseline"),
        (CAM, math.inf, r"Rig\.baseline"),
    ],
)
def test_rigs_a_stereo_factor_cannot_take(camera: CameraModel, baseline: float, match: str) -> None:
    with pytest.raises(FactorError, match=match):
        StereoFactor(camera, baseline, NOISE)
