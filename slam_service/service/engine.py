"""The ``SessionEngine`` protocol and the small typed messages that cross its process boundary (DESIGN.md,
"Process model" and "Scale-out").

An engine runs one session's pipeline outside the API process (gtsam holds the GIL): a local worker
process (``worker.LocalProcessEngine``), or later a remote actor. What crosses the boundary is small: a
frame is named by its ``seq`` (its bytes are already durable under the data dir and the engine reads them
itself, ``files.FrameStore.read_frame``), and what comes back are poses, events, trajectories and landmark
arrays, never image bytes. Sample streams (IMU, odometry, GPS) need no message: they are durable rows of
the store, which an engine reads itself (``store.Store.read_samples``).

Snapshots are replay snapshots (``ReplaySnapshot``): the pipeline's state does not pickle (gtsam's iSAM2
and OpenCV's detectors refuse) and rebuilding the smoother from its factors is not the same state. The
pipeline is deterministic (DESIGN.md, "Layers"), so a snapshot records *what was processed* -- the last
seq, a running digest of every frame's outcome, the event counter and the latest estimate -- and a restore
replays the logged frames; the digest proves that the replay reproduced the snapshot
(``EngineStatus.restore_check``).

This module imports neither gtsam nor OpenCV: the API process imports it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.messages import Trajectory
from slam_service.service.engine_errors import EngineError, EngineTimeout, WorkerDied
from slam_service.service.session_setup import SessionSetup, camera_from_document, camera_to_document

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

EstimateState = Literal["initializing", "ok", "weak", "lost", "inertial"]
RestoreCheck = Literal["none", "pending", "identical", "diverged"]

SNAPSHOT_FORMAT: Final = "slam-service/replay-snapshot"
SNAPSHOT_VERSION: Final = 1


__all__ = [
    "EngineError",
    "EngineTimeout",
    "SessionSetup",
    "WorkerDied",
    "camera_from_document",
    "camera_to_document",
]


# --- what comes back ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Estimate:
    """The latest estimate of a session: the left camera's ``T_w_c`` (camera to world) of frame ``seq``.

    ``state`` is ``initializing`` until the first frame is tracked (then seq, t_ns and T_w_c are None); a
    lost frame carries the motion model's prediction. ``covariance`` (6x6, tangent order rx ry rz tx ty tz,
    right perturbation ``T_w_c Exp(xi)`` as gtsam's Pose3) is the tracker's covariance of the frame's pose
    (``frontend.tracker.TrackingResult.covariance`` of the PnP pose, carried over to the left camera by
    ``pipeline.slam.SlamPipeline.covariance_c0``); None for a lost frame and whenever the tracker gives
    none (a frame not tracked by PnP)."""

    session_id: str
    state: EstimateState
    reason: str | None = None
    seq: int | None = None
    t_ns: int | None = None
    T_w_c: FloatArray | None = None
    covariance: FloatArray | None = None
    frames_processed: int = 0
    keyframes: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "session_id": self.session_id,
            "state": self.state,
            "reason": self.reason,
            "seq": self.seq,
            "t_ns": self.t_ns,
            "T_w_c": None if self.T_w_c is None else np.asarray(self.T_w_c).tolist(),
            "covariance": None if self.covariance is None else np.asarray(self.covariance).tolist(),
            "frames_processed": self.frames_processed,
            "keyframes": self.keyframes,
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> Estimate:
        T, C = doc.get("T_w_c"), doc.get("covariance")
        return cls(
            session_id=str(doc["session_id"]),
            state=doc["state"],
            reason=doc.get("reason"),
            seq=doc.get("seq"),
            t_ns=doc.get("t_ns"),
            T_w_c=None if T is None else np.asarray(T, dtype=np.float64),
            covariance=None if C is None else np.asarray(C, dtype=np.float64),
            frames_processed=int(doc.get("frames_processed", 0)),
            keyframes=int(doc.get("keyframes", 0)),
        )


@dataclass(frozen=True)
class EngineStatus:
    """Where a session's engine is: what it was told, what it did, whether a restore checked out."""

    session_id: str
    pid: int | None
    alive: bool
    last_ingested_seq: int | None  # the largest seq the engine was told about
    last_processed_seq: int | None  # the largest seq it has processed (tracked or failed)
    frames_processed: int
    frames_failed: int  # frames that raised (undecodable, missing file...): skipped, reported as events
    frames_late: (
        int  # ingests whose seq was not after the last one (ignored: frames are processed in seq order)
    )
    pending: int  # frames queued, not processed yet
    last_event_id: int
    restoring: bool  # replaying the frames of a snapshot
    restore_check: RestoreCheck  # does the replay reproduce the snapshot's digest?
    restored_upto_seq: int | None = None


