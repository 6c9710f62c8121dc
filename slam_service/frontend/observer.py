"""What every sensor's observer shares (DESIGN.md, Data flow): an observer builds its sensor's rig and
turns each ``Frame`` into the ``FrameObservation`` the tracker works on.

One observer per sensor: ``observe_mono.MonoObserver`` (grey image, features), ``observe_stereo`` (a
rectified pair, features matched left to right) and ``observe_rgbd`` (features with their depth, as
ORB-SLAM's virtual stereo). Each says which camera its observations are in (``camera``: the rectified left
camera for stereo, the distortion-free pinhole for RGB-D), where cam0 is in that camera's frame
(``T_c_c0``: poses are reported for cam0 as ``T_w_c0 = T_w_c T_c_c0``) and what the backend is told
about the cameras (``rig``).

``observe`` is a pure function of the frame (same frame, same observation, bit for bit), so the pipeline
may run it ahead of tracking in another thread or process. The time each stage took goes to
``stage_ms`` (decode, detect, and the sensor's own: stereo or depth).
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from slam_service.config import PipelineConfig
from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.tracker import FrameObservation
from slam_service.geometry.camera import CameraModel
from slam_service.messages import Frame, ImageRef, Rig

SensorMode = Literal["mono", "stereo", "rgbd"]


class ObserveError(ValueError):
    """A frame or setup an observer cannot use (the message names the frame and what is wrong)."""


@dataclass(frozen=True)
class SensorSetup:
    """The cameras of a run: cam0 (and cam1 for stereo) with their body extrinsics, depth settings
    (camera.yaml's ``depth_scale``, raw units per metre, and its ``depth_invalid`` raw values)."""

    mode: SensorMode
    cameras: tuple[CameraModel, ...]
    T_b_c: tuple[NDArray[np.float64], ...]
    depth_scale: float = 1000.0
    depth_invalid: tuple[float, ...] = (0.0,)


def decode_image(data: bytes, flags: int, name: str) -> NDArray:
    """An encoded image (PNG, JPEG, ...) decoded with OpenCV's ``flags``; ObserveError naming ``name``
    when the bytes are not an image or are too large for OpenCV."""
    buf = np.frombuffer(data, np.uint8)
    try:
        img = cv2.imdecode(buf, flags)
    except cv2.error as e:  # e.g. OPENCV_IO_MAX_IMAGE_PIXELS exceeded
        raise ObserveError(f"{name}: cannot decode image ({e.err})") from None
    if img is None:
        raise ObserveError(f"{name}: not a decodable image ({len(data)} bytes)")
    return img


def required_part(frame: Frame, part: ImageRef | None, what: str) -> ImageRef:
    """A frame's second image (``frame.right`` / ``frame.depth``); ObserveError naming the frame and
    ``what`` the sensor needs when it is missing."""
    if part is None:
        raise ObserveError(f"frame {frame.seq} ({frame.image.name}): {what}")
    return part


class Observer(ABC):
    """A sensor's observer (module docstring). Subclasses set ``camera``, ``T_c_c0`` and ``rig`` when
    they are made and implement ``observe``."""

    camera: CameraModel
    T_c_c0: NDArray[np.float64]
    rig: Rig

    def __init__(
        self, setup: SensorSetup, config: PipelineConfig, stage_ms: dict[str, list[float]] | None = None
    ) -> None:
        self.setup = setup
        self.config = config
        self.detector = FeatureDetector(config.features)
        self.stage_ms: dict[str, list[float]] = {} if stage_ms is None else stage_ms

    def _lap(self, stage: str, t0: float) -> float:
        """Record the time since ``t0`` as a run of ``stage``; returns now (the next stage's start)."""
        t1 = time.perf_counter()
        self.stage_ms.setdefault(stage, []).append((t1 - t0) * 1e3)
        return t1

    @abstractmethod
    def observe(self, frame: Frame) -> FrameObservation:
        """Decode a frame and measure its features (raises ObserveError for a frame it cannot use)."""
