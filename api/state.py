"""What the /v1 routers share: :class:`ServiceState` holds the settings, the
durable store (open between start-up and shutdown), the key ring, the rate limiter, the ingest counters
and the optional session hooks. The routers reach it through the dependencies of :mod:`api.dependencies`
(``request.app.state.service``).

Nothing touches the disk until :meth:`ServiceState.open` (the app's lifespan): it opens the data directory
and its SQLite database and runs :meth:`~slam_service.service.files.FrameStore.recover`; at shutdown
:meth:`ServiceState.close` closes them. Engines plug in through :class:`SessionHooks` (DESIGN.md, "Process
model"): a factory builds it at start-up from the open state; the routes tell it about new sessions,
durable frames and deletions.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterable
from contextlib import asynccontextmanager
from typing import Any, Final, Protocol, get_args

from api.app import MetricFamily, Sample
from api.auth import PrincipalDependency, RateLimiter, principal_dependency
from api.schemas import SessionCreate
from api.session_metrics import gauge_source, session_families
from api.settings import Settings
from slam_service.service.files import FrameStore, PutResult, RecoveryReport
from slam_service.service.keys import KeyRing
from slam_service.service.store import ANY_OWNER, SessionRecord, SessionState, Store

logger = logging.getLogger("api.state")

_STREAMS: Final = ("imu", "odometry", "gps")


class ServiceNotReady(Exception):
    """The store is not open (the service is starting or stopping): the API answers 503."""


class SessionHooks(Protocol):
    """What the routes tell the session manager (``slam_service.service.sessions``) about sessions.

    Calls may block; the routes make them from worker threads. ``frame_committed`` runs before the
    frame's 202, so it must only queue the frame (the manager hands it to the worker in the background). ``session_created`` raising undoes the
    creation (the error goes to the client); ``frame_committed`` and ``session_deleted`` raising is
    logged: the frame is durable and acknowledged anyway (a restarted worker replays it from the store),
    and a deletion goes ahead."""

    def session_created(self, session: SessionRecord) -> None: ...

    def frame_committed(self, session_id: str, seq: int) -> None: ...

    def session_deleted(self, session_id: str) -> None: ...

    def close(self) -> None: ...


HooksFactory = Callable[["ServiceState"], SessionHooks]


class IngestCounters:
    """Counters of what the routes acknowledged, for ``/metrics`` (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frames: dict[str, int] = {"created": 0, "duplicate": 0}
        self.frame_bytes = 0
        self.samples: dict[str, int] = dict.fromkeys(_STREAMS, 0)
        self.sample_duplicates: dict[str, int] = dict.fromkeys(_STREAMS, 0)

    def frame(self, result: PutResult) -> None:
        """Count one acknowledged frame; only a new frame adds bytes (a duplicate stores nothing)."""
        with self._lock:
            self.frames[result.status] += 1
            if result.status == "created":
                self.frame_bytes += sum(p.size for p in result.record.parts.values())

    def batch(self, stream: str, appended: int, duplicates: int) -> None:
        with self._lock:
            self.samples[stream] += appended
            self.sample_duplicates[stream] += duplicates

    def families(self) -> list[MetricFamily]:
        with self._lock:
            frames = dict(self.frames)
            frame_bytes = self.frame_bytes
            samples = dict(self.samples)
            dups = dict(self.sample_duplicates)
        return [
            MetricFamily(
                "slam_frames_acknowledged_total",
                "counter",
                "Frames acknowledged (202) by result: created (stored now) or duplicate (a re-send)",
                [Sample("slam_frames_acknowledged_total", {"result": r}, n) for r, n in frames.items()],
            ),
            MetricFamily(
                "slam_frame_bytes_acknowledged_total",
                "counter",
                "Bytes of the frame parts stored by acknowledged frames",
                [Sample("slam_frame_bytes_acknowledged_total", {}, frame_bytes)],
            ),
            MetricFamily(
                "slam_samples_appended_total",
                "counter",
                "IMU, odometry and GPS samples stored, by stream",
                [Sample("slam_samples_appended_total", {"stream": s}, n) for s, n in samples.items()],
            ),
            MetricFamily(
                "slam_sample_duplicates_total",
                "counter",
                "Samples re-sent with the values already stored (no effect), by stream",
                [Sample("slam_sample_duplicates_total", {"stream": s}, n) for s, n in dups.items()],
            ),
        ]


class SetupCache:
    """The sensor and validated setup of sessions, by (session id, caller's key id): a session's setup never
    changes, so the frame route reads it from the store once per session and caller, not per frame (each
    store call is a thread hop). The oldest entry goes first beyond ``size``; used from the event loop."""

    def __init__(self, size: int = 4096) -> None:
        self.size = size
        self._entries: dict[tuple[str, str | None], tuple[str, SessionCreate]] = {}

    def get(self, session_id: str, owner: str | None) -> tuple[str, SessionCreate] | None:
        return self._entries.get((session_id, owner))

    def put(self, session_id: str, owner: str | None, sensor: str, setup: SessionCreate) -> None:
        if len(self._entries) >= self.size:
            self._entries.pop(next(iter(self._entries)))
        self._entries[(session_id, owner)] = (sensor, setup)

    def drop(self, session_id: str, owner: str | None) -> None:
        self._entries.pop((session_id, owner), None)


class ServiceState:
    """What the routers share: settings, the open store (after start-up), the key ring, the rate limiter,
    the ingest counters and the optional session hooks. ``principal`` is the auth dependency."""

    def __init__(
        self,
        settings: Settings,
        *,
        hooks_factory: HooksFactory | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.limiter = RateLimiter(settings.rate_limit_per_s, settings.rate_limit_burst, clock=clock)
        self.counters = IngestCounters()
        self.setups = SetupCache()
        self.hooks: SessionHooks | None = None
        self.recovery: RecoveryReport | None = None
        self._hooks_factory = hooks_factory
        self._frames: FrameStore | None = None
        self._keyring: KeyRing | None = None
        self.principal: PrincipalDependency = principal_dependency(lambda: self.keyring, self.limiter)
        # Set when the server starts shutting down, before it waits for open responses (the server of
        # slam_service.service.server sets ``app.state.stopping``): long responses (event streams) end.
        self.stopping = threading.Event()

    # -- lifecycle -------------------------------------------------------------------------------------

    def open(self) -> RecoveryReport:
        """Open the data directory (created if missing), recover after a crash, build the hooks."""
        if self._frames is not None:
            raise ServiceNotReady("the service state is already open")
        self.stopping.clear()
        frames = FrameStore.open(self.settings.data_dir)
        try:
            report = frames.recover()
            keyring = KeyRing(frames.store)
        except BaseException:
            frames.close()
            raise
        removed = (
            len(report.removed_temporary) + len(report.removed_orphans) + len(report.removed_session_dirs)
        )
        if removed:
            logger.warning("start-up recovery removed %d leftover files or directories: %s", removed, report)
        if report.reindexed or report.truncated:
            logger.warning(
                "start-up recovery indexed %d frames from their segments again and cut %d torn tails: %s",
                len(report.reindexed),
                len(report.truncated),
                report,
            )
        if report.unreadable:
            logger.warning(
                "segment records that do not match their digest (never acknowledged): %s", report.unreadable
            )
        if report.missing:
            logger.error("files of acknowledged data are missing (data loss): %s", report.missing)
        self._frames, self._keyring, self.recovery = frames, keyring, report
        if self._hooks_factory is not None:
            try:
                self.hooks = self._hooks_factory(self)
            except BaseException:
                self.close()
                raise
        return report

    def close(self) -> None:
        """Close the hooks and the store; requests answer 503 from now on."""
        hooks, frames = self.hooks, self._frames
        self.hooks, self._frames, self._keyring = None, None, None
        if hooks is not None:
            try:
                hooks.close()
            except Exception:
                logger.exception("closing the session hooks failed")
        if frames is not None:
            frames.close()

    @asynccontextmanager
    async def lifespan(self, app: Any) -> AsyncIterator[None]:
        """ASGI lifespan: open at start-up, close at shutdown (both off the event loop)."""
        await asyncio.to_thread(self.open)
        try:
            yield
        finally:
            await asyncio.to_thread(self.close)

    # -- what routes use -------------------------------------------------------------------------------

    @property
    def frames(self) -> FrameStore:
        if self._frames is None:
            raise ServiceNotReady("the service is not started (its store is closed); retry shortly")
        return self._frames

    @property
    def store(self) -> Store:
        return self.frames.store

    @property
    def keyring(self) -> KeyRing:
        if self._keyring is None:
            raise ServiceNotReady("the service is not started (its key store is closed); retry shortly")
        return self._keyring

    def session_created(self, record: SessionRecord) -> None:
        """Tell the hooks; if they refuse, delete the session again and re-raise."""
        if self.hooks is None:
            return
        try:
            self.hooks.session_created(record)
        except BaseException:
            self.frames.delete_session(record.id, owner=ANY_OWNER)
            raise

    def frame_committed(self, session_id: str, seq: int) -> None:
        """Tell the hooks that frame ``seq`` is durable; a failure is logged (the frame is acknowledged)."""
        if self.hooks is None:
            return
        try:
            self.hooks.frame_committed(session_id, seq)
        except Exception:
            logger.exception(
                "session hooks failed on frame %d of session %s (it stays durable)", seq, session_id
            )

    def session_deleted(self, session_id: str) -> None:
        """Tell the hooks before the session's rows and files go; a failure is logged."""
        if self.hooks is None:
            return
        try:
            self.hooks.session_deleted(session_id)
        except Exception:
            logger.exception("session hooks failed on deleting session %s (deleting it anyway)", session_id)

    # -- readiness and metrics -------------------------------------------------------------------------

    def check_store(self) -> None:
        """Readiness: the store is open and answers a query."""
        self.store.schema_version()

    def collect(self) -> Iterable[MetricFamily]:
        """Metric families: the ingest counters, rate-limited requests, sessions by state, the live sessions'
        pipelines (``api.session_metrics``), recovery."""
        families = self.counters.families()
        families.append(
            MetricFamily(
                "slam_rate_limited_total",
                "counter",
                "Requests refused with 429 by the per-key rate limit",
                [Sample("slam_rate_limited_total", {}, self.limiter.rejected)],
            )
        )
        frames = self._frames
        if frames is not None:
            # A WAL read: it never waits for writers, so it is fine on the scrape.
            counts = dict.fromkeys(get_args(SessionState), 0)
            for s in frames.store.list_sessions(owner=ANY_OWNER):
                counts[s.state] += 1
            families.append(
                MetricFamily(
                    "slam_sessions",
                    "gauge",
                    "Sessions in the store by state",
                    [Sample("slam_sessions", {"state": k}, n) for k, n in counts.items()],
                )
            )
        source = gauge_source(self.hooks)
        if source is not None:
            families += session_families(source())
        report = self.recovery
        if report is not None:
            kinds = {
                "temporary": len(report.removed_temporary),
                "orphan": len(report.removed_orphans),
                "session_dir": len(report.removed_session_dirs),
                "missing": len(report.missing),
                "reindexed": len(report.reindexed),
                "truncated": len(report.truncated),
                "unreadable": len(report.unreadable),
            }
            families.append(
                MetricFamily(
                    "slam_startup_recovery_files",
                    "gauge",
                    "What start-up recovery removed (temporary, orphan, session_dir), found missing, indexed again from "
                    "the frame segments (reindexed), cut off (truncated) or could not use (unreadable)",
                    [Sample("slam_startup_recovery_files", {"kind": k}, n) for k, n in kinds.items()],
                )
            )
        return families
