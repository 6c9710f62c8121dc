"""The stereo observer (frontend/observe_stereo.py): a rendered pair through the observer against the
ray-plane depth of each left feature, for both matchers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slam_service.config import PipelineConfig
from slam_service.frontend.observe_stereo import StereoObserver
from slam_service.frontend.observer import ObserveError, SensorSetup
from slam_service.frontend.rectification import stereo_rectify_from_body
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse
from slam_service.messages import Frame
from slam_service.sim.render import CameraRenderer
from tests.frontend.scenes import euroc_camera, frame, plane_depth, plane_world, png

PINHOLE = CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0)
T_B_C1 = np.array([[1.0, 0, 0, 0.12], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


def _depth_errors(obs: StereoObserver, setup: SensorSetup, matcher: str) -> np.ndarray:
    """Relative depth errors of the matched left features of a rendered slanted plane, observed through
    ``obs``; the truth is the plane met by each feature's ray (rectified pixel -> cam0 ray)."""
    centre = np.array([0.0, 0.0, 3.0])
    world, normal = plane_world(np.random.default_rng(8), centre, 25.0)
    T_c0_c1 = se3_inverse(setup.T_b_c[0]) @ setup.T_b_c[1]
    left = CameraRenderer(setup.cameras[0]).render(world, np.eye(4)).image
    right = CameraRenderer(setup.cameras[1]).render(world, T_c0_c1).image
    o = obs.observe(frame(3, left, right=right))
    ok = np.isfinite(o.depth)
    assert np.array_equal(ok, np.isfinite(o.u_right)) and ok.sum() > 100, (matcher, ok.sum())
    uv = o.features.uv[ok]
    rays_rect = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(obs.camera.K).T
    rays_c0 = rays_rect @ obs.T_c_c0[:3, :3]  # rectified rays in cam0 (T_c_c0 = T_rect_c0)
    z_c0 = plane_depth(rays_c0, centre, normal)
    z_rect = (rays_c0 * (z_c0 / rays_c0[:, 2])[:, None] @ obs.T_c_c0[:3, :3].T)[:, 2]
    # the backend's stereo measurement agrees with the depth: u_right = u - fu b / z
    np.testing.assert_allclose(o.u_right[ok], uv[:, 0] - obs.camera.fu * obs.rig.baseline / o.depth[ok])
    return np.asarray(np.abs(o.depth[ok] / z_rect - 1.0))


@pytest.mark.parametrize("matcher", ["descriptor", "klt"])
def test_an_ideal_pair_measures_the_plane(matcher: str) -> None:
    setup = SensorSetup("stereo", (PINHOLE, PINHOLE), (np.eye(4), T_B_C1))
    cfg = PipelineConfig.model_validate({"tracking": {"stereo": {"matcher": matcher}}})
    obs = StereoObserver(setup, cfg)
    rel = _depth_errors(obs, setup, matcher)
    assert np.median(rel) < 0.02 and np.mean(rel > 0.05) < 0.05
    assert obs.rig.kind == "stereo" and obs.rig.baseline == pytest.approx(0.12)
    assert sorted(obs.stage_ms) == ["decode", "detect", "stereo"]


@pytest.mark.shared_data
@pytest.mark.parametrize("matcher", ["descriptor", "klt"])
def test_a_rendered_euroc_pair_is_rectified_and_measures_the_plane(shared_data: Path, matcher: str) -> None:
    cam0, T_b_c0 = euroc_camera(shared_data / "euroc_v102" / "cam0" / "sensor.yaml")
    cam1, T_b_c1 = euroc_camera(shared_data / "euroc_v102" / "cam1" / "sensor.yaml")
    setup = SensorSetup("stereo", (cam0, cam1), (T_b_c0, T_b_c1))
    cfg = PipelineConfig.model_validate({"tracking": {"stereo": {"matcher": matcher}}})
    obs = StereoObserver(setup, cfg)
    rs = stereo_rectify_from_body(cam0, T_b_c0, cam1, T_b_c1)
    assert obs.camera == rs.camera and obs.camera.distortion is None
    np.testing.assert_array_equal(obs.T_c_c0, rs.T_rect_c0)
    assert obs.rig == rs.to_stereo_rig()
    rel = _depth_errors(obs, setup, matcher)
    assert np.median(rel) < 0.02 and np.mean(rel > 0.05) < 0.05


def test_the_stereo_setup_and_frames_are_checked() -> None:
    with pytest.raises(ObserveError, match=r"stereo needs two cameras \(cam0 and cam1\)"):
        StereoObserver(SensorSetup("stereo", (PINHOLE,), (np.eye(4),)), PipelineConfig())
    obs = StereoObserver(SensorSetup("stereo", (PINHOLE, PINHOLE), (np.eye(4), T_B_C1)), PipelineConfig())
    img = np.zeros((240, 320), np.uint8)
    with pytest.raises(ObserveError, match=r"frame 5 \(cam0/5\.png\): stereo frame without a right image"):
        obs.observe(Frame(5, 5, png("cam0/5.png", img)))
