"""The SLAM pipeline: the only place that wires the frontend to the backend (DESIGN.md, Data flow).

    frame -> decode -> detect -> depth (stereo match | RGB-D lookup) -> tracker.track
          -> keyframe? backend.add_keyframe -> tracker.apply_update
          -> the pipeline records each tracked frame relative to its reference keyframe, so that
             backend corrections of keyframes move the frames that were tracked from them.

Stereo runs on the rectified pair: the tracker and the backend see the rectified left camera, and poses
are converted back to the left camera (cam0) when they are written (``T_w_c0 = T_w_rect T_rect_c0``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from slam_service.backend.bundle_adjustment import BundleAdjustmentResult, bundle_adjust
from slam_service.backend.smoother import VisualBackend
from slam_service.config import PipelineConfig
from slam_service.frontend.features import FeatureDetector, Features
from slam_service.frontend.mono import MonoTracker
from slam_service.frontend.rgbd import DepthOptions, rgbd_measurements
from slam_service.frontend.stereo import (
    RectifiedStereo,
    StereoKltOptions,
    StereoMatchOptions,
    match_stereo,
    match_stereo_klt,
    stereo_rectify_from_body,
)
from slam_service.frontend.tracker import FrameObservation, Tracker, TrackingResult
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_covariance_through
from slam_service.messages import Frame, Rig, Trajectory

SensorMode = Literal["mono", "stereo", "rgbd"]


class PipelineError(ValueError):
    """A frame or setup the pipeline cannot use (the message names the frame and what is wrong)."""


@dataclass(frozen=True)
class SensorSetup:
    """The cameras of a run: cam0 (and cam1 for stereo) with their body extrinsics, depth settings."""

    mode: SensorMode
    cameras: tuple[CameraModel, ...]
    T_b_c: tuple[NDArray[np.float64], ...]
    depth_scale: float = 1000.0
    depth_invalid: tuple[float, ...] = (0.0,)


@dataclass
class FrameRecord:
    """A tracked frame: its timestamp, reference keyframe and pose relative to it."""

    seq: int
    t_ns: int
    ref_kf_id: int
    T_kf_c: NDArray[np.float64]
    state: str


@dataclass
class PipelineStats:
    """Counters and per-stage timings [ms] of a run."""

    frames_in: int = 0
    frames_tracked: int = 0
    losses: int = 0
    segments: int = 0
    keyframes: int = 0
    stage_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    backend_status: dict[str, int] = field(default_factory=lambda: defaultdict(int))


def _decode(data: bytes, flags: int, name: str) -> NDArray:
    buf = np.frombuffer(data, np.uint8)
    try:
        img = cv2.imdecode(buf, flags)
    except cv2.error as e:  # e.g. OPENCV_IO_MAX_IMAGE_PIXELS exceeded
        raise PipelineError(f"{name}: cannot decode image ({e.err})") from None
    if img is None:
        raise PipelineError(f"{name}: not a decodable image ({len(data)} bytes)")
    return img


class SlamPipeline:
    """Runs frames through the frontend and backend; holds the trajectory and the map."""

    def __init__(self, setup: SensorSetup, config: PipelineConfig | None = None) -> None:
        self.setup = setup
        self.config = config or PipelineConfig()
        cfg = self.config
        self.detector = FeatureDetector(cfg.features)
        self.stereo: RectifiedStereo | None = None
        self.stereo_klt: StereoKltOptions | None = None
        self.T_rect_c0 = np.eye(4)
        if setup.mode == "stereo":
            if len(setup.cameras) < 2:
                raise PipelineError("stereo needs two cameras (cam0 and cam1)")
            self.stereo = stereo_rectify_from_body(
                setup.cameras[0], setup.T_b_c[0], setup.cameras[1], setup.T_b_c[1]
            )
            self.camera = self.stereo.camera
            self.T_rect_c0 = self.stereo.T_rect_c0
            rig = self.stereo.to_stereo_rig()
            self.stereo_options = StereoMatchOptions(scale_factor=cfg.features.orb_scale_factor)
            w = cfg.tracking.stereo_klt_window_px | 1  # an odd window
            self.stereo_klt = StereoKltOptions(window=w) if cfg.tracking.stereo_matcher == "klt" else None
        elif setup.mode == "rgbd":
            c = setup.cameras[0]
            # Depth d enters the backend as a virtual stereo column u_right = u - fu b / d with the pixel
            # noise sigma_px on both columns, so sigma_d = d^2 sqrt(2) sigma_px / (fu b). Choosing
            # b = sqrt(2) sigma_px / (fu k) makes that the depth noise model sigma_d = k d^2.
            baseline = float(np.sqrt(2.0) * cfg.backend.pixel_sigma / (c.fu * cfg.rgbd_depth_noise))
            self.depth_options = DepthOptions(
                depth_scale=setup.depth_scale,
                depth_invalid=setup.depth_invalid,
                virtual_baseline=baseline,
                max_depth=cfg.tracking.max_depth_m,
                min_depth=cfg.tracking.min_depth_m,
            )
            # the virtual stereo measurement is distortion-free: the tracker works on pinhole pixels
            self.camera = CameraModel(c.width, c.height, c.fu, c.fv, c.cu, c.cv, c.skew, None)
            rig = Rig("stereo", self.camera, baseline)
        else:
            self.camera = setup.cameras[0]
            rig = Rig("mono", self.camera)
        self.rig = rig
        binary = cfg.features.name != "sift" and cfg.features.descriptor != "sift"
        self.tracker: Tracker = (
            MonoTracker(self.camera, cfg.tracking, binary=binary, pixel_sigma=cfg.backend.pixel_sigma)
            if setup.mode == "mono"
            else Tracker(self.camera, cfg.tracking, binary=binary, pixel_sigma=cfg.backend.pixel_sigma)
        )
        self.backend = VisualBackend(rig, cfg.backend)
        self.records: list[FrameRecord] = []
        self.stats = PipelineStats()
        self._right: tuple[ThreadPoolExecutor, FeatureDetector] | None = None  # stereo: see _right_side

    # --- per frame ----------------------------------------------------------------------------------

    def _right_side(self) -> tuple[ThreadPoolExecutor, FeatureDetector]:
        """The stereo observer's second thread and its detector (created at the first stereo frame, kept
        for the pipeline's life). Measured on EuRoC with a core free: observe() 49 -> 35 ms a frame; in
        full runs, where the tracking process holds the other core most of the time, 19.1 / 24.4 / 23.2
        fps against 21.0 / 21.6 / 19.3 fps without it (three interleaved pairs, a noisy machine),
        trajectories identical."""
        if self._right is None:  # its own detector: no OpenCV object is shared between the threads
            self._right = (
                ThreadPoolExecutor(1, thread_name_prefix="detect-right"),
                FeatureDetector(self.detector.config),
            )
        return self._right

    def _timed(self, stage: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.stats.stage_ms[stage].append((t1 - t0) * 1e3)
        return t1

    def observe(self, frame: Frame) -> FrameObservation:
        """Decode a frame and measure its features (detect + depth)."""
        t0 = time.perf_counter()
        colour = None
        if self.setup.mode == "mono":
            img = _decode(frame.image.load(), cv2.IMREAD_COLOR, frame.image.name)
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
            t0 = self._timed("decode", t0)
            feats = self.detector.detect(gray)
            self._timed("detect", t0)
            nan = np.full(len(feats), np.nan)
            # mono tracks features from frame to frame by KLT on the grey image
            return FrameObservation(
                frame.seq, frame.t_ns, feats, nan, nan.copy(), image=gray.astype(np.uint8, copy=False)
            )
        if self.setup.mode == "stereo":
            if frame.right is None:
                raise PipelineError(
                    f"frame {frame.seq} ({frame.image.name}): stereo frame without a right image"
                )
            left = _decode(frame.image.load(), cv2.IMREAD_GRAYSCALE, frame.image.name)
            right = _decode(frame.right.load(), cv2.IMREAD_GRAYSCALE, frame.right.name)
            assert self.stereo is not None
            t0 = self._timed("decode", t0)
            left, right = self.stereo.rectify(left, right)
            if self.stereo_klt is not None:  # no detection in the right image
                feats = self.detector.detect(left)
                t0 = self._timed("detect", t0)
                sm = match_stereo_klt(
                    left, right, feats.uv, self.stereo.camera.fu, self.stereo.baseline, self.stereo_klt
                )
            else:
                # the right image's features in a second thread: OpenCV releases the GIL, and the
                # two detections are independent (each its own detector, so no shared OpenCV object)
                pool, right_detector = self._right_side()
                right_feats = pool.submit(right_detector.detect, right)
                feats = self.detector.detect(left)
                feats_r = right_feats.result()
                t0 = self._timed("detect", t0)
                sm = match_stereo(
                    left,
                    right,
                    feats,
                    feats_r,
                    self.stereo.camera.fu,
                    self.stereo.baseline,
                    self.stereo_options,
                )
            depth, u_right = sm.depth, sm.u_right
            t0 = self._timed("stereo", t0)
            return FrameObservation(frame.seq, frame.t_ns, feats, depth, u_right)
        if frame.depth is None:
            raise PipelineError(f"frame {frame.seq} ({frame.image.name}): RGB-D frame without a depth image")
        img = _decode(frame.image.load(), cv2.IMREAD_COLOR, frame.image.name)
        depth_img = _decode(frame.depth.load(), cv2.IMREAD_UNCHANGED, frame.depth.name)
        if depth_img.ndim != 2:
            raise PipelineError(
                f"{frame.depth.name}: depth image must have one channel, got shape {depth_img.shape}"
            )
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        t0 = self._timed("decode", t0)
        feats = self.detector.detect(gray)
        t0 = self._timed("detect", t0)
        m = rgbd_measurements(depth_img, feats.uv, self.setup.cameras[0], self.depth_options)
        # pinhole pixels replace the raw ones (identical without distortion)
        uv = np.where(m.valid[:, None], m.uv_pinhole, feats.uv)
        feats = Features(uv, feats.size, feats.angle, feats.response, feats.octave, feats.descriptors)
        ij = np.clip(np.rint(feats.uv).astype(np.int64), 0, [gray.shape[1] - 1, gray.shape[0] - 1])
        colour = img[ij[:, 1], ij[:, 0]]
        self._timed("depth", t0)
        return FrameObservation(frame.seq, frame.t_ns, feats, m.depth, m.u_right, colour)

    def process(self, frame: Frame) -> TrackingResult:
        """Observe and track one frame (``observe`` then ``track``)."""
        return self.track(self.observe(frame))

    def track(self, obs: FrameObservation) -> TrackingResult:
        """Track an observed frame and, when it becomes a keyframe, run the backend on it.

        ``observe`` is a pure function of the frame, so a caller may run it ahead in another thread
        (OpenCV releases the GIL) while this runs; the results are the same, in the same order."""
        self.stats.frames_in += 1
        t0 = time.perf_counter()
        res = self.tracker.track(obs)
        t0 = self._timed("track", t0)
        if res.keyframe is not None:
            for msg in (*res.earlier_keyframes, res.keyframe):
                update = self.backend.add_keyframe(msg)
                self.stats.backend_status[update.status] += 1
                self.tracker.apply_update(update)
                self.stats.keyframes += 1
            self._timed("backend", t0)
        for seq, t_ns, kf_id, T_kf_c in res.recovered_frames:
            self.stats.frames_tracked += 1
            self.records.append(FrameRecord(seq, t_ns, kf_id, T_kf_c.copy(), "ok"))
        if res.state != "lost":
            self.stats.frames_tracked += 1
            self.records.append(FrameRecord(res.seq, res.t_ns, res.ref_kf_id, res.T_kf_c.copy(), res.state))
        self.stats.losses = self.tracker.losses
        self.stats.segments = self.tracker.segments
        return res

    def covariance_c0(self, res: TrackingResult) -> NDArray[np.float64] | None:
        """The covariance of a tracked frame's T_w_c0 (left camera; rx ry rz tx ty tz, right perturbation as
        gtsam's Pose3), from the tracker's covariance of the rectified / pinhole camera's pose: with
        T_w_c0 = T_w_c T_c_c0, a perturbation T_w_c exp(xi) is T_w_c0 exp(Ad(T_c0_c) xi)."""
        if res.covariance is None:
            return None
        return se3_covariance_through(res.covariance, self.T_rect_c0)

    # --- results ------------------------------------------------------------------------------------

    def keyframe_trajectory(self) -> Trajectory:
        """Keyframe poses T_w_c0 (left camera) in time order."""
        kfs = sorted(self.tracker.map.keyframes.values(), key=lambda k: k.t_ns)
        if not kfs:
            return Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
        return Trajectory(np.array([k.t_ns for k in kfs]), np.stack([k.T_w_c @ self.T_rect_c0 for k in kfs]))

    def trajectory(self) -> Trajectory:
        """Every tracked frame, T_w_c0 = T_w_kf T_kf_c (T_rect_c0), with the latest keyframe estimates."""
        kfs = self.tracker.map.keyframes
        t, poses = [], []
        for r in sorted(self.records, key=lambda r: r.t_ns):
            kf = kfs.get(r.ref_kf_id)
            if kf is None:
                continue
            t.append(r.t_ns)
            poses.append(kf.T_w_c @ r.T_kf_c @ self.T_rect_c0)
        if not t:
            return Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
        return Trajectory(np.array(t), np.stack(poses))

    def landmarks(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.uint8]]:
        """Alive landmarks: ids, positions in W (the world of the rectified / pinhole left camera), colours."""
        m = self.tracker.map
        ids = m.ids_alive()
        return ids, m.p_w[ids].copy(), m.colour[ids].copy()

    def final_bundle_adjustment(self) -> BundleAdjustmentResult:
        """Global BA over all keyframes and landmarks; the map takes its result."""
        # the backend's own problem: every keyframe and admitted landmark, with its factors and priors
        result = bundle_adjust(self.backend.map_problem(), self.rig, self.config.backend)
        m = self.tracker.map
        for kf_id, T in zip(result.kf_ids.tolist(), result.T_w_c, strict=True):
            m.keyframes[kf_id].T_w_c = np.array(T)
        m.p_w[result.landmark_ids] = result.landmark_p_w
        return result