@dataclass(frozen=True)
class PipelineGauges:
    """What a session's pipeline did so far, for ``/metrics``: the worker sends it after each frame (no
    reply: it is never waited for). ``backend_*`` are the backend's updates (one per keyframe frame, its
    time [s]); ``imu_initialised`` is None when the session fuses no IMU."""

    session_id: str
    frames_processed: int
    frames_tracked: int
    keyframes: int
    state: EstimateState
    backend_updates: int
    backend_seconds_total: float
    backend_seconds_last: float | None
    imu_initialised: bool | None


@dataclass(frozen=True)
class EngineInfo:
    """What ``open`` answers: the worker, the mode the pipeline runs, warnings, the snapshot it restores."""

    session_id: str
    pid: int | None
    pipeline_mode: str
    warnings: tuple[str, ...] = ()
    restored_upto_seq: int | None = None


@dataclass(frozen=True, eq=False)
class MapPoints:
    """Alive landmarks: ids (N,), positions ``p_w`` (N, 3) in W [m], colours (N, 3) uint8 (BGR, RGB-D only)."""

    ids: IntArray
    p_w: FloatArray
    colour: NDArray[np.uint8]


@dataclass(frozen=True)
class KeyframeMap:
    """The map with its observations, for a COLMAP model (tracks): the camera the observations are measured
    in (the pipeline's: rectified left for stereo), the keyframes (ids, timestamps, ``T_w_c`` (K, 4, 4) of
    that camera), the alive landmarks, and every keyframe's observation of an alive landmark: keyframe index
    ``obs_image`` (into the keyframes), landmark index ``obs_point`` (into ``points``) and pixel ``obs_uv``
    (OpenCV convention, (0, 0) the centre of the top-left pixel)."""

    camera: CameraModel
    kf_ids: IntArray
    kf_t_ns: IntArray
    T_w_c: FloatArray
    points: MapPoints
    obs_image: IntArray
    obs_point: IntArray
    obs_uv: FloatArray


@dataclass(frozen=True, eq=False)
class StageResults:
    """A session's results at one stage (online: as tracked; final: after the final bundle adjustment):
    every tracked frame's ``T_w_c`` of the left camera, the keyframes', and the map with its observations
    (its ``points``: the alive landmarks)."""

    trajectory: Trajectory
    keyframes: Trajectory
    map: KeyframeMap

    @property
    def points(self) -> MapPoints:
        return self.map.points


@dataclass(frozen=True, eq=False)
class PoseCovariances:
    """Keyframe pose covariances from the backend's window (``backend/covariance.py``): keyframe timestamps
    (K,) in time order and the 6x6 covariance of each keyframe's ``T_w_c`` of the left camera (K, 6, 6), tangent
    order rx ry rz tx ty tz, right perturbation as gtsam's Pose3. The window's keyframes are computed at the
    query; keyframes that left keep their last one; a keyframe without any is absent."""

    t_ns: IntArray
    covariance: FloatArray


@dataclass(frozen=True, eq=False)
class FinishResult:
    """What finishing a session's pipeline gave (``SessionEngine.finish``): its results before and after the
    final global bundle adjustment (``SlamPipeline.final_bundle_adjustment``, run after every frame, as
    ``slam-service run --final-ba`` runs it). ``bundle_adjustment`` is the report ``run --final-ba`` writes
    to report.json's ``final_ba`` (method, costs, RMS, iterations, time, status); None when none ran, and
    ``note`` says why (fewer than 2 keyframes): ``final`` is then ``online``, as the offline run writes
    it. ``map_file`` is the final map as a map file's bytes (``io/map_file.py``, what ``run --final-ba
    --map-out`` saves), None when the pipeline has no loop closer (mono, odometry, GPS, ``loop.enabled``
    false): a map without its place index could not be relocalised in."""

    online: StageResults
    final: StageResults
    frames_processed: int
    keyframes: int
    bundle_adjustment: dict[str, Any] | None
    note: str | None = None
    map_file: bytes | None = None


@dataclass(frozen=True)
class Snapshot:
    """An engine snapshot covering the frames up to ``upto_seq`` (-1: none), stored by ``files.put_snapshot``."""

    upto_seq: int
    data: bytes


