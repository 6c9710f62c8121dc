"""The RGB-D observer (``observer.py``): a colour image and its registered depth image; each feature gets
its depth and ORB-SLAM's virtual stereo column (``rgbd.rgbd_measurements``).

Depth enters the backend as a virtual stereo measurement u_right = u - fu b / d, with the pixel noise
sigma_px on both columns, so that sigma_d = d^2 sqrt(2) sigma_px / (fu b). The virtual baseline
b = sqrt(2) sigma_px / (fu k) makes that the depth noise model sigma_d = k d^2
(``tracking.rgbd.depth_noise``). The stereo factor is distortion-free: the tracker and the backend work
on the camera's pinhole pixels, and a feature with a depth takes its pinhole pixel.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from slam_service.config import PipelineConfig
from slam_service.frontend.features import Features
from slam_service.frontend.observer import ObserveError, Observer, SensorSetup, decode_image, required_part
from slam_service.frontend.rgbd import DepthOptions, rgbd_measurements
from slam_service.frontend.tracker import FrameObservation
from slam_service.geometry.camera import CameraModel
from slam_service.messages import Frame, Rig


def virtual_baseline(fu: float, pixel_sigma: float, depth_noise: float) -> float:
    """The virtual stereo baseline [m] that weighs depth as sigma_d = depth_noise d^2 (module docstring)."""
    return float(np.sqrt(2.0) * pixel_sigma / (fu * depth_noise))


class RgbdObserver(Observer):
    """Frames of an RGB-D camera: decode both images, detect, read each feature's depth."""

    def __init__(
        self, setup: SensorSetup, config: PipelineConfig, stage_ms: dict[str, list[float]] | None = None
    ) -> None:
        super().__init__(setup, config, stage_ms)
        c = setup.cameras[0]
        self.sensor_camera = c
        tracking = config.tracking
        baseline = virtual_baseline(c.fu, config.backend.pixel_sigma, tracking.rgbd.depth_noise)
        self.depth_options = DepthOptions(
            depth_scale=setup.depth_scale,
            depth_invalid=setup.depth_invalid,
            virtual_baseline=baseline,
            max_depth=tracking.max_depth_m,
            min_depth=tracking.min_depth_m,
            reading=tracking.rgbd,
        )
        self.camera = CameraModel(c.width, c.height, c.fu, c.fv, c.cu, c.cv, c.skew, None)
        self.T_c_c0 = np.eye(4)
        self.rig = Rig("stereo", self.camera, baseline)

    def observe(self, frame: Frame) -> FrameObservation:
        depth_ref = required_part(frame, frame.depth, "RGB-D frame without a depth image")
        t0 = time.perf_counter()
        img = decode_image(frame.image.load(), cv2.IMREAD_COLOR, frame.image.name)
        depth_img = decode_image(depth_ref.load(), cv2.IMREAD_UNCHANGED, depth_ref.name)
        if depth_img.ndim != 2:
            raise ObserveError(
                f"{depth_ref.name}: depth image must have one channel, got shape {depth_img.shape}"
            )
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        t0 = self._lap("decode", t0)
        feats = self.detector.detect(gray)
        t0 = self._lap("detect", t0)
        m = rgbd_measurements(depth_img, feats.uv, self.sensor_camera, self.depth_options)
        uv = np.where(m.valid[:, None], m.uv_pinhole, feats.uv)  # identical without distortion
        feats = Features(uv, feats.size, feats.angle, feats.response, feats.octave, feats.descriptors)
        ij = np.clip(np.rint(feats.uv).astype(np.int64), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
        colour = img[ij[:, 1], ij[:, 0]]  # BGR, as OpenCV decodes
        self._lap("depth", t0)
        return FrameObservation(frame.seq, frame.t_ns, feats, m.depth, m.u_right, colour)
