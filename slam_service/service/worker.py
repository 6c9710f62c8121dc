"""``LocalProcessEngine``: one worker process per live session (issue 3, "Process model"; DESIGN.md).

The API side holds a spawned process and one duplex pipe. Requests (``engine.Request``) go down the pipe;
replies and events come back on it and a reader thread sorts them: a reply resolves the caller waiting on
its ``rid`` (with a timeout), an event goes to the session's ``on_event``. A frame is named by its seq only;
the worker reads the bytes from the data dir (``files.FrameStore.read_frame``, content digest checked).

The worker has two threads. The main one answers the pipe at once: estimates and status from the state
published after each frame, trajectories and landmarks between two frames (under the pipeline lock).
The processing one takes queued seqs in order and runs ``SlamPipeline``; when the next frame is already
queued it is observed (decoded, features, depth) one frame ahead in a helper thread while the current one
is tracked; when a long queue waits (a batch, a replay) the frames go to an observer process instead
(``pipeline/observe.py``, up to 16 ahead), which does not share the GIL, as the offline run does.
``observe`` is a pure function of the frame, so the output does not depend on it (as ``pipeline.run``).

gtsam is imported only in the worker process: ``worker_main`` imports the pipeline; this module's top level
imports neither gtsam nor OpenCV (an import-linter contract and a test check it). The worker's stdout and
stderr (including gtsam's C++ aborts) go to ``sessions/<id>/logs/worker.log``; when a worker dies, the error
quotes the log's tail. A worker whose parent dies sees the pipe close and exits.

Priority. A worker lowers its CPU priority first thing: SLAM is throughput work, while the API's
acknowledgements are latency work that must not queue behind it for a CPU. By default
(``background=True``) it (1) starts a session of its own, which on Linux with autogroup scheduling is a
CPU scheduling group of its own, at the worker's niceness: the kernel shares the CPUs fairly between
groups first, so a worker left in the API's group spends the API's share, and the API's threads then
wait behind other groups of the machine even when the worker itself is niced (measured with
``benchmarks/bench_service.py``, 4 live sessions on 2 shared cores, same run: p99 acknowledgement 47 ms
with the own group against 84 ms at nice +10 alone; the group at nice 0 instead of +10: 74 against 39 ms);
(2) adds ``nice`` (default +10) to its niceness; (3) puts every
thread in ``SCHED_IDLE``, so within a group a waking API thread always takes the CPU first. None of this
needs a privilege; on an idle machine a worker runs as fast as any. A worker in its own session no longer
gets the terminal's SIGINT: it exits when its parent's pipe closes, as before.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import importlib.metadata
import itertools
import logging
import multiprocessing
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from slam_service.messages import Frame, ImageRef, Trajectory
from slam_service.service.engine import (
    CloseRequest,
    EngineError,
    EngineInfo,
    EngineStatus,
    EngineTimeout,
    Estimate,
    EstimateState,
    Event,
    EventSink,
    FloatArray,
    FrameErrorEvent,
    IngestRequest,
    KeyframeEvent,
    KeyframeMap,
    MapPoints,
    OpenRequest,
    PoseEvent,
    ProcessDigest,
    QueryKind,
    QueryRequest,
    ReplaySnapshot,
    Reply,
    Request,
    RestoreCheck,
    SessionSetup,
    Snapshot,
    TrackingEvent,
    WaitRequest,
    WorkerDied,
)
from slam_service.service.files import DataDir, FrameStore, ensure_dir
from slam_service.service.store import check_int

if TYPE_CHECKING:  # the worker side only; see worker_main
    from slam_service.frontend.tracker import FrameObservation, TrackingResult
    from slam_service.pipeline.observe import ObserverProcess
    from slam_service.pipeline.slam import SlamPipeline

LOG_NAME: Final = "worker.log"
MAX_NICE: Final = 19
# Workers run this much nicer than the API process (module docstring, "Priority").
DEFAULT_WORKER_NICE: Final = 10
# ... in a scheduling group of their own and the SCHED_IDLE class (module docstring, "Priority").
DEFAULT_WORKER_BACKGROUND: Final = True
_LOG_TAIL_BYTES: Final = 2000
# the kernel's rate limit on autogroup niceness changes is 100 ms: 10 attempts span a second
AUTOGROUP_ATTEMPTS: Final = 10
AUTOGROUP_RETRY_S: Final = 0.11
# A queue this long (a batch upload, a replay) gets an observer process, as the offline run's long runs do
# (pipeline/observe.py); a live stream, a frame at a time, is observed in a thread. Frames in flight to it:
_OBSERVER_MIN_QUEUE: Final = 8
_OBSERVER_AHEAD: Final = 16
_VERSIONED: Final = ("slam-service", "gtsam", "opencv-python-headless", "numpy", "scipy", "pycolmap")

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


# ======================================================================================================
# worker side
# ======================================================================================================


class _ReplayCheck:
    """Queue marker: the replay of a snapshot's frames ends here; compare the digest."""


