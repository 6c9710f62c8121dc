"""``SessionManager``: the live sessions of the API process and their engines (DESIGN.md, "Process model").

- Live sessions are capped (default ``os.cpu_count()``): opening one more evicts the least recently used
  idle session (no frame pending); when every live session is busy, :class:`CapacityError` (HTTP 503).
  Idle sessions (no call for ``idle_timeout_s``, nothing pending) are snapshotted and their worker stopped.
- A worker that died is restarted and its session restored: the latest snapshot (a replay snapshot,
  ``engine.ReplaySnapshot``), then the frames logged after it, so a restored session's trajectory is the
  uninterrupted one, bit for bit. A session whose worker dies ``max_restarts`` times within
  ``restart_window_s`` (a frame that crashes the pipeline crashes every replay) is marked ``failed``.
- Frames are processed in seq order, live and in a replay, so both give the same result: :meth:`put_frame`
  stores and ingests a frame under the session's lock and refuses a seq below the last stored one
  (:class:`FrameOrderError`, HTTP 409).
- Events go to a per-session :class:`~.event_log.EventLog` that outlives engine restarts; a restored
  engine re-emits the ids of its replay, which the log drops, so a client resuming from
  ``Last-Event-ID`` sees each once.
  A ``frame_error`` event (a stored frame the worker could not process) is also recorded in the store
  (``Store.reject_frame``), so the session lists its rejected frames after any restart.
- Deleting a session (:meth:`SessionManager.session_deleted`) stops its worker at once and keeps it
  stopped: whatever still runs for it (its batch upload, a frame hand-over) gets
  :class:`SessionDeletedError` (a ``NotFoundError``) instead of a new worker.
- Workers run below the API's priority (``worker.priority``: nice ``worker_nice``, a scheduling group of
  their own, SCHED_IDLE), so acknowledgements do not wait for a CPU behind SLAM. A batch upload's worker
  (its session id is its operation's) runs at ``batch_worker_nice`` (default 0): an upload is one job its
  client waits for as a whole, like an offline ``slam-service run``, and a group at +10 would yield the
  CPUs to every other process of the machine. A warm spare worker (``worker.SparePool``) is kept ready.
- :meth:`frame_committed`, the API's hook, only queues the frame (:class:`~.handover.FrameHandOver`): the
  hand-over to the worker may open, restore or evict sessions, and an acknowledgement never waits on it.

Calls block (engine round trips, fsync): the asyncio API calls them through ``asyncio.to_thread``.
``maintain()`` does the periodic work (restarts, evictions, snapshots); ``start()`` runs it in a thread.

One module past 500 lines: opening, restoring, ingesting, snapshots, eviction and maintenance are one
state machine over the live sessions, under the same locks.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from slam_service.messages import Trajectory
from slam_service.service.engine import (
    EngineError,
    EngineInfo,
    EngineStatus,
    Estimate,
    Event,
    FinishResult,
    FrameErrorEvent,
    KeyframeMap,
    MapPoints,
    PipelineGauges,
    PoseCovariances,
    SessionEngine,
    SessionSetup,
    WorkerDied,
)
from slam_service.service.engine_errors import START_MAP_REFUSED
from slam_service.service.event_log import EventLog
from slam_service.service.files import FrameStore, PutResult
from slam_service.service.handover import FrameHandOver
from slam_service.service.session_errors import (
    CapacityError,
    FrameOrderError,
    ServiceStoppingError,
    SessionDeletedError,
    SessionError,
    SessionFailedError,
)
from slam_service.service.store import (
    ANY_OWNER,
    NotFoundError,
    SessionRecord,
    SnapshotRecord,
    StoreError,
    check_int,
)
from slam_service.service.worker import (
    DEFAULT_IMU_WAIT_S,
    DEFAULT_WORKER_BACKGROUND,
    DEFAULT_WORKER_NICE,
    MAX_NICE,
    LocalProcessEngine,
    SparePool,
)

log = logging.getLogger(__name__)

EngineFactory = Callable[[], SessionEngine]


@dataclass
class _Live:
    """A live session: its engine and what the manager knows about it."""

    session_id: str
    engine: SessionEngine
    info: EngineInfo
    last_used: float
    last_ingested: int | None
    covered_upto: int = -1  # frames up to this seq came with the snapshot the engine restored
    ingested: set[int] = field(default_factory=set)  # seqs after covered_upto told to this engine
    frames_at_snapshot: int = 0


@dataclass
class MaintenanceReport:
    """What one :meth:`SessionManager.maintain` pass did."""

    restarted: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    evicted: list[str] = field(default_factory=list)
    snapshotted: list[str] = field(default_factory=list)


class SessionManager:
    """Live sessions over a :class:`~.files.FrameStore` (module docstring)."""

    def __init__(
        self,
        frames: FrameStore,
        *,
        engine_factory: EngineFactory | None = None,
        max_live: int | None = None,
        idle_timeout_s: float = 300.0,
        snapshot_every: int = 200,
        keep_snapshots: int = 2,
        max_restarts: int = 3,
        restart_window_s: float = 600.0,
        event_log_size: int = 10_000,
        worker_nice: int = DEFAULT_WORKER_NICE,
        worker_background: bool = DEFAULT_WORKER_BACKGROUND,
        warm_spares: int = 1,
        batch_worker_nice: int = 0,
        imu_wait_s: float = DEFAULT_IMU_WAIT_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.frames = frames
        self.store = frames.store
        self.worker_nice = check_int(worker_nice, "worker_nice", 0, MAX_NICE)
        self.worker_background = bool(worker_background)
        # Workers spawned ahead for the default engines (worker.SparePool), started by start().
        self.spares: SparePool | None = None
        if engine_factory is None and check_int(warm_spares, "warm_spares", 0, 64) > 0:
            self.spares = SparePool(frames.data_dir.root, size=warm_spares)
        self.batch_worker_nice = check_int(batch_worker_nice, "batch_worker_nice", 0, MAX_NICE)
        self.imu_wait_s = imu_wait_s  # a frame waits this long for its IMU (worker.child_session)
        self._custom_factory = engine_factory is not None
        self.engine_factory: EngineFactory = engine_factory or (
            lambda: LocalProcessEngine(
                self.frames.data_dir.root,
                nice=self.worker_nice,
                background=self.worker_background,
                spares=self.spares,
                imu_wait_s=self.imu_wait_s,
            )
        )
        self.max_live = check_int(max_live if max_live is not None else (os.cpu_count() or 1), "max_live", 1)
        self.idle_timeout_s = idle_timeout_s
        self.snapshot_every = check_int(snapshot_every, "snapshot_every", 1)
        self.keep_snapshots = check_int(keep_snapshots, "keep_snapshots", 1)
        self.max_restarts = check_int(max_restarts, "max_restarts", 0)
        self.restart_window_s = restart_window_s
        self.event_log_size = event_log_size
        self.clock = clock
        self._lock = threading.Lock()  # guards the dicts below (never held during an engine call)
        self._live: dict[str, _Live] = {}
        self._opening: set[str] = set()  # sessions starting: they hold a slot under the cap
        self._session_locks: dict[str, threading.RLock] = collections.defaultdict(threading.RLock)
        self._logs: dict[str, EventLog] = {}
        self._deaths: dict[str, collections.deque[float]] = collections.defaultdict(collections.deque)
        self._monitor: threading.Thread | None = None
        self._stop = threading.Event()
        self._handover = FrameHandOver(
            self.ingest, lock=self._lock, stop=self._stop, max_workers=max(2, self.max_live)
        )
        # sessions told deleted whose row may still exist: never opened again (pruned by maintain())
        self._deleted: set[str] = set()

    # --- lifecycle -------------------------------------------------------------------------------------

    def engine_for(self, session_id: str) -> SessionEngine:
        """An engine for the session: the factory's; by default a worker process at the live priority, or,
        for the session of a batch upload (its id is its operation's), at ``batch_worker_nice`` (module
        docstring)."""
        if self._custom_factory:
            return self.engine_factory()
        try:
            self.store.get_operation(session_id, owner=ANY_OWNER)
        except NotFoundError:
            return self.engine_factory()
        return LocalProcessEngine(
            self.frames.data_dir.root,
            nice=self.batch_worker_nice,
            background=self.worker_background,
            spares=self.spares,
            imu_wait_s=self.imu_wait_s,
        )

    def start(self, poll_interval_s: float = 0.5) -> None:
        """Run :meth:`maintain` every ``poll_interval_s`` in a daemon thread; spawn the warm spare workers."""
        if self._monitor is not None:
            return
        self._stop.clear()
        if self.spares is not None:
            self.spares.start()

        def loop() -> None:
            while not self._stop.wait(poll_interval_s):
                try:
                    self.maintain()
                except Exception:  # the monitor must outlive any one failure
                    log.exception("session maintenance failed")

        self._monitor = threading.Thread(target=loop, name="session-monitor", daemon=True)
        self._monitor.start()

    def shutdown(self) -> None:
        """Stop the monitor and the hand-over (queued frames stay durable), snapshot and close every live
        session."""
        self._stop.set()
        if self._monitor is not None:
            self._monitor.join()
            self._monitor = None
        if self.spares is not None:
            self.spares.close()
        self._handover.shutdown()
        for sid in self.live_sessions():
            try:
                self.evict(sid)
            except Exception:
                log.exception("session %s: stopping on shutdown failed", sid)
                self.forget(sid, delete_log=False)

    def __enter__(self) -> SessionManager:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()

    def live_sessions(self) -> list[str]:
        with self._lock:
            return list(self._live)

    def pipeline_gauges(self) -> list[PipelineGauges]:
        """The latest figures of each live session's pipeline (``/metrics``; no engine call: the workers
        send them after each frame)."""
        with self._lock:
            engines = [live.engine for live in self._live.values()]
        gauges = [getattr(e, "gauges", None) for e in engines]
        return [g for g in gauges if isinstance(g, PipelineGauges)]

    def events(self, session_id: str) -> EventLog:
        """The session's event log (created on first use; kept across restarts and evictions)."""
        with self._lock:
            ev = self._logs.get(session_id)
            if ev is None:
                ev = self._logs[session_id] = EventLog(self.event_log_size)
            return ev

    # --- opening and restoring ---------------------------------------------------------------------------

    def open(self, session_id: str) -> EngineInfo:
        """Make the session live (restoring it if it was evicted or its worker died); returns its engine info."""
        return self._live_session(session_id).info

    def _live_session(self, session_id: str) -> _Live:
        with self._lock:
            live = self._live.get(session_id)
        if live is not None and live.engine.alive:
            live.last_used = self.clock()
            return live
        with self._session_locks[session_id]:
            with self._lock:
                live = self._live.get(session_id)
            if live is not None and live.engine.alive:
                live.last_used = self.clock()
                return live
            if session_id in self._deleted:
                raise SessionDeletedError(f"session {session_id!r} was deleted")
            if live is not None:  # its worker died
                return self._restart(live)
            self._reserve(session_id)
            try:
                return self._start(session_id)
            finally:
                with self._lock:
                    self._opening.discard(session_id)

    def _reserve(self, session_id: str) -> None:
        """Take a slot under the cap for ``session_id``, evicting least recently used idle sessions."""
        while True:
            with self._lock:
                if len(self._live) + len(self._opening) < self.max_live:
                    self._opening.add(session_id)
                    return
                candidates = sorted(self._live.values(), key=lambda s: s.last_used)
            for victim in candidates:
                if victim.session_id == session_id:
                    continue
                try:
                    busy = victim.engine.alive and victim.engine.status().pending > 0
                except EngineError:
                    busy = False
                if not busy and self.evict(victim.session_id):
                    break
            else:
                with self._lock:
                    if len(self._live) < len(candidates):  # a session left meanwhile: try again
                        continue
                raise CapacityError(
                    f"session {session_id!r} cannot open: {self.max_live} live sessions (the cap), all "
                    "processing frames or starting; retry later"
                )

    def _start(self, session_id: str) -> _Live:
        """Open an engine for the session from the store: setup, latest snapshot, then the later frames."""
        record = self.store.get_session(session_id, owner=ANY_OWNER)
        if record.state == "failed":
            raise SessionFailedError(f"session {session_id!r} failed (its worker kept dying); it cannot run")
        try:
            setup = SessionSetup.from_document(record.setup)
        except EngineError as e:
            raise SessionError(f"session {session_id!r}: stored setup is invalid: {e}") from e
        config = record.setup.get("config")
        if config is not None and not isinstance(config, Mapping):
            raise SessionError(f"session {session_id!r}: stored config must be an object")
        sink = self._event_sink(session_id)
        engine: SessionEngine | None = None
        info: EngineInfo | None = None
        upto = -1
        for snap in self._snapshots_newest_first(session_id):
            try:
                data = self.frames.read_snapshot(snap)
                engine = self.engine_for(session_id)
                info = engine.open(session_id, setup, config, snapshot=data, on_event=sink)
                upto = snap.upto_seq
                break
            except (StoreError, EngineError) as e:
                log.warning(
                    "session %s: snapshot %s unusable (%s); trying an older one", session_id, snap.path, e
                )
                if engine is not None:
                    engine.close()
                engine = None
        if engine is None or info is None:  # no (usable) snapshot: replay every frame
            engine = self.engine_for(session_id)
            try:
                info = engine.open(session_id, setup, config, on_event=sink)
            except EngineError as e:
                engine.close()
                if setup.map_id is not None and START_MAP_REFUSED in str(e):  # it can never run
                    self.store.set_session_state(session_id, "failed", owner=ANY_OWNER)
                    raise SessionFailedError(f"session {session_id!r} failed: {e}") from e
                raise SessionError(f"session {session_id!r} cannot open: {e}") from e
        live = _Live(session_id, engine, info, self.clock(), upto if upto >= 0 else None, upto)
        try:
            for rec in self.store.list_frames(session_id, after_seq=upto):
                engine.ingest(rec.seq)
                live.last_ingested = rec.seq
                live.ingested.add(rec.seq)
        except EngineError:
            engine.close()
            raise
        with self._lock:
            self._live[session_id] = live
        log.info("session %s live (worker %s, restored up to seq %s)", session_id, info.pid, upto)
        return live

    def _event_sink(self, session_id: str) -> Callable[[Event], bool]:
        """Where the session's engine sends its events: the event log, after a frame error is recorded
        as the frame's rejection (a replay's again is a no-op)."""
        log_append = self.events(session_id).append

        def sink(event: Event) -> bool:
            if isinstance(event, FrameErrorEvent):
                try:
                    self.store.reject_frame(session_id, event.seq, event.message)
                except StoreError as e:  # the event still reaches its subscribers
                    log.warning("session %s: frame %d rejected, not recorded: %s", session_id, event.seq, e)
            return log_append(event)

        return sink

    def _snapshots_newest_first(self, session_id: str) -> list[SnapshotRecord]:
        return sorted(self.store.list_snapshots(session_id), key=lambda s: s.upto_seq, reverse=True)

    def _restart(self, live: _Live) -> _Live:
        """Replace a dead engine (called with the session lock held)."""
        sid = live.session_id
        why = getattr(live.engine, "exitcode", None)
        now = self.clock()
        deaths = self._deaths[sid]
        deaths.append(now)
        while deaths and deaths[0] < now - self.restart_window_s:
            deaths.popleft()
        live.engine.close()
        with self._lock:
            self._live.pop(sid, None)
        if len(deaths) > self.max_restarts:
            self.store.set_session_state(sid, "failed", owner=ANY_OWNER)
            raise SessionFailedError(
                f"session {sid!r}: its worker died {len(deaths)} times within {self.restart_window_s:g} s "
                f"(last exit code {why}); the session is marked failed"
            )
        log.warning("session %s: worker died (exit code %s); restarting", sid, why)
        return self._start(sid)

    # --- frames ------------------------------------------------------------------------------------------

    def put_frame(self, session_id: str, seq: int, t_ns: int, parts: Mapping[str, bytes]) -> PutResult:
        """Store a frame durably (``FrameStore.put_frame``) and ingest it; a re-send is a no-op.

        The session is made live first (a :class:`CapacityError` stores nothing). A new seq below the last
        stored one raises :class:`FrameOrderError`: it would be processed out of order."""
        seq = check_int(seq, "frame seq")
        with self._session_locks[session_id]:
            live = self._live_session(session_id)
            if self.store.find_frame(session_id, seq) is None:
                last = self.store.last_frame_seq(session_id)
                if last is not None and seq < last:
                    raise FrameOrderError(
                        f"frame seq {seq} of session {session_id!r} arrives after seq {last}: frames are "
                        "processed in seq order; send them in increasing seq"
                    )
            result = self.frames.put_frame(session_id, seq, t_ns, parts, in_order=True)
            if result.status == "created":
                self._ingest(live, seq)
            return result

    def ingest(self, session_id: str, seq: int) -> bool:
        """Process frame ``seq``, already stored; False when it was already ingested (e.g. by a restore).

        A stored frame below the last ingested seq that was never ingested raises :class:`FrameOrderError`:
        it stays durable, but processing it now would break the seq order (store frames through
        :meth:`put_frame`, which refuses such a frame before storing it)."""
        seq = check_int(seq, "frame seq")
        self.store.get_frame(session_id, seq)
        with self._session_locks[session_id]:
            live = self._live_session(session_id)
            if live.last_ingested is not None and seq <= live.last_ingested:
                if seq <= live.covered_upto or seq in live.ingested:
                    return False
                raise FrameOrderError(
                    f"frame seq {seq} of session {session_id!r} was stored after seq {live.last_ingested} was "
                    "ingested: frames are processed in seq order; it is not processed live"
                )
            self._ingest(live, seq)
            return True

    def _ingest(self, live: _Live, seq: int) -> None:
        try:
            live.engine.ingest(seq)
        except WorkerDied:
            # the restart ingests every stored frame after the snapshot, this one included
            self._restart(live)
            return
        live.last_ingested = seq
        live.ingested.add(seq)
        live.last_used = self.clock()

    # --- reads -------------------------------------------------------------------------------------------

    def _call(self, session_id: str, fn: Callable[[SessionEngine], Any]) -> Any:
        """``fn(engine)``; if the worker died meanwhile, restart it once and retry."""
        live = self._live_session(session_id)
        try:
            return fn(live.engine)
        except WorkerDied:
            with self._session_locks[session_id]:
                with self._lock:
                    current = self._live.get(session_id)
                if current is live:
                    self._restart(live)
            return fn(self._live_session(session_id).engine)

    def estimate(self, session_id: str) -> Estimate:
        value: Estimate = self._call(session_id, lambda e: e.estimate())
        return value

    def status(self, session_id: str) -> EngineStatus:
        value: EngineStatus = self._call(session_id, lambda e: e.status())
        return value

    def wait_processed(self, session_id: str, seq: int | None = None, timeout: float = 60.0) -> EngineStatus:
        """Wait until the frames up to ``seq`` (default: the last ingested) are processed (frames queued by
        :meth:`frame_committed` are handed over first)."""
        self.wait_handed_over(session_id, timeout)
        live = self._live_session(session_id)
        target = live.last_ingested if seq is None else seq
        value: EngineStatus = self._call(
            session_id, lambda e: e.wait_processed(-1 if target is None else target, timeout)
        )
        return value

    def trajectory(self, session_id: str, *, keyframes: bool = False) -> Trajectory:
        value: Trajectory = self._call(session_id, lambda e: e.trajectory(keyframes=keyframes))
        return value

    def landmarks(self, session_id: str) -> MapPoints:
        value: MapPoints = self._call(session_id, lambda e: e.landmarks())
        return value

    def keyframe_map(self, session_id: str) -> KeyframeMap:
        value: KeyframeMap = self._call(session_id, lambda e: e.keyframe_map())
        return value

    def keyframe_covariances(self, session_id: str) -> PoseCovariances:
        value: PoseCovariances = self._call(session_id, lambda e: e.keyframe_covariances())
        return value

    def finish(self, session_id: str, timeout: float = 3600.0) -> FinishResult:
        """The session's final bundle adjustment, in its worker, after every stored frame (those queued by
        :meth:`frame_committed` are handed over first). A worker that dies meanwhile (kill -9 during the
        adjustment) is restarted from its snapshot and the replay of its frames, which reproduces the state
        the adjustment started from bit for bit, and is asked again; after ``max_restarts`` deaths the
        session is failed (:class:`SessionFailedError`). While the service stops, a dead worker is not
        restarted: :class:`ServiceStoppingError` (the finish operation resumes at the next start)."""
        self.wait_handed_over(session_id, timeout)
        while True:
            live = self._live_session(session_id)
            try:
                value: FinishResult = live.engine.finish(timeout)
                return value
            except WorkerDied as e:
                if self._stop.is_set():
                    raise ServiceStoppingError(
                        f"session {session_id!r}: the service is stopping ({str(e).splitlines()[0]})"
                    ) from None
                with self._session_locks[session_id]:
                    with self._lock:
                        current = self._live.get(session_id)
                    if current is live:  # else the monitor restarted it already
                        self._restart(live)

    # --- snapshots, eviction -----------------------------------------------------------------------------

    def snapshot(self, session_id: str) -> SnapshotRecord:
        """Snapshot the live session into the store (older snapshots beyond ``keep_snapshots`` are removed)."""
        with self._session_locks[session_id]:
            return self._snapshot(self._live_session(session_id))

    def _snapshot(self, live: _Live) -> SnapshotRecord:
        """(Called with the session lock held.)"""
        sid = live.session_id
        snap = live.engine.snapshot()
        status = live.engine.status()
        record = self.frames.put_snapshot(sid, snap.upto_seq, snap.data)
        live.frames_at_snapshot = status.frames_processed
        for old in self._snapshots_newest_first(sid)[self.keep_snapshots :]:
            self.store.delete_snapshot(sid, old.upto_seq)
            self.frames.data_dir.resolve(old.path).unlink(missing_ok=True)
        return record

    def evict(self, session_id: str) -> bool:
        """Snapshot the session and stop its worker; False if it was not live. A failed snapshot is logged
        (the session restores from an older one, replaying more frames): the worker stops anyway."""
        with self._session_locks[session_id]:
            with self._lock:
                live = self._live.get(session_id)
            if live is None:
                return False
            if live.engine.alive:
                try:
                    self._snapshot(live)
                except (EngineError, StoreError) as e:
                    log.warning("session %s: snapshot before eviction failed: %s", session_id, e)
            live.engine.close()
            with self._lock:
                self._live.pop(session_id, None)
        log.info("session %s evicted", session_id)
        return True

    def forget(self, session_id: str, *, delete_log: bool = True) -> None:
        """Stop the session's worker without a snapshot (before the session is deleted)."""
        with self._session_locks[session_id]:
            with self._lock:
                live = self._live.pop(session_id, None)
                ev = self._logs.pop(session_id, None) if delete_log else None
            if live is not None:
                live.engine.close()
            if ev is not None:
                ev.close()

    # --- the API's session hooks (api.service_app.SessionHooks) -----------------------------------------

    def session_created(self, session: SessionRecord) -> None:
        """A new session: open it now, so that a setup or config the pipeline refuses fails the creation."""
        self.open(session.id)

    def frame_committed(self, session_id: str, seq: int) -> None:
        """A frame the route stored: queue its hand-over (module docstring) and return at once."""
        self._handover.submit(session_id, check_int(seq, "frame seq"))

    def wait_handed_over(self, session_id: str, timeout: float = 60.0) -> bool:
        """Wait until the frames queued by :meth:`frame_committed` for the session were handed over (or
        failed to be); False after ``timeout`` seconds."""
        return self._handover.wait(session_id, timeout)

    def session_deleted(self, session_id: str) -> None:
        """Stop the session's worker now, before its rows and files go, and keep it stopped: a caller
        still running for it (its batch upload) gets :class:`SessionDeletedError` instead of a new worker.
        Under the session lock, so a worker being started for it is started, then stopped."""
        with self._session_locks[session_id]:
            with self._lock:
                self._deleted.add(session_id)
                self._handover.forget(session_id)
            self.forget(session_id)

    def close(self) -> None:
        self.shutdown()

    # --- maintenance ------------------------------------------------------------------------------------

    def maintain(self) -> MaintenanceReport:
        """Restart dead workers, evict idle sessions, take periodic snapshots (every ``snapshot_every`` frames)."""
        report = MaintenanceReport()
        now = self.clock()
        with self._lock:
            lives = list(self._live.values())
            deleted = list(self._deleted)
        for sid in deleted:  # once the row is gone, opening the session fails on its own (NotFoundError)
            try:
                self.store.get_session(sid, owner=ANY_OWNER)
            except NotFoundError:
                with self._lock:
                    self._deleted.discard(sid)
            except StoreError:
                pass
        for live in lives:
            sid = live.session_id
            try:
                if not live.engine.alive:
                    with self._session_locks[sid]:
                        with self._lock:
                            current = self._live.get(sid)
                        if current is live:
                            self._restart(live)
                            report.restarted.append(sid)
                    continue
                status = live.engine.status()
                if status.restoring:
                    continue
                if status.pending == 0 and now - live.last_used >= self.idle_timeout_s:
                    if self.evict(sid):
                        report.evicted.append(sid)
                    continue
                if status.frames_processed - live.frames_at_snapshot >= self.snapshot_every:
                    with self._session_locks[sid]:
                        self._snapshot(live)
                    report.snapshotted.append(sid)
            except SessionFailedError as e:
                log.error("%s", e)
                report.failed.append(sid)
            except (EngineError, SessionError, StoreError) as e:
                log.warning("session %s: maintenance: %s", sid, e)
        return report
