"""The SLAM pipeline: the only place that wires the frontend to the backend (DESIGN.md, Data flow).

    stream of frames and timed samples (time order)
      frame  -> the sensor's observer (frontend/observer.py): decode, features, depth -> observation
             -> tracker.track -> keyframe? backend.add_keyframe -> tracker.apply_update
      sample -> kept until the next keyframe, which carries the samples of its interval
             (``KeyframeMsg.samples``); inertial: IMU samples also to the tracker's IMU predictor

The pipeline records each tracked frame relative to its reference keyframe, so that backend corrections
of keyframes move the frames that were tracked from them. Poses are reported for cam0: the observer's
camera (the rectified left camera of a stereo pair) converts back as ``T_w_c0 = T_w_c T_c_c0``.

Inertial (``inertial=True``, any rig): the backend fuses the keyframes' IMU samples; its extrinsic is the
observer's camera in the body, ``T_b_rect = T_b_c0 T_c0_rect``, since keyframe poses are in it. Mono: when
the IMU gives the map its metric scale, the backend's update says by how much it scaled the map
(``BackendUpdate.scale``), and the tracker and the frame records scale theirs before taking it. Once the
backend has initialised the IMU, each frame's pose prior comes from the IMU (``pipeline/imu_prediction.py``)
with the window's latest velocity, bias and gravity; with depth (stereo, RGB-D), frames the images cannot
place are bridged by it. Wheel odometry and GPS (``odometry``, ``gps``; any mode) use the same extrinsic
(``backend/aiding.py``); with GPS the poses and the map are reported in the fixes' frame, through the
backend's ``T_out_w``.
"""

from __future__ import annotations

import dataclasses
import time
from collections import defaultdict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from slam_service.backend.aiding import AidingSetup
from slam_service.backend.bundle_adjustment import BundleAdjustmentResult, bundle_adjust
from slam_service.backend.smoother import VisualBackend
from slam_service.config import PipelineConfig
from slam_service.frontend.mono import MonoTracker
from slam_service.frontend.observe_mono import MonoObserver
from slam_service.frontend.observe_rgbd import RgbdObserver
from slam_service.frontend.observe_stereo import StereoObserver
from slam_service.frontend.observer import ObserveError, Observer, SensorMode, SensorSetup
from slam_service.frontend.tracker import FrameObservation, Tracker, TrackingResult
from slam_service.frontend.vocabulary import VocabularyError
from slam_service.frontend.vocabulary_file import default_vocabulary_path, load_vocabulary, shipped_vocabulary
from slam_service.geometry.lie import se3_covariance_through, se3_inverse
from slam_service.messages import Frame, ImuSample, KeyframeMsg, TimedSample, Trajectory
from slam_service.pipeline.imu_prediction import ImuPrediction, ImuPredictor, NavState
from slam_service.pipeline.loop_closing import LoopCloser, LoopRecord

__all__ = [
    "FrameRecord",
    "PipelineConfig",
    "PipelineError",
    "PipelineStats",
    "SensorMode",
    "SensorSetup",
    "SlamPipeline",
    "make_observer",
    "observe_frame",
]

_OBSERVERS: dict[SensorMode, type[Observer]] = {
    "mono": MonoObserver,
    "stereo": StereoObserver,
    "rgbd": RgbdObserver,
}


class PipelineError(ValueError):
    """A frame, sample or setup the pipeline cannot use (the message names it and what is wrong)."""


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
    frames_inertial: int = 0  # placed by the IMU alone (state inertial)
    losses: int = 0
    segments: int = 0
    keyframes: int = 0
    samples_in: int = 0
    stage_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    backend_status: dict[str, int] = field(default_factory=lambda: defaultdict(int))


def make_observer(
    setup: SensorSetup, config: PipelineConfig, stage_ms: dict[str, list[float]] | None = None
) -> Observer:
    """The observer of ``setup.mode``'s sensor (PipelineError when the setup does not fit it)."""
    try:
        return _OBSERVERS[setup.mode](setup, config, stage_ms)
    except ObserveError as e:
        raise PipelineError(str(e)) from None


