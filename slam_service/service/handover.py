"""Frames handed from the API's hook to their session's engine in background threads, in seq order per
session, so that an acknowledgement never waits on a worker (``SessionManager.frame_committed``).

A frame that cannot be handed over now (cap reached, session failed) stays durable and is processed when
the session is next live, logged once per episode. Imports neither gtsam nor OpenCV (the API process
imports it).
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

from slam_service.service.engine import EngineError
from slam_service.service.session_errors import SessionError
from slam_service.service.store import NotFoundError, StoreError

# the manager's log: operators read and configure the hand-over's lines as the session manager's
log = logging.getLogger("slam_service.service.sessions")


class FrameHandOver:
    """Seqs queued per session, drained by one task at a time per session in a thread pool.

    ``ingest(session_id, seq)`` is the manager's; ``lock`` is the manager's lock (the queues are read under
    it with the live sessions) and ``stop`` its shutdown flag."""

    def __init__(
        self,
        ingest: Callable[[str, int], bool],
        *,
        lock: threading.Lock,
        stop: threading.Event,
        max_workers: int,
    ) -> None:
        self._ingest = ingest
        self._lock = lock
        self._stop = stop
        self._done = threading.Condition(lock)
        self._queues: dict[str, collections.deque[int]] = {}
        self._pool = ThreadPoolExecutor(max_workers=max_workers, thread_name_prefix="handoff")
        self._deferred: dict[str, int] = {}  # session -> frames not handed over since it was last live

    def submit(self, session_id: str, seq: int) -> None:
        """Queue ``seq`` for the session's engine and return at once."""
        with self._lock:
            if self._stop.is_set():
                return  # shutting down: the frame is durable, a restore replays it
            queue = self._queues.get(session_id)
            if queue is not None:  # a drain of this session is running: it takes this seq after the others
                queue.append(seq)
                return
            self._queues[session_id] = collections.deque([seq])
        try:
            self._pool.submit(self._drain, session_id)
        except RuntimeError:  # the pool shut down meanwhile
            with self._lock:
                self._queues.pop(session_id, None)
                self._done.notify_all()

    def wait(self, session_id: str, timeout: float = 60.0) -> bool:
        """Wait until the seqs queued for the session were handed over (or failed to be); False after
        ``timeout`` seconds."""
        with self._lock:
            return self._done.wait_for(lambda: session_id not in self._queues, timeout)

    def forget(self, session_id: str) -> None:
        """Drop the session's count of frames not handed over (called with the lock held)."""
        self._deferred.pop(session_id, None)

    def shutdown(self) -> None:
        """Stop the pool (queued frames stay durable) and wake every waiter."""
        self._pool.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            self._queues.clear()
            self._done.notify_all()

    def _drain(self, session_id: str) -> None:
        """Hand the session's queued seqs to its engine, in order (one drain per session at a time)."""
        while True:
            with self._lock:
                queue = self._queues.get(session_id)
                if not queue or self._stop.is_set():
                    self._queues.pop(session_id, None)
                    self._done.notify_all()
                    return
                seq = queue[0]
            try:
                self._hand_over(session_id, seq)
            finally:
                with self._lock:
                    queue.popleft()

    def _hand_over(self, session_id: str, seq: int) -> None:
        """Ingest one queued frame; a frame that cannot be processed now is logged once per episode."""
        try:
            self._ingest(session_id, seq)
        except NotFoundError:
            return  # the session (or the frame with it) was deleted meanwhile
        except (SessionError, EngineError, StoreError) as e:
            with self._lock:
                first = session_id not in self._deferred
                self._deferred[session_id] = self._deferred.get(session_id, 0) + 1
            if first:
                log.warning(
                    "session %s: frame %d is stored but not processed now (%s); stored frames are processed "
                    "when the session is next live (logged once until then)",
                    session_id,
                    seq,
                    e,
                )
            return
        except Exception:
            log.exception(
                "session %s: handing frame %d to its worker failed (it stays stored)", session_id, seq
            )
            return
        with self._lock:
            deferred = self._deferred.pop(session_id, 0)
        if deferred:
            log.info(
                "session %s is live again; %d frames were stored meanwhile without a worker",
                session_id,
                deferred,
            )