_Item = int | _ReplayCheck


@dataclass
class _Restore:
    snapshot: ReplaySnapshot
    data: bytes


class _WorkerSession:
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
        self._kf_sent: dict[int, FloatArray] = {}
        self.versions = library_versions()
        self.thread = threading.Thread(target=self._process_loop, name="process", daemon=True)

    # --- pipe ------------------------------------------------------------------------------------------

    def send(self, message: Reply | Event) -> None:
        with self.send_lock:
            try:
                self.conn.send(message)
            except (OSError, EOFError):  # the parent is gone: nothing to tell
                pass

    def reply(self, rid: int, value: Any = None, error: str | None = None) -> None:
        self.send(Reply(rid, value, error))

    # --- restore ---------------------------------------------------------------------------------------

    def start(self, snapshot: bytes | None) -> int | None:
        """Queue the replay of a snapshot's frames (Option B: they are re-processed) and start processing."""
        upto: int | None = None
        if snapshot is not None:
            snap = ReplaySnapshot.decode(snapshot, self.session_id)
            self.restore = _Restore(snap, snapshot)
            upto = snap.upto_seq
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
                pending=sum(isinstance(i, int) for i in self.queue) + (self.in_progress is not None),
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
                    try:
                        obs = wait()
                        with self.pipeline_lock:
                            res = self.pipeline.track(obs)
                            events = self._frame_done(res)
                    except (
                        Exception
                    ) as e:  # a bad frame never ends the session (issue 3, "Security and bad input")
                        message = f"frame seq {seq}: {type(e).__name__}: {e}"
                        log.warning("%s\n%s", message, traceback.format_exc())
                        events = self._frame_failed(seq, message)
                    for ev in events:
                        self.send(ev)
                    with self.cond:  # only now: a waiter's reply must follow the frame's events down the pipe
                        self.in_progress = None
                        self._release_waiters()
            finally:
                if observer is not None:
                    observer.close()

    def _next_id(self) -> int:
        self.event_id += 1
        return self.event_id

    def _frame_failed(self, seq: int, message: str) -> list[Event]:
        with self.cond:
            self.digest.error(seq, message)
            self.frames_processed += 1
            self.frames_failed += 1
            self.last_processed = seq
            return [FrameErrorEvent(self._next_id(), seq, message)]

    def _frame_done(self, res: TrackingResult) -> list[Event]:
        """Publish a tracked frame: estimate, digest, events (called with the pipeline lock held)."""
        p = self.pipeline
        T_rect_c0 = p.T_rect_c0
        T: FloatArray | None
        if res.state != "lost":
            rec = p.records[-1]
            assert rec.seq == res.seq
            T = p.tracker.map.keyframes[rec.ref_kf_id].T_w_c @ rec.T_kf_c @ T_rect_c0
        elif p.tracker.initialised:
            T = np.asarray(res.T_w_c) @ T_rect_c0  # the motion model's prediction
        else:
            T = None  # no map yet (initialisation failed)
        updated: list[tuple[int, FloatArray]] = []
        if res.keyframe is not None:
            for kf_id, kf in p.tracker.map.keyframes.items():
                T_kf = kf.T_w_c @ T_rect_c0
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
                PoseEvent(self._next_id(), res.seq, res.t_ns, res.state, res.reason, T, res.num_inliers)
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
        return events