# --- events (ids increase by one from 1 per session; a replay produces the same ids) ------------------


@dataclass(frozen=True, eq=False)
class PoseEvent:
    """A frame was processed: its tracking state and pose (``T_w_c`` of the left camera; None if lost
    before any map existed)."""

    kind: ClassVar[str] = "pose"
    id: int
    seq: int
    t_ns: int
    state: Literal["ok", "weak", "lost", "inertial"]
    reason: str
    T_w_c: FloatArray | None
    num_inliers: int
    # a session that fuses the IMU: whether its samples covered the frame's time when it was tracked (False:
    # the frame waited the worker's horizon and was tracked with the IMU stored by then); None: no IMU fused
    imu_covered: bool | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "seq": self.seq,
            "t_ns": self.t_ns,
            "state": self.state,
            "reason": self.reason,
            "T_w_c": None if self.T_w_c is None else np.asarray(self.T_w_c).tolist(),
            "num_inliers": self.num_inliers,
            "imu_covered": self.imu_covered,
        }


@dataclass(frozen=True, eq=False)
class KeyframeEvent:
    """A frame became keyframe ``kf_id``; ``updated_*`` are the keyframes whose pose changed since the last
    keyframe event (the backend's corrections, the new keyframe included), ``T_w_c`` of the left camera;
    ``landmarks`` is how many landmarks the new keyframe observes (``KeyframeMsg.landmark_ids``)."""

    kind: ClassVar[str] = "keyframe"
    id: int
    seq: int
    t_ns: int
    kf_id: int
    updated_kf_ids: IntArray
    updated_T_w_c: FloatArray  # (K, 4, 4)
    landmarks: int

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "seq": self.seq,
            "t_ns": self.t_ns,
            "kf_id": self.kf_id,
            "landmarks": self.landmarks,
            "updated": [
                {"kf_id": int(k), "T_w_c": T.tolist()}
                for k, T in zip(self.updated_kf_ids.tolist(), self.updated_T_w_c, strict=True)
            ],
        }


@dataclass(frozen=True)
class TrackingEvent:
    """The tracking state changed (the first frame changes it from ``initializing``)."""

    kind: ClassVar[str] = "tracking"
    id: int
    seq: int
    state: Literal["ok", "weak", "lost", "inertial"]
    previous: EstimateState
    reason: str

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "seq": self.seq,
            "state": self.state,
            "previous": self.previous,
            "reason": self.reason,
        }


@dataclass(frozen=True)
class FrameErrorEvent:
    """A frame could not be processed (the message says why); the session goes on without it."""

    kind: ClassVar[str] = "frame_error"
    id: int
    seq: int
    message: str

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "seq": self.seq, "message": self.message}


@dataclass(frozen=True)
class SamplesEvent:
    """Samples of ``stream`` stored after a later frame was tracked reached the pipeline before frame
    ``seq``: ``late`` of them, of which ``dropped`` the pipeline could not take any more (older than its
    last keyframe, or than a sample it holds; ``message`` says why). They stay stored."""

    kind: ClassVar[str] = "samples"
    id: int
    seq: int
    stream: str
    late: int
    dropped: int
    message: str

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "seq": self.seq,
            "stream": self.stream,
            "late": self.late,
            "dropped": self.dropped,
            "message": self.message,
        }


@dataclass(frozen=True)
class LoopEvent:
    """The pipeline closed a loop at keyframe ``kf_id`` (frame ``seq``) with the older ``loop_kf_id``:
    the map was corrected (the next keyframe event carries every keyframe that moved)."""

    kind: ClassVar[str] = "loop"
    id: int
    seq: int
    t_ns: int
    kf_id: int
    loop_kf_id: int
    loop_t_ns: int
    inliers: int  # landmarks the keyframe matched in the older region, after the search by projection
    fused: int
    correction_m: float
    correction_deg: float

    def to_json(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class FinishedEvent:
    """The session was finished (``service/finish.py``): its final results are stored, it takes no more
    frames. ``bundle_adjustment`` says whether the final bundle adjustment ran (``note``: why not). The
    finish operation appends it once the results are stored (the worker does not: a client told of it
    finds them)."""

    kind: ClassVar[str] = "finished"
    id: int
    operation_id: str
    frames_processed: int
    keyframes: int
    bundle_adjustment: bool
    note: str | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "operation_id": self.operation_id,
            "frames_processed": self.frames_processed,
            "keyframes": self.keyframes,
            "bundle_adjustment": self.bundle_adjustment,
            "note": self.note,
        }


