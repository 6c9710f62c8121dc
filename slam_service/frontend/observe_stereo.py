"""The stereo observer (``observer.py``): a calibrated pair, rectified, its left features matched in the
right image (notes 7.3: the depth of a rectified pair's match).

The pair is rectified once per frame (``stereo.stereo_rectify_from_body``), and the tracker and the
backend see the rectified left camera: distortion-free, the right camera at ``baseline`` along its x
axis. A pose in that frame converts back to cam0 through ``T_c_c0`` (= ``T_rect_c0``).

Matching is a configuration (``tracking.stereo.matcher``): ``descriptor`` detects the right image too
(ORB-SLAM's ComputeStereoMatches) and ``klt`` follows each left keypoint into the right image along its
row. With the descriptor matcher the right image is detected in a second thread while the left one is:
OpenCV releases the GIL, and each thread has its own detector, so no OpenCV object is shared.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import cv2

from slam_service.config import PipelineConfig
from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.observer import ObserveError, Observer, SensorSetup, decode_image, required_part
from slam_service.frontend.rectification import stereo_rectify_from_body
from slam_service.frontend.stereo import match_stereo, match_stereo_klt
from slam_service.frontend.tracker import FrameObservation
from slam_service.messages import Frame


class StereoObserver(Observer):
    """Frames of a stereo pair: decode, rectify, detect, match left to right."""

    def __init__(
        self, setup: SensorSetup, config: PipelineConfig, stage_ms: dict[str, list[float]] | None = None
    ) -> None:
        super().__init__(setup, config, stage_ms)
        if len(setup.cameras) < 2:
            raise ObserveError("stereo needs two cameras (cam0 and cam1)")
        self.stereo = stereo_rectify_from_body(
            setup.cameras[0], setup.T_b_c[0], setup.cameras[1], setup.T_b_c[1]
        )
        self.camera = self.stereo.camera
        self.T_c_c0 = self.stereo.T_rect_c0
        self.rig = self.stereo.to_stereo_rig()
        self._right: tuple[ThreadPoolExecutor, FeatureDetector] | None = None

    def _right_side(self) -> tuple[ThreadPoolExecutor, FeatureDetector]:
        """The right image's thread and detector (made at the first frame, kept for the observer's life)."""
        if self._right is None:
            self._right = (
                ThreadPoolExecutor(1, thread_name_prefix="detect-right"),
                FeatureDetector(self.detector.config),
            )
        return self._right

    def observe(self, frame: Frame) -> FrameObservation:
        right_ref = required_part(frame, frame.right, "stereo frame without a right image")
        t0 = time.perf_counter()
        left = decode_image(frame.image.load(), cv2.IMREAD_GRAYSCALE, frame.image.name)
        right = decode_image(right_ref.load(), cv2.IMREAD_GRAYSCALE, right_ref.name)
        t0 = self._lap("decode", t0)
        left, right = self.stereo.rectify(left, right)
        fu, baseline = self.stereo.camera.fu, self.stereo.baseline
        cfg = self.config.tracking.stereo
        if cfg.matcher == "klt":  # no detection in the right image
            feats = self.detector.detect(left)
            t0 = self._lap("detect", t0)
            m = match_stereo_klt(left, right, feats.uv, fu, baseline, cfg.klt)
        else:
            pool, right_detector = self._right_side()
            right_feats = pool.submit(right_detector.detect, right)
            feats = self.detector.detect(left)
            feats_r = right_feats.result()
            t0 = self._lap("detect", t0)
            m = match_stereo(
                left,
                right,
                feats,
                feats_r,
                fu,
                baseline,
                cfg.descriptor,
                scale_factor=self.config.features.orb_scale_factor,
            )
        self._lap("stereo", t0)
        return FrameObservation(frame.seq, frame.t_ns, feats, m.depth, m.u_right)
