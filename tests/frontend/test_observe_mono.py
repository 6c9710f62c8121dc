"""The monocular observer (frontend/observe_mono.py)."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.config import DetectorConfig, PipelineConfig
from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.observe_mono import MonoObserver
from slam_service.frontend.observer import ObserveError, SensorSetup
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.messages import Frame, ImageRef
from slam_service.sim.render import CameraRenderer
from tests.frontend.scenes import frame, plane_world

CAM = CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0, distortion=RadTan(-0.1, 0.01, 1e-4, -2e-4))


def test_the_observation_is_the_grey_image_and_its_features_without_depth() -> None:
    world, _n = plane_world(
        np.random.default_rng(1), np.array([0.0, 0.0, 3.0]), 20.0, colour_lo=(0.1, 0.3, 0.2)
    )
    bgr = CameraRenderer(CAM).render(world, np.eye(4), colour=True).image
    cfg = PipelineConfig.model_validate({"features": {"max_features": 400}})
    obs = MonoObserver(SensorSetup("mono", (CAM,), (np.eye(4),)), cfg).observe(frame(4, bgr))
    # oracle: OpenCV's grey conversion (ITU-R 601 weights) and a detector of its own
    grey = np.rint(bgr.astype(np.float64) @ [0.114, 0.587, 0.299]).astype(np.uint8)
    assert obs.image is not None and obs.image.dtype == np.uint8
    assert np.abs(obs.image.astype(int) - grey).max() <= 1
    want = FeatureDetector(DetectorConfig(max_features=400)).detect(obs.image)
    np.testing.assert_array_equal(obs.features.uv, want.uv)
    np.testing.assert_array_equal(obs.features.descriptors, want.descriptors)
    assert 100 < len(obs.features) <= 400
    assert obs.seq == 4 and obs.t_ns == 4_000_000
    assert np.all(np.isnan(obs.depth)) and np.all(np.isnan(obs.u_right)) and obs.colour is None


def test_the_rig_is_the_camera_with_its_distortion() -> None:
    obs = MonoObserver(SensorSetup("mono", (CAM,), (np.eye(4),)), PipelineConfig())
    assert obs.camera is CAM and obs.rig.camera is CAM
    assert obs.rig.kind == "mono" and obs.rig.baseline == 0.0
    np.testing.assert_array_equal(obs.T_c_c0, np.eye(4))


def test_a_frame_that_is_not_an_image_is_refused_by_name() -> None:
    obs = MonoObserver(SensorSetup("mono", (CAM,), (np.eye(4),)), PipelineConfig())
    with pytest.raises(ObserveError, match=r"cam0/7\.png: not a decodable image"):
        obs.observe(Frame(7, 7, ImageRef("cam0/7.png", lambda: b"\x89PNG broken")))