Event = PoseEvent | KeyframeEvent | TrackingEvent | FrameErrorEvent | SamplesEvent | LoopEvent | FinishedEvent
EventSink = Callable[[Event], object]  # its return value is ignored


# --- requests and replies (what an engine's transport carries: a pipe today, an actor call later) ------

QueryKind = Literal[
    "estimate",
    "status",
    "trajectory",
    "keyframes",
    "landmarks",
    "keyframe_map",
    "keyframe_covariances",
    "snapshot",
]


@dataclass(frozen=True)
class OpenRequest:
    """Start the session's pipeline; restore ``snapshot`` (bytes of a :class:`ReplaySnapshot`) if given."""

    rid: int
    session_id: str
    data_dir: str
    setup: SessionSetup
    config: dict[str, Any] | None
    snapshot: bytes | None
    log_path: str | None = (
        None  # a warm spare's output goes to the session's log from now on (worker/main.py)
    )
    priority: tuple[int, bool] | None = None  # a warm spare lowers its priority now: (nice, background)
    imu_wait_s: float = 0.5  # how long a frame of an IMU-fusing session waits for IMU covering it [s]


@dataclass(frozen=True)
class IngestRequest:
    """Frame ``seq`` is durable: process it (no reply; frames are processed in seq order)."""

    seq: int


@dataclass(frozen=True)
class QueryRequest:
    rid: int
    what: QueryKind


@dataclass(frozen=True)
class WaitRequest:
    """Reply (with the status) once every frame ingested before this request with seq <= ``seq`` is done."""

    rid: int
    seq: int


@dataclass(frozen=True)
class FinishRequest:
    """Reply (with a :class:`FinishResult`) once every frame ingested before this request is processed and
    the final bundle adjustment ran; asked again, the same result (the adjustment runs once per engine)."""

    rid: int


@dataclass(frozen=True)
class CloseRequest:
    rid: int


Request = OpenRequest | IngestRequest | QueryRequest | WaitRequest | FinishRequest | CloseRequest


@dataclass(frozen=True)
class Reply:
    """The answer to request ``rid``: ``value``, or ``error`` (a message) raised on the caller's side."""

    rid: int
    value: Any = None
    error: str | None = None


# --- snapshots ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SampleCut:
    """Frames ``first_seq..last_seq`` (processed one after the other) were fed ``stream`` only up to
    ``cut_ns`` (the stream's clock; -1: none), below their time: the store did not cover them yet
    (``worker.sample_feed``). A replay feeds them the same."""

    stream: Literal["imu", "odometry", "gps"]
    cut_ns: int
    first_seq: int
    last_seq: int