def observe_frame(observer: Observer, frame: Frame) -> FrameObservation:
    """``observer.observe(frame)``, a frame it cannot use raised as PipelineError (as the pipeline and the
    observer process report it)."""
    try:
        return observer.observe(frame)
    except ObserveError as e:
        raise PipelineError(str(e)) from None


class SlamPipeline:
    """Routes frames and timed samples through the sensor's observer, the tracker and the backend;
    holds the trajectory and the map."""

    def __init__(
        self,
        setup: SensorSetup,
        config: PipelineConfig | None = None,
        inertial: bool = False,
        odometry: bool = False,
        gps: bool = False,
    ) -> None:
        self.setup = setup
        self.config = config or PipelineConfig()
        cfg = self.config
        self.stats = PipelineStats()
        self.observer = make_observer(setup, cfg, self.stats.stage_ms)
        self.camera = self.observer.camera
        self.T_rect_c0 = self.observer.T_c_c0
        self.rig = self.observer.rig
        binary = cfg.features.name != "sift" and cfg.features.descriptor != "sift"
        # without a measured depth the tracker follows features by KLT and triangulates (frontend/mono.py)
        tracker_type = MonoTracker if self.rig.kind == "mono" else Tracker
        self.tracker: Tracker = tracker_type(
            self.camera, cfg.tracking, binary=binary, pixel_sigma=cfg.backend.pixel_sigma
        )
        T_b_rect = setup.T_b_c[0] @ se3_inverse(self.T_rect_c0)
        T_b_c = T_b_rect if inertial else None
        if gps and self.rig.kind == "mono" and not odometry:
            # also mono-inertial: fixes would be aligned before the IMU gives the map its scale
            raise PipelineError("GPS with a mono camera needs odometry too: the map must be metric to align")
        aiding = AidingSetup(T_b_rect, odometry, gps) if odometry or gps else None
        self.backend = VisualBackend(self.rig, cfg.backend, T_b_c, aiding)
        self._gps = gps
        self.imu_predictor = (
            ImuPredictor(cfg.backend.imu, T_b_c, cfg.tracking.inertial_bridge_s)
            if T_b_c is not None
            else None
        )
        self.loop_closer, self.loop_closing_off = self._loop_closer(odometry, gps)
        self.localize_only = False  # tracking in a loaded map without changing it (``map_import``)
        self._lost_since_ns: int | None = None  # the first frame with features lost since tracking went
        self.new_loops: list[LoopRecord] = []  # accepted since the caller last took them (events)
        self.records: list[FrameRecord] = []
        self._samples: list[TimedSample] = []  # since the last keyframe, in time order
        self._last_t_ns: int | None = None  # of the last frame tracked or sample added
        self._last_kf_t_ns: int | None = None

    def _loop_closer(self, odometry: bool, gps: bool) -> tuple[LoopCloser | None, str]:
        """The loop closer of this run, or None and why not (``pipeline/loop_closing.py``)."""
        cfg = self.config.loop
        if not cfg.enabled:
            return None, "loop.enabled is false"
        if self.rig.kind == "mono":
            return None, "not built for mono (a mono loop needs a Sim(3) correction)"
        if odometry or gps:
            return None, "not built with odometry or GPS"
        want = "hamming" if self.tracker.binary else "l2"
        if cfg.vocabulary is None and want != "hamming":
            # the shipped vocabulary is of ORB descriptors: float ones need one built for them
            return None, (
                "the shipped vocabulary is for binary descriptors; for SIFT build one (slam-service "
                "vocabulary build --features sift) and set loop.vocabulary"
            )
        path = cfg.vocabulary or default_vocabulary_path()
        try:
            vocabulary = load_vocabulary(path) if cfg.vocabulary else shipped_vocabulary()
        except VocabularyError as e:
            raise PipelineError(f"loop.vocabulary: {e}") from None
        if vocabulary.metric != want:
            raise PipelineError(
                f"loop.vocabulary {path}: a {vocabulary.metric} vocabulary, but the features' descriptors "
                f"need {want} (build one with slam-service vocabulary build)"
            )
        return LoopCloser(vocabulary, cfg), ""

    # --- the stream ----------------------------------------------------------------------------------

    def _timed(self, stage: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.stats.stage_ms[stage].append((t1 - t0) * 1e3)
        return t1

    def observe(self, frame: Frame) -> FrameObservation:
        """Decode a frame and measure its features (the sensor's observer)."""
        return observe_frame(self.observer, frame)

    def add_sample(self, sample: TimedSample) -> None:
        """A timed sample (IMU, odometry, GPS): kept for the next keyframe, whose ``samples`` are those of
        its interval (after the previous keyframe, up to and including its own time). Samples come in
        time order, and none older than the last keyframe (PipelineError)."""
        if self._last_kf_t_ns is not None and sample.t_ns <= self._last_kf_t_ns:
            raise PipelineError(
                f"{type(sample).__name__} at t_ns {sample.t_ns} is not after the last keyframe "
                f"(t_ns {self._last_kf_t_ns}): samples must come in time order with the frames"
            )
        if self._samples and sample.t_ns < self._samples[-1].t_ns:
            raise PipelineError(
                f"{type(sample).__name__} at t_ns {sample.t_ns} is before the previous sample "
                f"(t_ns {self._samples[-1].t_ns}): samples must come in time order"
            )
        self._samples.append(sample)
        self.stats.samples_in += 1
        if self.imu_predictor is not None and isinstance(sample, ImuSample):
            self.imu_predictor.add(sample)

    def route(self, item: FrameObservation | TimedSample) -> TrackingResult | None:
        """One element of the time-ordered stream: an observed frame is tracked (its result returned), a
        sample is kept for its keyframe (None). Items older than the previous one are a PipelineError."""
        if self._last_t_ns is not None and item.t_ns < self._last_t_ns:
            raise PipelineError(
                f"{type(item).__name__} at t_ns {item.t_ns} comes after one at t_ns {self._last_t_ns}: the "
                "stream must be in time order"
            )
        self._last_t_ns = item.t_ns
        if isinstance(item, FrameObservation):
            return self.track(item)
        self.add_sample(item)
        return None

    def run(self, stream: Iterable[Frame | TimedSample]) -> Iterator[TrackingResult]:
        """Observe and route a time-ordered stream here, one frame after the other; yields each frame's
        result. (``pipeline/observe.py`` observes the frames ahead in another thread or process.)"""
        for item in stream:
            res = self.route(self.observe(item) if isinstance(item, Frame) else item)
            if res is not None:
                yield res

    def process(self, frame: Frame) -> TrackingResult:
        """Observe and track one frame (``observe`` then ``track``)."""
        return self.track(self.observe(frame))

    def _samples_until(self, t_ns: int) -> tuple[TimedSample, ...]:
        """The kept samples up to and including ``t_ns`` (a keyframe's interval), taken from the buffer."""
        n = 0
        while n < len(self._samples) and self._samples[n].t_ns <= t_ns:
            n += 1
        taken, self._samples = tuple(self._samples[:n]), self._samples[n:]
        return taken

    def _with_samples(self, msg: KeyframeMsg) -> KeyframeMsg:
        self._last_kf_t_ns = msg.t_ns
        samples = self._samples_until(msg.t_ns)
        return dataclasses.replace(msg, samples=samples) if samples else msg

    def track(self, obs: FrameObservation) -> TrackingResult:
        """Track an observed frame and, when it becomes a keyframe, run the backend on it.

        ``observe`` is a pure function of the frame, so a caller may run it ahead in another thread
        or process while this runs; the results are the same, in the same order."""
        self.stats.frames_in += 1
        t0 = time.perf_counter()
        pred = self.imu_predictor.predict(obs.t_ns) if self.imu_predictor is not None else None
        prediction = None if pred is None else pred.state.T_w_c
        res = self.tracker.track(obs, prediction, reinitialise=not self._relocalising(obs))
        if res.state == "lost" and self.loop_closer is not None and self.tracker.initialised:
            T = self.loop_closer.relocalise(obs, self.tracker, self.backend)
            if T is not None:
                res = self.tracker.relocalise(obs, T)
        if res.state != "lost":
            self._lost_since_ns = None
        elif self._lost_since_ns is None and len(obs.features) >= self.config.loop.min_matches:
            self._lost_since_ns = obs.t_ns
        t0 = self._timed("track", t0)
        scale = 1.0
        if res.keyframe is not None:
            for msg in (*res.earlier_keyframes, res.keyframe):
                update = self.backend.add_keyframe(self._with_samples(msg))
                self.stats.backend_status[update.status] += 1
                if update.scale != 1.0:
                    scale *= update.scale
                    self.tracker.rescale(update.scale)
                self.tracker.apply_update(update)
                self.stats.keyframes += 1
            t0 = self._timed("backend", t0)
            if self.loop_closer is not None:
                loop = self.loop_closer.add_keyframe(res.keyframe.kf_id, obs, self.tracker, self.backend)
                if loop is not None:
                    self.new_loops.append(loop)
                self._timed("loop", t0)
        for seq, t_ns, kf_id, T_kf_c in res.recovered_frames:
            self.stats.frames_tracked += 1
            self.records.append(FrameRecord(seq, t_ns, kf_id, T_kf_c.copy(), "ok"))
        if res.state != "lost":
            if res.state == "inertial":
                self.stats.frames_inertial += 1
            else:
                self.stats.frames_tracked += 1
            self.records.append(FrameRecord(res.seq, res.t_ns, res.ref_kf_id, res.T_kf_c.copy(), res.state))
        if scale != 1.0:
            # the records, this frame's among them, were tracked in the old unit
            for r in self.records:
                r.T_kf_c[:3, 3] *= scale
        self.stats.losses = self.tracker.losses
        self.stats.segments = self.tracker.segments
        if self.imu_predictor is not None:
            self._follow_imu(res, pred)
        return res

    def _relocalising(self, obs: FrameObservation) -> bool:
        """Whether a loss must wait for relocalisation rather than start a map again: with a place index,
        until frames with features have failed to relocalise for ``loop.relocalise_s``."""
        if self.localize_only:
            return True  # the map is not to change: relocalise, however long it takes
        if self.loop_closer is None or not self.tracker.initialised:
            return False
        if self._lost_since_ns is None:
            return True  # not lost yet, or lost only on frames without features: the time has not begun
        return (obs.t_ns - self._lost_since_ns) * 1e-9 < self.config.loop.relocalise_s

    def _follow_imu(self, res: TrackingResult, pred: ImuPrediction | None) -> None:
        """The IMU predictor's state after a frame (``imu_prediction``): the window's estimate at a
        keyframe it holds, else the tracker's pose with the velocity the IMU predicted."""
        assert self.imu_predictor is not None
        T = self.tracker.last_T_w_c
        if T is None or res.state == "lost":
            return
        R_w_g = self.backend.gravity_rotation()
        if res.keyframe is not None and R_w_g is not None:
            kf_ids, v_w, bias = self.backend.velocities_biases()
            at = np.flatnonzero(kf_ids == res.keyframe.kf_id)
            if at.size:
                self.imu_predictor.reset(res.t_ns, T, v_w[at[0]], bias[at[0]], R_w_g)
                return
        if pred is not None:
            self.imu_predictor.advance(NavState(res.t_ns, T, pred.state.v_w), seen=res.state != "inertial")

    def covariance_c0(self, res: TrackingResult) -> NDArray[np.float64] | None:
        """The covariance of a tracked frame's T_w_c0 (left camera; rx ry rz tx ty tz, right perturbation as
        gtsam's Pose3), from the tracker's covariance of the rectified / pinhole camera's pose: with
        T_w_c0 = T_w_c T_c_c0, a perturbation T_w_c exp(xi) is T_w_c0 exp(Ad(T_c0_c) xi)."""
        if res.covariance is None:
            return None
        return se3_covariance_through(res.covariance, self.T_rect_c0)

    def keyframe_covariances(self) -> dict[int, NDArray[np.float64]]:
        """Covariance of keyframe poses T_w_c0 (left camera; rx ry rz tx ty tz, right perturbation as gtsam's
        Pose3) by keyframe t_ns, in time order: the window's computed now, those that left with their last
        one (``backend/covariance.py``, also for the gauge they are relative to). With GPS the poses are
        reported in the fixes' frame (``T_out_w``, held fixed): a right perturbation is the same there."""
        self.backend.keyframe_covariances()
        kfs = self.tracker.map.keyframes
        known = self.backend.covariances.known()
        return {
            kfs[k].t_ns: se3_covariance_through(known[k], self.T_rect_c0)
            for k in sorted((k for k in known if k in kfs), key=lambda k: kfs[k].t_ns)
        }

    def covariance_reference_t_ns(self) -> int | None:
        """The t_ns of the keyframe the window's covariances are relative to (``reference_keyframe``)."""
        k = self.backend.reference_keyframe()
        kf = self.tracker.map.keyframes.get(k) if k is not None else None
        return None if kf is None else kf.t_ns

    # --- results ------------------------------------------------------------------------------------

    def loop_closing_report(self) -> dict[str, object]:
        """``report.json``'s ``loop_closing``: the loop closer's report (every loop, the keyframe's t_ns),
        or ``{"enabled": false, "reason": ...}`` when this run does not close loops."""
        if self.loop_closer is None:
            return {"enabled": False, "reason": self.loop_closing_off}
        return {"enabled": True, **self.loop_closer.report()}

    def keyframe_trajectory(self) -> Trajectory:
        """Keyframe poses T_w_c0 (left camera) in time order."""
        kfs = sorted(self.tracker.map.keyframes.values(), key=lambda k: k.t_ns)
        if not kfs:
            return Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
        return Trajectory(
            np.array([k.t_ns for k in kfs]),
            np.stack([self.output_pose(k.T_w_c) @ self.T_rect_c0 for k in kfs]),
        )

    def output_pose(self, T_w_c: NDArray[np.float64]) -> NDArray[np.float64]:
        """A pose of the map in the output frame: W, or with GPS the fixes' frame (module docstring)."""
        return self.backend.T_out_w() @ T_w_c if self._gps else T_w_c

    def trajectory(self) -> Trajectory:
        """Every tracked frame, T_w_c0 = T_w_kf T_kf_c (T_c_c0), with the latest keyframe estimates."""
        kfs = self.tracker.map.keyframes
        t, poses = [], []
        for r in sorted(self.records, key=lambda r: r.t_ns):
            kf = kfs.get(r.ref_kf_id)
            if kf is None:
                continue
            t.append(r.t_ns)
            poses.append(self.output_pose(kf.T_w_c) @ r.T_kf_c @ self.T_rect_c0)
        if not t:
            return Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
        return Trajectory(np.array(t), np.stack(poses))

    def landmarks(self) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.uint8]]:
        """Alive landmarks: ids, positions in W (the world of the rectified / pinhole left camera; with GPS
        the fixes' frame), colours."""
        m = self.tracker.map
        ids = m.ids_alive()
        p = m.p_w[ids].copy()
        if self._gps:
            T = self.backend.T_out_w()
            p = p @ T[:3, :3].T + T[:3, 3]
        return ids, p, m.colour[ids].copy()

    def final_bundle_adjustment(self) -> BundleAdjustmentResult:
        """Global BA over all keyframes and landmarks; the map takes its result."""
        # the backend's own problem: every keyframe and admitted landmark, with its factors and priors
        result = bundle_adjust(self.backend.map_problem(), self.rig, self.config.backend)
        m = self.tracker.map
        for kf_id, T in zip(result.kf_ids.tolist(), result.T_w_c, strict=True):
            m.keyframes[kf_id].T_w_c = np.array(T)
        m.p_w[result.landmark_ids] = result.landmark_p_w
        return result
