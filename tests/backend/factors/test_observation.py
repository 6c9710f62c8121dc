"""Image observations: projection and stereo factors of one observation are the same graph entry."""

from __future__ import annotations

import math

import gtsam
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.projection import ProjectionFactor
from slam_service.backend.factors.stereo import StereoFactor
from slam_service.geometry.camera import CameraModel

CAM = CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0)


def test_both_image_kinds_name_one_observation_alike() -> None:
    projection = ProjectionFactor(CAM, gtsam.noiseModel.Isotropic.Sigma(2, 1.0))
    stereo = StereoFactor(CAM, 0.1, gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
    m = PixelObservation(kf_id=11, landmark_id=2**40, u=300.0, v=200.0, u_right=280.0)
    assert projection.name(m) == stereo.name(m) == ("obs", 11, 2**40)
    assert projection.keys(m) == stereo.keys(m) == (X(11), L(2**40))
    for kind in (projection, stereo):
        assert list(kind.factor(m).keys()) == [X(11), L(2**40)]
    other = PixelObservation(kf_id=12, landmark_id=2**40, u=300.0, v=200.0, u_right=math.nan)
    assert projection.name(other) != projection.name(m)
