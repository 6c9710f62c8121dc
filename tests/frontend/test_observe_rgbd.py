"""The RGB-D observer (frontend/observe_rgbd.py): a rendered colour and depth image of a plane through
the observer, against the plane's depth along each feature's ray; the virtual baseline's noise model."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slam_service.config import PipelineConfig
from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.observe_rgbd import RgbdObserver, virtual_baseline
from slam_service.frontend.observer import ObserveError, SensorSetup
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.messages import Frame
from slam_service.sim.render import CameraRenderer
from tests.frontend.scenes import frame, plane_depth, plane_world, png

CAM = CameraModel(320, 240, 260.0, 258.0, 158.0, 121.0, distortion=RadTan(-0.05, 0.01))


def _setup(scale: float = 5000.0) -> SensorSetup:
    return SensorSetup("rgbd", (CAM,), (np.eye(4),), depth_scale=scale, depth_invalid=(0.0, 65535.0))


def test_features_take_the_plane_depth_the_pinhole_pixel_and_the_virtual_column() -> None:
    centre = np.array([0.2, 0.0, 2.5])
    world, normal = plane_world(np.random.default_rng(3), centre, 30.0, colour_lo=(0.1, 0.3, 0.2))
    view = CameraRenderer(CAM).render(world, np.eye(4), colour=True, depth=True)
    assert view.depth is not None
    raw = np.rint(view.depth * 5000.0).astype(np.uint16)  # TUM's 16-bit depth, 5000 per metre
    cfg = PipelineConfig()
    obs = RgbdObserver(_setup(), cfg)
    o = obs.observe(frame(2, view.image, depth=raw))
    ok = np.isfinite(o.depth)
    assert ok.sum() > 150
    # the truth: the plane along the ray of each feature's pinhole pixel (the camera without distortion)
    pin = obs.camera
    assert pin.distortion is None and (pin.fu, pin.fv, pin.cu, pin.cv) == (CAM.fu, CAM.fv, CAM.cu, CAM.cv)
    uv = o.features.uv[ok]
    rays = np.column_stack([(uv[:, 0] - pin.cu) / pin.fu, (uv[:, 1] - pin.cv) / pin.fv, np.ones(len(uv))])
    rel = np.abs(o.depth[ok] / plane_depth(rays, centre, normal) - 1.0)
    assert np.median(rel) < 0.005 and np.mean(rel > 0.02) < 0.02
    # the pinhole pixel's ray, through the distorted camera, lands where the feature was detected
    detected = FeatureDetector(cfg.features).detect(cv2.cvtColor(view.image, cv2.COLOR_BGR2GRAY))
    raw_uv, _valid = CAM.project(rays)
    np.testing.assert_allclose(raw_uv, detected.uv[ok], atol=1e-6)
    np.testing.assert_array_equal(o.features.uv[~ok], detected.uv[~ok])
    b = obs.rig.baseline
    np.testing.assert_allclose(o.u_right[ok], uv[:, 0] - pin.fu * b / o.depth[ok], rtol=0, atol=1e-9)
    assert np.all(np.isnan(o.u_right[~ok]))
    # colours are the BGR image at the (rounded, clipped) feature pixels
    ij = np.clip(np.rint(o.features.uv).astype(int), 0, [319, 239])
    assert o.colour is not None
    np.testing.assert_array_equal(o.colour, view.image[ij[:, 1], ij[:, 0]])
    assert sorted(obs.stage_ms) == ["decode", "depth", "detect"]


def test_the_virtual_baseline_weighs_depth_by_the_noise_model() -> None:
    """sigma_d of d = fu b / (u - u_r), both columns with pixel noise sigma, is d^2 sqrt(2) sigma / (fu b):
    with the observer's baseline that is depth_noise d^2, checked by propagating the noise numerically."""
    cfg = PipelineConfig.model_validate(
        {"backend": {"pixel_sigma": 1.5}, "tracking": {"rgbd": {"depth_noise": 0.01}}}
    )
    obs = RgbdObserver(_setup(), cfg)
    b = obs.rig.baseline
    assert b == virtual_baseline(CAM.fu, 1.5, 0.01)
    assert obs.rig.kind == "stereo" and obs.rig.camera is obs.camera and obs.camera.distortion is None
    for d in (0.8, 2.0, 4.0):
        disp = CAM.fu * b / d
        h = 1e-6  # d(d)/d(disparity) by central differences, each column independent
        dd = (CAM.fu * b / (disp - h) - CAM.fu * b / (disp + h)) / (2 * h)
        sigma_d = abs(dd) * math.sqrt(2.0) * 1.5
        assert sigma_d == pytest.approx(0.01 * d * d, rel=1e-6)


def test_frames_without_a_usable_depth_image_are_refused() -> None:
    obs = RgbdObserver(_setup(), PipelineConfig())
    img = np.zeros((240, 320, 3), np.uint8)
    with pytest.raises(ObserveError, match=r"frame 1 \(rgb/1\.png\): RGB-D frame without a depth image"):
        obs.observe(Frame(1, 1, png("rgb/1.png", img)))
    with pytest.raises(ObserveError, match=r"depth/1\.png: depth image must have one channel, got shape"):
        obs.observe(Frame(1, 1, png("rgb/1.png", img), depth=png("depth/1.png", img)))
