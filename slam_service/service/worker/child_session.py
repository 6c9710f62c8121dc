"""The session inside a worker process: its pipeline, its queue of frames and the state published after
each one (DESIGN.md, "Process model").

Two threads share it. The pipe thread (:func:`.main.worker_main`) answers at once: estimates and status
from the state published after each frame, trajectories and landmarks between two frames (under the
pipeline lock). The processing thread takes queued seqs in order and runs ``SlamPipeline``. While a frame
is tracked the next queued one is observed (decoded, features, depth) ahead in a helper thread; a long
queue (a batch, a replay) goes to an observer process instead (``pipeline/observe.py``), which does not
share the GIL. ``observe`` is a pure function of the frame, so where it runs does not change the output.

The session's stored samples reach the pipeline in one time-ordered stream with its frames, as in
``slam-service run`` (``sample_feed``). A frame of a session that fuses the IMU waits until the store holds
IMU samples up to its time, at most ``imu_wait_s`` after it was ingested; then it is tracked with what is
stored, and its pose event says whether the IMU covered it (``PoseEvent.imu_covered``).
"""

from __future__ import annotations

import collections
import importlib.metadata
import logging
import os
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from slam_service.messages import (
    Frame,
    GpsSample,
    ImageRef,
    ImuSample,
    OdometrySample,
    Trajectory,
)
from slam_service.service.engine import (
    EngineError,
    EngineStatus,
    Estimate,
    EstimateState,
    Event,
    FinishResult,
    FloatArray,
    FrameErrorEvent,
    KeyframeEvent,
    KeyframeMap,
    LoopEvent,
    MapPoints,
    OpenRequest,
    PipelineGauges,
    PoseCovariances,
    PoseEvent,
    ProcessDigest,
    QueryKind,
    ReplaySnapshot,
    Reply,
    RestoreCheck,
    SampleCut,
    SamplesEvent,
    Snapshot,
    StageResults,
    TrackingEvent,
    WaitRequest,
)
from slam_service.service.files import FrameStore
from slam_service.service.worker.sample_feed import SampleFeed

if TYPE_CHECKING:  # imported inside the worker process only (main.open_session)
    from slam_service.frontend.tracker import FrameObservation, TrackingResult
    from slam_service.pipeline.observe import ObserverProcess
    from slam_service.pipeline.slam import SlamPipeline

# A queue this long (a batch upload, a replay) gets an observer process, as the offline run's long runs do
# (pipeline/observe.py); a live stream, a frame at a time, is observed in a thread. Frames in flight to it:
_OBSERVER_MIN_QUEUE: Final = 8
_OBSERVER_AHEAD: Final = 16
_VERSIONED: Final = ("slam-service", "gtsam", "opencv-python-headless", "numpy", "scipy", "pycolmap")
# how often a frame waiting for IMU looks at the store again [s] (a look is one indexed query)
_IMU_POLL_S: Final = 0.005
_STREAM_OF: Final[dict[type, str]] = {ImuSample: "imu", OdometrySample: "odometry", GpsSample: "gps"}

log = logging.getLogger(__name__)


def library_versions() -> dict[str, str]:
    """Versions of the libraries a trajectory depends on (recorded in snapshots)."""
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


class _ReplayCheck:
    """Queue marker: the replay of a snapshot's frames ends here; compare the digest."""


@dataclass(frozen=True)
class _Finish:
    """Queue marker: every frame before it is processed; run the final bundle adjustment, answer ``rid``."""

    rid: int


_Item = int | _ReplayCheck | _Finish


@dataclass
class _Restore:
    snapshot: ReplaySnapshot
    data: bytes