_LIBRARY_SETTINGS: Final = contextlib.ExitStack()  # worker side: kept until the process exits


def keyframe_map_of(pipeline: SlamPipeline) -> KeyframeMap:
    """The pipeline's keyframes, alive landmarks and the keyframes' observations of them (engine.KeyframeMap).

    The same model ``pipeline.run.write_outputs`` writes for the offline run's COLMAP folder (which builds
    it inline, so it is rebuilt here from the same attributes): the tracker's keyframes
    (``tracker.map.keyframes[k].landmark_ids`` / ``.uv``) in the pipeline's camera."""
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
        T_w_c=np.stack([k.T_w_c for k in kfs]) if kfs else np.zeros((0, 4, 4)),
        points=MapPoints(ids.copy(), p_w.copy(), colour.copy()),
        obs_image=np.concatenate(obs_image) if obs_image else np.zeros(0, np.int64),
        obs_point=np.concatenate(obs_point) if obs_point else np.zeros(0, np.int64),
        obs_uv=np.concatenate(obs_uv) if obs_uv else np.zeros((0, 2)),
    )


def _redirect_output(log_path: str | None) -> None:
    """Send fds 1 and 2 (Python's and C++'s output) to the session's worker log."""
    if log_path is None:
        return
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    # line-buffered text streams on the new fds, for as long as the process lives
    sys.stdout = open(1, "w", buffering=1, closefd=False)
    sys.stderr = open(2, "w", buffering=1, closefd=False)


def _open_session(conn: Connection, request: OpenRequest) -> _WorkerSession:
    from pydantic import ValidationError

    from slam_service.pipeline.threads import single_threaded_libraries, tune_malloc

    # As the offline run (pipeline/threads.py): the look-ahead observer thread is the parallelism, the
    # libraries' own pools only oversubscribe the cores; image-sized temporaries reuse freed heap blocks.
    # The worker runs nothing else, so both hold for the process's life.
    tune_malloc()
    _LIBRARY_SETTINGS.enter_context(single_threaded_libraries())

    from slam_service.pipeline.slam import PipelineConfig, PipelineError, SensorSetup, SlamPipeline

    setup = request.setup
    try:
        config = PipelineConfig.model_validate(request.config or {})
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise EngineError(f"session {request.session_id!r}: config.{where}: {first['msg']}") from None
    sensor_setup = SensorSetup(
        mode=setup.pipeline_mode,
        cameras=setup.cameras,
        T_b_c=setup.T_b_c,
        depth_scale=setup.depth_scale,
        depth_invalid=setup.depth_invalid,
    )
    try:
        pipeline = SlamPipeline(sensor_setup, config)
    except PipelineError as e:
        raise EngineError(f"session {request.session_id!r}: {e}") from None
    return _WorkerSession(conn, request, pipeline)


