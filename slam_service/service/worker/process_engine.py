"""``LocalProcessEngine``: a :class:`~slam_service.service.engine.SessionEngine` whose session runs in a
worker process of its own, and ``SparePool``, the workers spawned ahead (DESIGN.md, "Process model").

The API side holds a spawned process and one duplex pipe. Requests (``engine.Request``) go down the pipe;
replies and events come back on it and a reader thread sorts them: a reply resolves the caller waiting on
its ``rid`` (with a timeout), an event goes to the session's ``on_event``. A frame is named by its seq
only; the worker reads the bytes from the data dir (``files.FrameStore.read_frame``, content digest
checked). When a worker dies, the error quotes the tail of its log.
"""

from __future__ import annotations

import collections
import itertools
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any, Final

from slam_service.messages import Trajectory
from slam_service.service.data_dir import DataDir
from slam_service.service.durable import ensure_dir
from slam_service.service.engine import (
    CloseRequest,
    EngineError,
    EngineInfo,
    EngineStatus,
    EngineTimeout,
    Estimate,
    EventSink,
    FinishRequest,
    FinishResult,
    IngestRequest,
    KeyframeMap,
    MapPoints,
    OpenRequest,
    PipelineGauges,
    PoseCovariances,
    QueryKind,
    QueryRequest,
    Reply,
    Request,
    SessionSetup,
    Snapshot,
    WaitRequest,
    WorkerDied,
)
from slam_service.service.store import check_int
from slam_service.service.worker.main import worker_main
from slam_service.service.worker.priority import DEFAULT_WORKER_BACKGROUND, DEFAULT_WORKER_NICE, MAX_NICE

LOG_NAME: Final = "worker.log"
DEFAULT_IMU_WAIT_S: Final = 0.5
MAX_IMU_WAIT_S: Final = 60.0
_LOG_TAIL_BYTES: Final = 2000

log = logging.getLogger(__name__)


def check_wait(imu_wait_s: float) -> float:
    """``imu_wait_s`` as a float in [0, MAX_IMU_WAIT_S]; EngineError naming it otherwise."""
    if isinstance(imu_wait_s, bool) or not isinstance(imu_wait_s, int | float):
        raise EngineError(f"imu_wait_s must be a number of seconds, got {imu_wait_s!r}")
    if not 0.0 <= imu_wait_s <= MAX_IMU_WAIT_S:
        raise EngineError(f"imu_wait_s must lie in [0, {MAX_IMU_WAIT_S:g}] s, got {imu_wait_s!r}")
    return float(imu_wait_s)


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
    """Worker processes spawned ahead ("warm spares"), so that opening a session does not wait for a
    spawn and the pipeline's imports (gtsam, OpenCV, pycolmap): each spare has imported the pipeline and
    waits for its first request, and a :class:`LocalProcessEngine` given this pool opens its session in
    one. An unprivileged process can lower its priority but not raise it back, so a spare waits at the
    API's niceness, in a session (scheduling group) of its own, and takes the engine's priority (``nice``,
    ``background``) with its session. :meth:`take` hands one out and starts its replacement in the
    background; ``size`` spares are kept (started by :meth:`start`). A spare's output goes to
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
    """A :class:`~slam_service.service.engine.SessionEngine` running the session in a spawned worker
    process (module docstring).

    ``data_dir`` is the service's data directory (the worker opens its own store on it). Timeouts [s]:
    ``open_timeout`` covers the spawn and the import of gtsam and OpenCV; ``request_timeout``
    every query; ``close_timeout`` the worker's clean exit before it is terminated. ``nice`` (0..19) is
    added to the worker's niceness (``priority.py``). ``imu_wait_s``: how long a frame of an IMU-fusing session
    waits for IMU samples covering it (``child_session``)."""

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
        imu_wait_s: float = DEFAULT_IMU_WAIT_S,
    ) -> None:
        self.nice = check_int(nice, "worker niceness increment", 0, MAX_NICE)
        self.imu_wait_s = check_wait(imu_wait_s)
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
        self.gauges: PipelineGauges | None = None  # the worker's latest (after each frame)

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
            if isinstance(msg, PipelineGauges):
                self.gauges = msg
            elif isinstance(msg, Reply):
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
                    rid,
                    session_id,
                    str(self.data_dir.root),
                    setup,
                    cfg,
                    snapshot,
                    log_path,
                    priority,
                    self.imu_wait_s,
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

    def keyframe_covariances(self) -> PoseCovariances:
        value: PoseCovariances = self._query("keyframe_covariances")
        return value

    def snapshot(self) -> Snapshot:
        value: Snapshot = self._query("snapshot")
        return value

    def finish(self, timeout: float) -> FinishResult:
        """The final bundle adjustment, after every frame ingested so far (``engine.FinishRequest``);
        :class:`EngineTimeout` after ``timeout`` seconds, :class:`WorkerDied` if the worker dies meanwhile."""
        value: FinishResult = self._call(lambda rid: FinishRequest(rid), "finish", timeout)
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