class ChildSession:
    """The session inside the worker: the pipeline, its queue, and the state published after each frame."""

    def __init__(self, conn: Connection, request: OpenRequest, pipeline: SlamPipeline) -> None:
        self.conn = conn
        self.session_id = request.session_id
        self.pipeline = pipeline
        self.frames = FrameStore.open(request.data_dir)
        self.send_lock = threading.Lock()
        self.pipeline_lock = threading.Lock()
        self.cond = threading.Condition()
        # everything below is guarded by self.cond
        self.queue: collections.deque[_Item] = collections.deque()
        self.in_progress: int | None = None
        self.last_ingested: int | None = None
        self.last_processed: int | None = None
        self.frames_processed = 0
        self.frames_failed = 0
        self.frames_late = 0
        self.event_id = 0
        self.digest = ProcessDigest()
        self.estimate = Estimate(self.session_id, "initializing", "no frame yet")
        self.waiters: list[WaitRequest] = []
        self.restore: _Restore | None = None
        self.restoring = False
        self.restore_check: RestoreCheck = "none"
        self.stopping = False
        self.finishing = 0  # finish markers queued or running: pending work (no idle eviction meanwhile)
        self.finished: FinishResult | None = None  # the final bundle adjustment runs once (its map moved)
        self._kf_sent: dict[int, FloatArray] = {}
        self.versions = library_versions()
        self.fuses_imu = request.setup.inertial and pipeline.backend.inertial is not None
        self.imu_wait_s = float(request.imu_wait_s)
        imu = request.setup.imu
        self.imu_offset_ns = 0 if imu is None else imu.time_offset_ns
        self.feed = SampleFeed(self.frames.store, self.session_id, imu_offset_ns=self.imu_offset_ns)
        self._ingested_at: dict[int, float] = {}  # seq -> when it was ingested (monotonic), until its turn
        self._stream_t_ns: int | None = None  # of the last frame or in-order sample routed
        self.sample_cuts: tuple[SampleCut, ...] = ()  # the feed's, as of the last frame processed
        self._backend_seen = 0  # entries of the pipeline's backend timings counted in the gauges so far
        self._backend_s = 0.0
        self._backend_last_s: float | None = None
        self.thread = threading.Thread(target=self._process_loop, name="process", daemon=True)

    # --- pipe ------------------------------------------------------------------------------------------

    def send(self, message: Reply | Event | PipelineGauges) -> None:
        with self.send_lock:
            try:
                self.conn.send(message)
            except (OSError, EOFError):  # the parent is gone: nothing to tell
                pass

    def reply(self, rid: int, value: Any = None, error: str | None = None) -> None:
        self.send(Reply(rid, value, error))

    # --- restore ---------------------------------------------------------------------------------------

    def start(self, snapshot: bytes | None) -> int | None:
        """Queue the replay of a snapshot's frames (a replay snapshot: they are re-processed) and start processing."""
        upto: int | None = None
        if snapshot is not None:
            snap = ReplaySnapshot.decode(snapshot, self.session_id)
            self.restore = _Restore(snap, snapshot)
            upto = snap.upto_seq
            self.feed = SampleFeed(
                self.frames.store, self.session_id, imu_offset_ns=self.imu_offset_ns, replay=snap.sample_cuts
            )
            seqs = [r.seq for r in self.frames.store.list_frames(self.session_id) if r.seq <= snap.upto_seq]
            with self.cond:
                self.restoring = True
                self.restore_check = "pending"
                self.queue.extend(seqs)
                self.queue.append(_ReplayCheck())
                self.last_ingested = upto if upto >= 0 else None
            log.info("restoring %d frames up to seq %d from a snapshot", len(seqs), upto)
        self.thread.start()
        return upto

    def _check_replay(self) -> None:
        assert self.restore is not None
        snap = self.restore.snapshot
        with self.cond:
            same = (
                self.digest.hexdigest() == snap.digest
                and self.frames_processed == snap.frames_processed
                and self.event_id == snap.last_event_id
            )
            self.restore_check = "identical" if same else "diverged"
            self.restoring = False
        if same:
            log.info("replay reproduced the snapshot (seq %d, digest %s)", snap.upto_seq, snap.digest[:16])
        else:
            log.warning(
                "replay diverged from the snapshot at seq %d: %d frames / event %d / digest %s here, "
                "%d / %d / %s in the snapshot (made with %s, now %s)",
                snap.upto_seq,
                self.frames_processed,
                self.event_id,
                self.digest.hexdigest()[:16],
                snap.frames_processed,
                snap.last_event_id,
                snap.digest[:16],
                snap.versions,
                self.versions,
            )

    # --- requests --------------------------------------------------------------------------------------

    def ingest(self, seq: int) -> None:
        with self.cond:
            if self.last_ingested is not None and seq <= self.last_ingested:
                self.frames_late += 1
                log.warning("frame seq %d ingested after seq %d: ignored", seq, self.last_ingested)
                return
            self.last_ingested = seq
            self.queue.append(seq)
            self._ingested_at[seq] = time.monotonic()
            self.cond.notify_all()

    def status(self) -> EngineStatus:
        with self.cond:
            return EngineStatus(
                session_id=self.session_id,
                pid=os.getpid(),
                alive=True,
                last_ingested_seq=self.last_ingested,
                last_processed_seq=self.last_processed,
                frames_processed=self.frames_processed,
                frames_failed=self.frames_failed,
                frames_late=self.frames_late,
                pending=sum(isinstance(i, int) for i in self.queue)
                + (self.in_progress is not None)
                + self.finishing,
                last_event_id=self.event_id,
                restoring=self.restoring,
                restore_check=self.restore_check,
                restored_upto_seq=None if self.restore is None else self.restore.snapshot.upto_seq,
            )

    def query(self, what: QueryKind) -> Any:
        if what == "estimate":
            with self.cond:
                if self.restoring and self.restore is not None:
                    return self.restore.snapshot.estimate  # the replay has not caught up yet
                return self.estimate
        if what == "status":
            return self.status()
        if what == "snapshot":
            return self.snapshot()
        with self.pipeline_lock:
            if what == "trajectory":
                t = self.pipeline.trajectory()
                return Trajectory(t.t_ns.copy(), t.poses.copy())
            if what == "keyframes":
                t = self.pipeline.keyframe_trajectory()
                return Trajectory(t.t_ns.copy(), t.poses.copy())
            if what == "landmarks":
                ids, p_w, colour = self.pipeline.landmarks()
                return MapPoints(ids, p_w, colour)
            if what == "keyframe_map":
                return keyframe_map_of(self.pipeline)
            if what == "keyframe_covariances":
                covs = self.pipeline.keyframe_covariances()
                return PoseCovariances(
                    np.array(list(covs), dtype=np.int64), np.array(list(covs.values())).reshape(-1, 6, 6)
                )
        raise EngineError(f"unknown query {what!r}")

    def snapshot(self) -> Snapshot:
        with self.cond:
            if self.restoring and self.restore is not None:
                # the replay is behind the restored snapshot: that one is still the latest truth
                return Snapshot(self.restore.snapshot.upto_seq, self.restore.data)
            snap = ReplaySnapshot(
                session_id=self.session_id,
                upto_seq=-1 if self.last_processed is None else self.last_processed,
                frames_processed=self.frames_processed,
                digest=self.digest.hexdigest(),
                last_event_id=self.event_id,
                estimate=self.estimate,
                pipeline_mode=self.pipeline.setup.mode,
                versions=self.versions,
                sample_cuts=self.sample_cuts,
            )
        return Snapshot(snap.upto_seq, snap.encode())

    def wait(self, request: WaitRequest) -> None:
        with self.cond:
            self.waiters.append(request)
            self._release_waiters()

    def _release_waiters(self) -> None:
        """Reply to the waiters whose frames are all done (called with self.cond held)."""
        if not self.waiters:
            return
        head = next((i for i in self.queue if isinstance(i, int)), None)
        busy = self.in_progress
        done = [
            w
            for w in self.waiters
            if (head is None or head > w.seq) and (busy is None or busy > w.seq) and not self.restoring
        ]
        if not done:
            return
        self.waiters = [w for w in self.waiters if w not in done]
        st = self.status()
        for w in done:
            self.reply(w.rid, st)

    def finish(self, rid: int) -> None:
        """Queue the final bundle adjustment behind every frame ingested so far (``_finish``)."""
        with self.cond:
            self.finishing += 1
            self.queue.append(_Finish(rid))
            self.cond.notify_all()

    def _finish(self, rid: int) -> None:
        """Answer ``rid`` with the session's :class:`FinishResult`, running the final bundle adjustment the
        first time: once it ran, the map is the adjusted one, and adjusting it again would move it."""
        error: str | None = None
        try:
            with self.pipeline_lock:
                if self.finished is None:
                    self.finished = self._final_bundle_adjustment()
        except Exception as e:
            log.error("final bundle adjustment failed\n%s", traceback.format_exc())
            error = f"final bundle adjustment: {type(e).__name__}: {e}"
        with self.cond:  # before the reply: a status asked after it must not count this finish pending
            self.finishing -= 1
        if error is not None:
            self.reply(rid, error=error)
        else:
            self.reply(rid, self.finished)

    def _final_bundle_adjustment(self) -> FinishResult:
        """The results, then ``SlamPipeline.final_bundle_adjustment`` as ``slam-service run --final-ba``
        runs it (only with 2 keyframes or more), then the results again (called with the pipeline lock)."""
        p = self.pipeline
        online = self._stage_results()
        keyframes = p.stats.keyframes
        with self.cond:
            frames = self.frames_processed
        if keyframes < 2:
            note = (
                f"no final bundle adjustment: the session has {keyframes} keyframe"
                f"{'' if keyframes == 1 else 's'}, and it needs at least 2"
            )
            log.info("%s", note)
            return FinishResult(online, online, frames, keyframes, None, note, self._map_file())
        log.info("final bundle adjustment of %d keyframes: started", keyframes)
        r = p.final_bundle_adjustment()
        log.info(
            "final bundle adjustment: done in %.3f s (%s, cost %.6g -> %.6g)",
            r.time_s,
            r.status,
            r.cost_before,
            r.cost_after,
        )
        report = r.report()  # report.json's final_ba (pipeline/run.py)
        return FinishResult(
            online, self._stage_results(), frames, keyframes, report, map_file=self._map_file()
        )

    def _map_file(self) -> bytes | None:
        """The map file of the pipeline now, as ``slam-service run --map-out`` saves it after the run; None
        without a loop closer (a map with no bags of words could not be relocalised in, so none is kept)."""
        from slam_service.io.map_file import map_bytes
        from slam_service.pipeline.map_export import saved_map

        if self.pipeline.loop_closer is None:
            return None
        return map_bytes(saved_map(self.pipeline))

    def _stage_results(self) -> StageResults:
        """Copies of the trajectory, keyframes and map (called with the pipeline lock held)."""
        t, k = self.pipeline.trajectory(), self.pipeline.keyframe_trajectory()
        return StageResults(
            Trajectory(t.t_ns.copy(), t.poses.copy()),
            Trajectory(k.t_ns.copy(), k.poses.copy()),
            keyframe_map_of(self.pipeline),
        )

    def stop(self) -> None:
        with self.cond:
            self.stopping = True
            self.cond.notify_all()
        self.thread.join()
        with self.cond:
            for w in self.waiters:
                self.reply(w.rid, error=f"session {self.session_id!r}: the engine closed before seq {w.seq}")
            self.waiters = []
        self.frames.close()

    # --- processing ------------------------------------------------------------------------------------

    def _next(self) -> _Item | None:
        with self.cond:
            while not self.queue and not self.stopping:
                self.cond.wait()
            if self.stopping:
                return None
            item = self.queue.popleft()
            if isinstance(item, int):
                self.in_progress = item
            return item

    def _peek(self) -> int | None:
        with self.cond:
            return self.queue[0] if self.queue and isinstance(self.queue[0], int) else None

    def _peek_many(self, n: int) -> list[int]:
        """The next (at most n) queued seqs, up to the first item that is not a frame."""
        with self.cond:
            out: list[int] = []
            for item in self.queue:
                if not isinstance(item, int) or len(out) >= n:
                    break
                out.append(item)
            return out

    def _frame(self, seq: int) -> Frame:
        data = self.frames.read_frame(self.session_id, seq)  # sizes and content digest checked
        parts = data.parts

        def ref(name: str) -> ImageRef | None:
            if name not in parts:
                return None
            blob = parts[name]
            return ImageRef(self.frames.part_name(data.record, name), lambda: blob)

        image = ref("image")
        assert image is not None
        return Frame(data.record.t_ns, seq, image, right=ref("right"), depth=ref("depth"))

    def _observe(self, seq: int) -> FrameObservation:
        return self.pipeline.observe(self._frame(seq))

    def _start_observer(self) -> ObserverProcess | None:
        """An observer process for a long queue (a batch, a replay), as the offline run uses one; None
        (and the thread goes on) if it cannot start."""
        from slam_service.pipeline.observe import ObserverProcess

        try:
            return ObserverProcess(self.pipeline.setup, self.pipeline.config)
        except OSError as e:
            log.warning("session %s: no observer process (%s); observing in a thread", self.session_id, e)
            return None

    def _submit(
        self, seq: int, pool: ThreadPoolExecutor, observer: ObserverProcess | None
    ) -> Callable[[], FrameObservation]:
        """Start observing frame seq (in the observer process when there is one); the returned callable
        waits for the observation (a frame's error is raised there, at its turn)."""
        if observer is None:
            fut = pool.submit(self._observe, seq)
            return fut.result
        try:
            remote = observer.submit(self._frame(seq))
        except Exception as e:  # raised at the frame's turn, as the thread path does
            err = e

            def fail() -> FrameObservation:
                raise err

            return fail

        def result() -> FrameObservation:
            obs, timings = remote.result()
            for stage, values in timings.items():
                self.pipeline.stats.stage_ms[stage].extend(values)
            return obs

        return result

    def _process_loop(self) -> None:
        ahead: dict[int, Callable[[], FrameObservation]] = {}  # seq -> its observation, under way
        observer: ObserverProcess | None = None
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="observe") as pool:
            try:
                while True:
                    item = self._next()
                    if item is None:
                        return
                    if isinstance(item, _ReplayCheck):
                        self._check_replay()
                        with self.cond:
                            self._release_waiters()
                        continue
                    if isinstance(item, _Finish):
                        self._finish(item.rid)
                        continue
                    seq = item
                    queued = self._peek_many(_OBSERVER_AHEAD)
                    if observer is None and len(queued) >= _OBSERVER_MIN_QUEUE:
                        observer = self._start_observer()
                    for s in [seq, *(queued if observer is not None else queued[:1])]:
                        if s not in ahead:
                            ahead[s] = self._submit(s, pool, observer)
                    wait = ahead.pop(seq)
                    for stale in [s for s in ahead if s < seq]:
                        del ahead[stale]
                    events: list[Event] = []
                    with self.cond:
                        ingested_at = self._ingested_at.pop(seq, None)
                    try:
                        obs = wait()
                        replaying = self._replaying(seq)
                        if self.fuses_imu and not replaying:
                            self._wait_for_imu(obs.t_ns, ingested_at)
                        with self.pipeline_lock:
                            events, imu_covered = self._feed(seq, obs.t_ns, replaying)
                            res = self.pipeline.route(obs)
                            assert res is not None  # a frame's result
                            self._stream_t_ns = obs.t_ns
                            events += self._frame_done(res, imu_covered)
                    except Exception as e:  # a bad frame never ends the session (DESIGN.md)
                        message = f"frame seq {seq}: {type(e).__name__}: {e}"
                        log.warning("%s\n%s", message, traceback.format_exc())
                        events += self._frame_failed(seq, message)
                    for ev in events:
                        self.send(ev)
                    self.send(self._gauges())
                    with self.cond:  # only now: a waiter's reply must follow the frame's events down the pipe
                        self.in_progress = None
                        self._release_waiters()
            finally:
                if observer is not None:
                    observer.close()

    def _next_id(self) -> int:
        self.event_id += 1
        return self.event_id

    def _gauges(self) -> PipelineGauges:
        """The pipeline's figures after a frame (``/metrics``), read between two frames."""
        with self.pipeline_lock:
            p = self.pipeline
            backend = p.stats.stage_ms.get("backend", [])
            for ms in backend[self._backend_seen :]:
                self._backend_s += ms / 1e3
                self._backend_last_s = ms / 1e3
            self._backend_seen = len(backend)
            ine = p.backend.inertial
            with self.cond:
                return PipelineGauges(
                    self.session_id,
                    self.frames_processed,
                    p.stats.frames_tracked,
                    p.stats.keyframes,
                    self.estimate.state,
                    self._backend_seen,
                    self._backend_s,
                    self._backend_last_s,
                    None if ine is None or not self.fuses_imu else bool(ine.active),
                )

    # --- samples ---------------------------------------------------------------------------------------

    def _replaying(self, seq: int) -> bool:
        """Whether frame ``seq`` is replayed from the restored snapshot (it gets the samples it got then)."""
        with self.cond:
            return self.restoring and self.restore is not None and seq <= self.restore.snapshot.upto_seq

    def _wait_for_imu(self, t_ns: int, ingested_at: float | None) -> None:
        """Wait until the store holds IMU up to ``t_ns``, at most ``imu_wait_s`` after the frame's ingest
        (``ingested_at``, monotonic; None: from now)."""
        deadline = (time.monotonic() if ingested_at is None else ingested_at) + self.imu_wait_s
        while not self.feed.imu_covers(t_ns):
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            with self.cond:
                if self.stopping:
                    return
                self.cond.wait(min(_IMU_POLL_S, remaining))

    def _feed(self, seq: int, t_ns: int, replaying: bool) -> tuple[list[Event], bool | None]:
        """Route the stored samples due before frame ``seq`` (``SampleFeed.take``); returns the events of
        late samples and whether the IMU covered the frame (None: the session fuses no IMU). A sample older
        than one already routed is late: the pipeline keeps it for its next keyframe if it can, else it
        stays stored only (called with the pipeline lock held)."""
        from slam_service.pipeline.slam import PipelineError

        fed = self.feed.take(seq, t_ns, replaying=replaying)
        late: dict[str, list[int]] = {}
        why: dict[str, str] = {}
        for sample in fed.samples:
            stream = _STREAM_OF[type(sample)]
            is_late = self._stream_t_ns is not None and sample.t_ns < self._stream_t_ns
            if is_late:
                late.setdefault(stream, [0, 0])[0] += 1
            try:
                if is_late:
                    self.pipeline.add_sample(sample)
                else:
                    self.pipeline.route(sample)
                    self._stream_t_ns = sample.t_ns
            except PipelineError as e:
                late.setdefault(stream, [0, 0])[1] += 1
                why.setdefault(stream, str(e))
        events: list[Event] = []
        with self.cond:
            for stream, n in fed.counts.items():
                if n:
                    self.digest.samples(seq, stream, n, self.feed.fed_ns[stream])
            for stream, (n_late, n_dropped) in late.items():
                message = f"{n_late} {stream} samples stored after a later frame was tracked; " + (
                    f"{n_dropped} not used: {why[stream]}" if n_dropped else "all used"
                )
                events.append(SamplesEvent(self._next_id(), seq, stream, n_late, n_dropped, message))
            self.sample_cuts = tuple(self.feed.cuts)
        return events, (fed.covered["imu"] if self.fuses_imu else None)

    def _frame_failed(self, seq: int, message: str) -> list[Event]:
        with self.cond:
            self.digest.error(seq, message)
            self.frames_processed += 1
            self.frames_failed += 1
            self.last_processed = seq
            return [FrameErrorEvent(self._next_id(), seq, message)]

    def _frame_done(self, res: TrackingResult, imu_covered: bool | None = None) -> list[Event]:
        """Publish a tracked frame: estimate, digest, events (called with the pipeline lock held)."""
        p = self.pipeline
        T_rect_c0 = p.T_rect_c0
        T: FloatArray | None
        if res.state != "lost":
            rec = p.records[-1]
            assert rec.seq == res.seq
            T = p.output_pose(p.tracker.map.keyframes[rec.ref_kf_id].T_w_c) @ rec.T_kf_c @ T_rect_c0
        elif p.tracker.initialised:
            T = p.output_pose(np.asarray(res.T_w_c)) @ T_rect_c0  # the motion model's prediction
        else:
            T = None  # no map yet (initialisation failed)
        updated: list[tuple[int, FloatArray]] = []
        if res.keyframe is not None:
            for kf_id, kf in p.tracker.map.keyframes.items():
                T_kf = p.output_pose(kf.T_w_c) @ T_rect_c0  # with GPS: in the fixes' frame, as the map
                old = self._kf_sent.get(kf_id)
                if old is None or not np.array_equal(old, T_kf):
                    self._kf_sent[kf_id] = T_kf
                    updated.append((kf_id, T_kf))
        # the PnP pose's covariance carried to the left camera; a lost frame's pose is a prediction: none
        covariance = p.covariance_c0(res) if T is not None and res.state != "lost" else None
        with self.cond:
            previous: EstimateState = self.estimate.state
            state: EstimateState = res.state if T is not None else "initializing"
            self.estimate = Estimate(
                self.session_id,
                state,
                res.reason,
                None if T is None else res.seq,
                None if T is None else res.t_ns,
                T,
                covariance,
                self.frames_processed + 1,
                p.stats.keyframes,
            )
            self.digest.frame(res.seq, res.state, T)
            self.frames_processed += 1
            self.last_processed = res.seq
            events: list[Event] = [
                PoseEvent(
                    self._next_id(), res.seq, res.t_ns, res.state, res.reason, T, res.num_inliers, imu_covered
                )
            ]
            if previous != state and state != "initializing":
                events.append(TrackingEvent(self._next_id(), res.seq, res.state, previous, res.reason))
            if res.keyframe is not None:
                updated.sort(key=lambda u: u[0])
                events.append(
                    KeyframeEvent(
                        self._next_id(),
                        res.seq,
                        res.t_ns,
                        int(res.keyframe.kf_id),
                        np.array([u[0] for u in updated], np.int64),
                        np.stack([u[1] for u in updated]) if updated else np.zeros((0, 4, 4)),
                        len(res.keyframe.landmark_ids),
                    )
                )
            for loop in p.new_loops:
                events.append(
                    LoopEvent(
                        self._next_id(),
                        res.seq,
                        loop.t_ns,
                        loop.kf_id,
                        loop.loop_kf_id,
                        loop.loop_t_ns,
                        loop.refined,
                        loop.fused,
                        loop.correction_m,
                        loop.correction_deg,
                    )
                )
            p.new_loops.clear()
        return events