def lower_priority(increment: int, *, background: bool = False) -> int:
    """Add ``increment`` (0..19) to this process's niceness (at most 19); returns the new niceness. With
    ``background`` (Linux) the process also leaves the API's scheduling group and class (module docstring,
    "Priority"): a new session (``setsid``) is a new autogroup, given the same niceness, and every thread
    goes to ``SCHED_IDLE``.

    On Linux a niceness and a scheduling class belong to a thread and a new thread inherits its creator's:
    the threads that exist already (numpy's OpenBLAS pool starts when this module is imported, before
    ``worker_main`` runs) are set one by one from ``/proc/self/task``, and every thread started later (the
    pipeline's, OpenCV's and gtsam's pools) inherits the main thread's. None of this needs a privilege
    (raising a niceness, entering ``SCHED_IDLE``, a new session); what the system lacks is skipped."""
    increment = check_int(increment, "worker niceness increment", 0, MAX_NICE)
    target = min(os.getpriority(os.PRIO_PROCESS, 0) + increment, MAX_NICE)
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():  # not Linux: the niceness is the process's
        return os.nice(target - os.getpriority(os.PRIO_PROCESS, 0))
    policy = getattr(os, "SCHED_IDLE", None) if background else None
    if background:
        _own_autogroup(target)
    for task in tasks.iterdir():
        try:
            os.setpriority(os.PRIO_PROCESS, int(task.name), target)
            if policy is not None:
                os.sched_setscheduler(int(task.name), policy, os.sched_param(0))
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
    return os.getpriority(os.PRIO_PROCESS, 0)


def _own_session() -> None:
    """Become the leader of a new session (its own autogroup), unless it is one already."""
    if os.getsid(0) != os.getpid():
        os.setsid()


def _own_autogroup(niceness: int) -> None:
    """Start a new session, hence (with ``CONFIG_SCHED_AUTOGROUP``) a new CPU scheduling group, and set that
    group's niceness: the kernel shares the CPUs fairly between groups first, so a worker in the API's group
    would spend the API's share (module docstring, "Priority"). In a session of its own already (a warm
    spare starts one before it knows its priority) only the niceness is set."""
    _own_session()
    set_autogroup_niceness(Path("/proc/self/autogroup"), niceness)


def set_autogroup_niceness(
    autogroup: Path, niceness: int, *, sleep: Callable[[float], object] = time.sleep
) -> bool:
    """Write ``niceness`` to the ``/proc/PID/autogroup`` file; False (logged) when the kernel refuses.

    Without CAP_SYS_ADMIN the kernel takes one autogroup niceness change per 100 ms, system-wide, and
    answers EAGAIN to the others (kernel/sched/autogroup.c): workers started together retry past it."""
    if not autogroup.is_file():
        return False
    for attempt in range(AUTOGROUP_ATTEMPTS):
        try:
            autogroup.write_text(str(niceness))
            return True
        except OSError as e:
            if e.errno != errno.EAGAIN or attempt == AUTOGROUP_ATTEMPTS - 1:
                log.info("cannot set the autogroup's niceness (%s)", e)  # disabled, or a kernel that refuses
                return False
            sleep(AUTOGROUP_RETRY_S)
    return False


def _log_to(log_path: str | None) -> None:
    """Output and logging of this worker to ``log_path`` (the session's log; None: inherited)."""
    _redirect_output(log_path)
    logging.basicConfig(
        stream=sys.stderr,
        level=logging.INFO,
        format=f"%(asctime)s worker[{os.getpid()}] %(levelname)s %(message)s",
        force=True,
    )


def _preload() -> None:
    """Import what opening a session imports (the pipeline: gtsam, OpenCV, pycolmap), as a warm spare
    does before it is given a session."""
    import pydantic  # noqa: F401

    import slam_service.pipeline.slam  # noqa: F401