@dataclass(frozen=True)
class ReplaySnapshot:
    """A replay snapshot (module docstring): the frames processed, their digest, the event counter and the
    latest estimate. JSON on disk: small, safe to read, readable by people."""

    session_id: str
    upto_seq: int  # the largest seq processed (-1: none)
    frames_processed: int
    digest: str  # ProcessDigest.hexdigest() after frame upto_seq
    last_event_id: int
    estimate: Estimate
    pipeline_mode: str = ""
    versions: dict[str, str] = field(default_factory=dict)  # library versions the digest was made with
    sample_cuts: tuple[SampleCut, ...] = ()

    def encode(self) -> bytes:
        return json.dumps(
            {
                "format": SNAPSHOT_FORMAT,
                "version": SNAPSHOT_VERSION,
                "session_id": self.session_id,
                "upto_seq": self.upto_seq,
                "frames_processed": self.frames_processed,
                "digest": self.digest,
                "last_event_id": self.last_event_id,
                "estimate": self.estimate.to_json(),
                "pipeline_mode": self.pipeline_mode,
                "versions": self.versions,
                "sample_cuts": [[c.stream, c.cut_ns, c.first_seq, c.last_seq] for c in self.sample_cuts],
            },
            sort_keys=True,
            allow_nan=False,
        ).encode()

    @classmethod
    def decode(cls, data: bytes, session_id: str | None = None) -> ReplaySnapshot:
        """Read a snapshot; a foreign, newer or corrupt one raises :class:`EngineError` saying which."""
        try:
            doc = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise EngineError(f"snapshot is not JSON: {e}") from None
        if not isinstance(doc, dict) or doc.get("format") != SNAPSHOT_FORMAT:
            raise EngineError(f"snapshot format must be {SNAPSHOT_FORMAT!r}")
        if doc.get("version") != SNAPSHOT_VERSION:
            raise EngineError(f"snapshot version {doc.get('version')!r} is not {SNAPSHOT_VERSION}")
        try:
            snap = cls(
                session_id=str(doc["session_id"]),
                upto_seq=int(doc["upto_seq"]),
                frames_processed=int(doc["frames_processed"]),
                digest=str(doc["digest"]),
                last_event_id=int(doc["last_event_id"]),
                estimate=Estimate.from_json(doc["estimate"]),
                pipeline_mode=str(doc.get("pipeline_mode", "")),
                versions={str(k): str(v) for k, v in doc.get("versions", {}).items()},
                sample_cuts=tuple(_sample_cut(c) for c in doc.get("sample_cuts", [])),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise EngineError(f"snapshot field missing or invalid: {e!r}") from None
        if session_id is not None and snap.session_id != session_id:
            raise EngineError(f"snapshot is of session {snap.session_id!r}, not {session_id!r}")
        if snap.upto_seq < -1 or snap.frames_processed < 0 or snap.last_event_id < 0:
            raise EngineError("snapshot counters must be >= 0 (upto_seq >= -1)")
        return snap


def _sample_cut(row: Any) -> SampleCut:
    if not isinstance(row, list) or len(row) != 4:
        raise ValueError(f"sample cut {row!r} must be [stream, cut_ns, first_seq, last_seq]")
    stream, cut, first, last = row
    if stream not in ("imu", "odometry", "gps") or not int(first) <= int(last):
        raise ValueError(f"sample cut {row!r}: stream must be imu, odometry or gps and first <= last")
    return SampleCut(stream, int(cut), int(first), int(last))


class ProcessDigest:
    """Running sha256 over each processed frame's outcome (seq, state, pose bytes or error message), in
    processing order: two runs with the same digest processed the same frames with the same results."""

    def __init__(self) -> None:
        self._h = hashlib.sha256(b"slam-service process digest v1\0")

    def frame(self, seq: int, state: str, T_w_c: FloatArray | None) -> None:
        self._h.update(int(seq).to_bytes(8, "little", signed=True) + state.encode() + b"\0")
        if T_w_c is not None:
            self._h.update(np.ascontiguousarray(T_w_c, dtype="<f8").tobytes())

    def samples(self, seq: int, stream: str, count: int, last_t_ns: int) -> None:
        """``count`` samples of ``stream`` up to ``last_t_ns`` were fed before frame ``seq``."""
        self._h.update(
            int(seq).to_bytes(8, "little", signed=True)
            + b"samples\0"
            + stream.encode()
            + b"\0"
            + int(count).to_bytes(8, "little")
            + int(last_t_ns).to_bytes(8, "little", signed=True)
        )

    def error(self, seq: int, message: str) -> None:
        self._h.update(int(seq).to_bytes(8, "little", signed=True) + b"error\0" + message.encode() + b"\0")

    def hexdigest(self) -> str:
        return self._h.hexdigest()


# --- the protocol ------------------------------------------------------------------------------------


@runtime_checkable
class SessionEngine(Protocol):
    """One session's pipeline, run out of the API process (DESIGN.md, "Process model").

    ``open`` starts it (restoring ``snapshot`` if given: the frames up to its ``upto_seq`` are replayed
    from the store, then the caller ingests the frames logged after it); ``ingest`` tells it that frame
    ``seq`` is durable (it returns at once: processing is asynchronous, in seq order); events go to
    ``on_event`` as they happen; ``finish`` runs the final bundle adjustment after every frame ingested and
    answers the results before and after it. Calls block (the API calls them from threads, not the event
    loop)."""

    def open(
        self,
        session_id: str,
        setup: SessionSetup,
        config: Mapping[str, Any] | None = None,
        *,
        snapshot: bytes | None = None,
        on_event: EventSink | None = None,
    ) -> EngineInfo: ...

    def ingest(self, seq: int) -> None: ...

    def estimate(self) -> Estimate: ...

    def status(self) -> EngineStatus: ...

    def wait_processed(self, seq: int, timeout: float) -> EngineStatus: ...

    def trajectory(self, *, keyframes: bool = False) -> Trajectory: ...

    def landmarks(self) -> MapPoints: ...

    def keyframe_map(self) -> KeyframeMap: ...

    def keyframe_covariances(self) -> PoseCovariances: ...

    def snapshot(self) -> Snapshot: ...

    def finish(self, timeout: float) -> FinishResult: ...

    def close(self) -> None: ...

    @property
    def alive(self) -> bool: ...
