"""The monocular observer (``observer.py``): one camera, features and the grey image.

The tracker follows features from frame to frame by KLT on the grey image (``mono.MonoTracker``), so
the observation carries it; no feature has a depth. The camera is the sensor's own, distortion
included: the backend's projection factor models it (``messages.Rig`` of kind "mono").
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from slam_service.config import PipelineConfig
from slam_service.frontend.observer import Observer, SensorSetup, decode_image
from slam_service.frontend.tracker import FrameObservation
from slam_service.messages import Frame, Rig


class MonoObserver(Observer):
    """Frames of one camera: decode to grey, detect."""

    def __init__(
        self, setup: SensorSetup, config: PipelineConfig, stage_ms: dict[str, list[float]] | None = None
    ) -> None:
        super().__init__(setup, config, stage_ms)
        c = setup.cameras[0]
        self.camera = c
        self.T_c_c0 = np.eye(4)
        self.rig = Rig("mono", c)

    def observe(self, frame: Frame) -> FrameObservation:
        t0 = time.perf_counter()
        img = decode_image(frame.image.load(), cv2.IMREAD_COLOR, frame.image.name)
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        t0 = self._lap("decode", t0)
        feats = self.detector.detect(gray)
        self._lap("detect", t0)
        nan = np.full(len(feats), np.nan)
        return FrameObservation(
            frame.seq, frame.t_ns, feats, nan, nan.copy(), image=gray.astype(np.uint8, copy=False)
        )