def worker_main(
    conn: Connection,
    log_path: str | None,
    max_image_pixels: int | None,
    nice_increment: int = 0,
    background: bool = False,
    preload: bool = False,
) -> None:
    """Entry point of a worker process (spawn): lower its CPU priority, (a warm spare: import the pipeline
    and wait,) open the session, then serve the pipe until closed."""
    if preload:  # a warm spare: its priority comes with its session (it can only be lowered, not raised)
        if Path("/proc/self/task").is_dir():
            _own_session()  # a scheduling group of its own already: the imports do not spend the API's share
        niceness = os.getpriority(os.PRIO_PROCESS, 0)
    else:
        niceness = lower_priority(nice_increment, background=background)
    _log_to(log_path)
    if max_image_pixels is not None:
        os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"] = str(int(max_image_pixels))  # read once, at import cv2
    if preload:
        try:
            _preload()
        except Exception:  # the open below fails the same way and says so in the session's log
            log.exception("preloading the pipeline failed")
    session: _WorkerSession | None = None
    try:
        first = conn.recv()
    except (EOFError, OSError):
        return
    if not isinstance(first, OpenRequest):
        conn.send(Reply(getattr(first, "rid", -1), error=f"the first request must be open, got {first!r}"))
        return
    if first.log_path is not None:
        _log_to(first.log_path)
    if first.priority is not None:
        niceness = lower_priority(first.priority[0], background=first.priority[1])
    try:
        session = _open_session(conn, first)
        upto = session.start(first.snapshot)
    except Exception as e:
        msg = str(e) if isinstance(e, EngineError) else f"{type(e).__name__}: {e}"
        log.error("open failed: %s\n%s", msg, traceback.format_exc())
        conn.send(Reply(first.rid, error=msg))
        return
    log.info("session %s open (%s, niceness %d)", first.session_id, session.pipeline.setup.mode, niceness)
    conn.send(
        Reply(
            first.rid,
            EngineInfo(
                first.session_id, os.getpid(), session.pipeline.setup.mode, first.setup.warnings, upto
            ),
        )
    )
    while True:
        try:
            req = conn.recv()
        except (EOFError, OSError):
            log.info("the parent closed the pipe: exiting")
            os._exit(0)  # do not wait for a frame in flight: the session is restorable
        if isinstance(req, IngestRequest):
            session.ingest(req.seq)
        elif isinstance(req, QueryRequest):
            try:
                session.reply(req.rid, session.query(req.what))
            except Exception as e:
                session.reply(req.rid, error=f"{req.what}: {type(e).__name__}: {e}")
        elif isinstance(req, WaitRequest):
            session.wait(req)
        elif isinstance(req, CloseRequest):
            session.stop()
            session.reply(req.rid, None)
            log.info("closed")
            return
        else:
            session.reply(getattr(req, "rid", -1), error=f"unexpected request {type(req).__name__}")


# ======================================================================================================
# API side
# ======================================================================================================


def _log_tail(path: Path | None) -> str:
    if path is None or not path.is_file():
        return ""
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - _LOG_TAIL_BYTES))
        return f.read().decode(errors="replace").strip()


@dataclass
class _Spare:
    proc: BaseProcess
    conn: Connection


