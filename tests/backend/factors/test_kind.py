"""Every factor kind against the interface: its keys are the gtsam factor's keys, its name is unique."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import FactorBuilder, FactorKind, pose_sigmas
from slam_service.backend.factors.kind import robust
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.priors import DistanceMeasurement, PointMeasurement, PoseMeasurement
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.messages import Rig

CAM = CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0)


def _kinds_and_measurements() -> list[tuple[FactorKind, object, tuple[int, ...]]]:
    stereo = FactorBuilder(Rig("stereo", CAM, 0.1), BackendConfig())
    mono = FactorBuilder(
        Rig("mono", CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0, distortion=RadTan(0.1))),
        BackendConfig(),
    )
    obs = PixelObservation(3, 7, 300.0, 200.0, 290.0)
    return [
        (stereo.stereo_kind, obs, (X(3), L(7))),  # type: ignore[list-item]
        (mono.projection_kind, PixelObservation(3, 7, 300.0, 200.0, math.nan), (X(3), L(7))),
        (stereo.pose_prior_kind, PoseMeasurement(4, np.eye(4), pose_sigmas(0.1, 0.2)), (X(4),)),
        (stereo.anchor_kind, PoseMeasurement(4, np.eye(4), pose_sigmas(0.1, 0.2)), (X(4),)),
        (stereo.scale_prior_kind, DistanceMeasurement(1, 2, 0.5, 0.01), (X(1), X(2))),
        (stereo.landmark_prior_kind, PointMeasurement(9, np.zeros(3), 1.0), (L(9),)),
    ]


@pytest.mark.parametrize("i", range(6))
def test_keys_are_the_gtsam_factors_keys(i: int) -> None:
    kind, m, expected = _kinds_and_measurements()[i]
    assert kind.keys(m) == expected
    assert list(kind.factor(m).keys()) == list(expected)


def test_names_tell_the_kinds_apart() -> None:
    names = [kind.name(m) for kind, m, _ in _kinds_and_measurements()]
    # Both image kinds name an observation ("obs", kf, landmark): a landmark has one factor per keyframe.
    assert names[0] == names[1] == ("obs", 3, 7)
    assert len(set(names[1:])) == len(names) - 1
    assert {n[0] for n in names} == {"obs", "prior", "anchor", "range", "lmprior"}


@pytest.mark.parametrize(
    ("kernel", "expected"), [("huber", gtsam.noiseModel.Robust), ("none", gtsam.noiseModel.Isotropic)]
)
def test_robust_wraps_the_base_noise(kernel: str, expected: type) -> None:
    base = gtsam.noiseModel.Isotropic.Sigma(2, 1.5)
    assert isinstance(robust(base, kernel, 1.0), expected)
    np.testing.assert_array_equal(pose_sigmas(0.1, 0.2), [0.1, 0.1, 0.1, 0.2, 0.2, 0.2])