def keyframe_map_of(pipeline: SlamPipeline) -> KeyframeMap:
    """The pipeline's keyframes, alive landmarks and the keyframes' observations of them (engine.KeyframeMap).

    The same model ``pipeline.run.write_outputs`` writes for the offline run's COLMAP folder (which builds
    it inline, so it is rebuilt here from the same attributes): the tracker's keyframes
    (``tracker.map.keyframes[k].landmark_ids`` / ``.uv``) in the pipeline's camera, poses and points in the
    output frame (``SlamPipeline.output_pose``: with GPS, the fixes')."""
    ids, p_w, colour = pipeline.landmarks()
    kfs = sorted(pipeline.tracker.map.keyframes.values(), key=lambda k: k.kf_id)
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    obs_image, obs_point, obs_uv = [], [], []
    for index, kf in enumerate(kfs):
        lm = np.asarray(kf.landmark_ids, np.int64)
        pos = np.minimum(np.searchsorted(sorted_ids, lm), max(sorted_ids.size - 1, 0))
        seen = sorted_ids[pos] == lm if sorted_ids.size else np.zeros(lm.shape, bool)
        obs_image.append(np.full(int(seen.sum()), index, np.int64))
        obs_point.append(order[pos[seen]].astype(np.int64))
        obs_uv.append(np.asarray(kf.uv, np.float64).reshape(-1, 2)[seen])
    return KeyframeMap(
        camera=pipeline.camera,
        kf_ids=np.array([k.kf_id for k in kfs], np.int64),
        kf_t_ns=np.array([k.t_ns for k in kfs], np.int64),
        T_w_c=np.stack([pipeline.output_pose(k.T_w_c) for k in kfs]) if kfs else np.zeros((0, 4, 4)),
        points=MapPoints(ids.copy(), p_w.copy(), colour.copy()),
        obs_image=np.concatenate(obs_image) if obs_image else np.zeros(0, np.int64),
        obs_point=np.concatenate(obs_point) if obs_point else np.zeros(0, np.int64),
        obs_uv=np.concatenate(obs_uv) if obs_uv else np.zeros((0, 2)),
    )