class SparePool:
    """Worker processes spawned ahead ("warm spares", issue 3 batch overhead): each has lowered its
    priority and imported the pipeline (gtsam, OpenCV, pycolmap: about 1 s of CPU here) and waits for its
    first request, so a :class:`LocalProcessEngine` given this pool opens a session in a ready process
    instead of spawning one. A process can lower its priority but not raise it back (unprivileged), so a
    spare waits at the API's niceness, in a session (scheduling group) of its own, and takes the engine's
    priority (``nice``, ``background``) with its session. :meth:`take` hands one out and starts its replacement in the background;
    ``size`` spares are kept (started by :meth:`start`). Spares have no session: their output goes to
    ``logs/spare-worker.log`` under the data directory until a session's log takes over. A spare whose
    parent dies sees its pipe close and exits, like any worker."""

    def __init__(
        self,
        data_dir: str | os.PathLike[str],
        *,
        size: int = 1,
        max_image_pixels: int | None = None,
    ) -> None:
        self.data_dir = DataDir(Path(data_dir))
        self.size = check_int(size, "warm spare workers", 0, 64)
        self.max_image_pixels = max_image_pixels
        self._ready: collections.deque[_Spare] = collections.deque()
        self._lock = threading.Lock()
        self._wanted = threading.Condition(self._lock)
        self._closed = False
        self._filler: threading.Thread | None = None
        self.spawned = 0  # spares started so far (tests, metrics)

    def fits(self, max_image_pixels: int | None) -> bool:
        """Whether this pool's spares run as an engine with this pixel limit would (OpenCV reads it once)."""
        return self.max_image_pixels == max_image_pixels

    def start(self) -> None:
        """Spawn spares up to ``size`` now and after every :meth:`take` (a daemon thread)."""
        with self._lock:
            if self._filler is not None or self._closed or self.size == 0:
                return
            self._filler = threading.Thread(target=self._fill, name="spare-workers", daemon=True)
            self._filler.start()

    def _fill(self) -> None:
        while True:
            with self._lock:
                while not self._closed and len(self._ready) >= self.size:
                    self._wanted.wait()
                if self._closed:
                    return
            try:
                spare = self._spawn()
            except Exception:  # e.g. out of processes: the engines spawn their own meanwhile
                log.exception("cannot start a warm spare worker")
                with self._lock:
                    self._wanted.wait(10.0)
                continue
            with self._lock:
                if self._closed:
                    _stop_spare(spare)
                    return
                self._ready.append(spare)

    def _spawn(self) -> _Spare:
        logs = self.data_dir.root / "logs"
        ensure_dir(logs)
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=worker_main,
            args=(
                child,
                str(logs / "spare-worker.log"),
                self.max_image_pixels,
                0,
                False,
                True,
            ),
            name="slam-worker-spare",
            daemon=True,
        )
        proc.start()
        child.close()
        self.spawned += 1
        return _Spare(proc, parent)

    def take(self) -> _Spare | None:
        """A ready spare (its replacement is started), or None when none is ready."""
        with self._lock:
            while self._ready:
                spare = self._ready.popleft()
                self._wanted.notify_all()
                if spare.proc.is_alive():
                    return spare
                spare.conn.close()  # died waiting (killed): try the next one
        return None

    def close(self) -> None:
        """Stop refilling and end every spare (they exit when their pipe closes)."""
        with self._lock:
            self._closed = True
            spares = list(self._ready)
            self._ready.clear()
            self._wanted.notify_all()
        for spare in spares:
            _stop_spare(spare)
        if self._filler is not None:
            self._filler.join(timeout=30.0)


def _stop_spare(spare: _Spare) -> None:
    spare.conn.close()
    spare.proc.join(timeout=5.0)
    if spare.proc.is_alive():
        spare.proc.terminate()
        spare.proc.join(timeout=5.0)


class LocalProcessEngine:
    """A :class:`~.engine.SessionEngine` running the session in a spawned worker process (module docstring).

    ``data_dir`` is the service's data directory (the worker opens its own store on it). Timeouts [s]:
    ``open_timeout`` covers the spawn and the import of gtsam / OpenCV (2-4 s here); ``request_timeout``
    every query; ``close_timeout`` the worker's clean exit before it is terminated. ``nice`` (0..19) is
    added to the worker's niceness (module docstring, "Priority")."""

    def __init__(
        self,
        data_dir: str | os.PathLike[str],
        *,
        open_timeout: float = 120.0,
        request_timeout: float = 30.0,
        close_timeout: float = 10.0,
        max_image_pixels: int | None = None,
        nice: int = DEFAULT_WORKER_NICE,
        background: bool = DEFAULT_WORKER_BACKGROUND,
        spares: SparePool | None = None,
    ) -> None:
        self.nice = check_int(nice, "worker niceness increment", 0, MAX_NICE)
        self.background = bool(background)
        self.spares = spares
        self.warm: bool | None = None  # after open: whether the session got a warm spare
        self.data_dir = DataDir(Path(data_dir))
        self.open_timeout = open_timeout
        self.request_timeout = request_timeout
        self.close_timeout = close_timeout
        self.max_image_pixels = max_image_pixels
        self.session_id: str | None = None
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None
        self._reader: threading.Thread | None = None
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self._pending: dict[int, Future[Any]] = {}
        self._rids = itertools.count(1)
        self._on_event: EventSink | None = None
        self._dead: str | None = None  # why the worker is gone
        self._log_path: Path | None = None
        self._closing = False

    # --- process ---------------------------------------------------------------------------------------

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    @property
    def sentinel(self) -> int | None:
        """A handle that becomes ready when the worker exits (``multiprocessing.connection.wait``)."""
        return None if self._proc is None else self._proc.sentinel

    @property
    def exitcode(self) -> int | None:
        return None if self._proc is None else self._proc.exitcode

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._dead is None and self._proc.is_alive()

    def _what(self) -> str:
        return f"session {self.session_id!r} (worker {self.pid})"

    def _death(self) -> WorkerDied:
        if self._dead is None:
            return WorkerDied(f"{self._what()} has no worker (not open)")
        return WorkerDied(self._dead)

    def _mark_dead(self) -> None:
        """The pipe closed: say why (exit code, log tail) and fail every waiting call."""
        proc = self._proc
        if proc is not None:
            proc.join(timeout=2.0)
        code = None if proc is None else proc.exitcode
        tail = _log_tail(self._log_path)
        how = "closed" if self._closing and code == 0 else f"died (exit code {code})"
        msg = f"{self._what()} {how}" + (
            f"; its log ends:\n{tail[-600:]}" if tail and not self._closing else ""
        )
        with self._lock:
            if self._dead is None:
                self._dead = msg
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            if not fut.done():
                fut.set_exception(WorkerDied(msg))

    def _read_loop(self) -> None:
        conn = self._conn
        assert conn is not None
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            except Exception:  # an unpicklable message: a bug; keep reading
                log.exception("%s: unreadable message from the worker", self._what())
                continue
            if isinstance(msg, Reply):
                with self._lock:
                    fut = self._pending.pop(msg.rid, None)
                if fut is None or fut.done():
                    continue  # its caller timed out
                if msg.error is not None:
                    fut.set_exception(EngineError(msg.error))
                else:
                    fut.set_result(msg.value)
            elif self._on_event is not None:
                try:
                    self._on_event(msg)
                except Exception:
                    log.exception("%s: the event sink raised", self._what())
        self._mark_dead()

    def _send(self, request: Request) -> None:
        if self._conn is None or self._dead is not None:
            raise self._death()
        with self._send_lock:
            try:
                self._conn.send(request)
            except (OSError, EOFError, ValueError):
                # the reader thread sees the same broken pipe and records why
                if self._reader is not None:
                    self._reader.join(timeout=5.0)
                raise self._death() from None

    def _call(self, make: Callable[[int], Request], what: str, timeout: float | None = None) -> Any:
        rid = next(self._rids)
        fut: Future[Any] = Future()
        with self._lock:
            if self._dead is not None:
                raise WorkerDied(self._dead)
            self._pending[rid] = fut
        self._send(make(rid))
        limit = self.request_timeout if timeout is None else timeout
        try:
            return fut.result(timeout=limit)
        except FutureTimeout:
            with self._lock:
                self._pending.pop(rid, None)
            raise EngineTimeout(f"{self._what()}: no answer to {what} within {limit:g} s") from None

    # --- SessionEngine -------------------------------------------------------------------------------

    def open(
        self,
        session_id: str,
        setup: SessionSetup,
        config: Mapping[str, Any] | None = None,
        *,
        snapshot: bytes | None = None,
        on_event: EventSink | None = None,
    ) -> EngineInfo:
        """Spawn the worker and open the session in it; raises :class:`EngineError` with the worker's reason
        (bad setup or config, unsupported sensor, unreadable snapshot) or :class:`EngineTimeout`."""
        if self._proc is not None:
            raise EngineError(f"engine of {self._what()} is already open; use a new engine per session")
        if not isinstance(setup, SessionSetup):
            raise EngineError(f"setup must be a SessionSetup, got {type(setup).__name__}")
        self.session_id = session_id
        logs = self.data_dir.logs_dir(session_id)  # checks the session id
        ensure_dir(logs)
        self._log_path = logs / LOG_NAME
        self._on_event = on_event
        spare = None
        if self.spares is not None and self.spares.fits(self.max_image_pixels):
            spare = self.spares.take()
        self.warm = spare is not None
        if spare is not None:
            self._proc, self._conn = spare.proc, spare.conn
        else:
            ctx = multiprocessing.get_context("spawn")
            parent, child = ctx.Pipe(duplex=True)
            self._conn = parent
            self._proc = ctx.Process(
                target=worker_main,
                args=(child, str(self._log_path), self.max_image_pixels, self.nice, self.background),
                name=f"slam-worker-{session_id}",
                daemon=True,  # terminated if the API process exits; a killed parent closes the pipe
            )
            self._proc.start()
            child.close()
        log_path = str(self._log_path) if spare is not None else None
        priority = (self.nice, self.background) if spare is not None else None
        self._reader = threading.Thread(target=self._read_loop, name=f"engine-{session_id}", daemon=True)
        self._reader.start()
        cfg = None if config is None else dict(config)
        try:
            info: EngineInfo = self._call(
                lambda rid: OpenRequest(
                    rid, session_id, str(self.data_dir.root), setup, cfg, snapshot, log_path, priority
                ),
                "open",
                self.open_timeout,
            )
        except EngineError:
            self._terminate()
            raise
        return info

    def ingest(self, seq: int) -> None:
        """Tell the worker that frame ``seq`` is durable; returns at once (no reply)."""
        self._send(IngestRequest(check_int(seq, "frame seq")))

    def _query(self, what: QueryKind) -> Any:
        return self._call(lambda rid: QueryRequest(rid, what), what)

    def estimate(self) -> Estimate:
        value: Estimate = self._query("estimate")
        return value

    def status(self) -> EngineStatus:
        if not self.alive:
            raise self._death()
        value: EngineStatus = self._query("status")
        return value

    def wait_processed(self, seq: int, timeout: float) -> EngineStatus:
        """Block until every frame ingested so far with seq <= ``seq`` is processed (and a restore replay is
        done); :class:`EngineTimeout` after ``timeout`` seconds."""
        seq = check_int(seq, "seq", -1)
        value: EngineStatus = self._call(lambda rid: WaitRequest(rid, seq), f"wait for seq {seq}", timeout)
        return value

    def trajectory(self, *, keyframes: bool = False) -> Trajectory:
        value: Trajectory = self._query("keyframes" if keyframes else "trajectory")
        return value

    def landmarks(self) -> MapPoints:
        value: MapPoints = self._query("landmarks")
        return value

    def keyframe_map(self) -> KeyframeMap:
        value: KeyframeMap = self._query("keyframe_map")
        return value

    def snapshot(self) -> Snapshot:
        value: Snapshot = self._query("snapshot")
        return value

    def close(self) -> None:
        """Stop the worker (after the frame in flight; queued frames stay durable for a later replay)."""
        if self._proc is None:
            return
        self._closing = True
        if self.alive:
            try:
                self._call(lambda rid: CloseRequest(rid), "close", self.close_timeout)
            except EngineError as e:
                log.warning("%s: clean close failed (%s); terminating", self._what(), e)
        self._terminate()

    def _terminate(self) -> None:
        proc = self._proc
        if proc is None:
            return
        proc.join(timeout=self.close_timeout if proc.is_alive() and self._closing else 0.1)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=5.0)
        if self._conn is not None:
            self._conn.close()
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=5.0)
        if self._dead is None:
            self._dead = f"{self._what()} closed"

    def __repr__(self) -> str:
        state = "alive" if self.alive else (self._dead or "not open")
        return f"LocalProcessEngine({self.session_id!r}, pid={self.pid}, {state.splitlines()[0]})"
