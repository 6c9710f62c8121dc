"""The progress of one running upload operation: its stored metadata and its recent frame rate.

Imports neither gtsam nor OpenCV (the API process imports it).
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Literal

from slam_service.service.store import OperationRecord

Stage = Literal["queued", "unpacking", "tracking", "optimizing", "exporting", "finished"]


class UploadJob:
    """One running operation: its metadata (as stored) and the recent processing rate."""

    def __init__(self, op: OperationRecord, clock: Callable[[], float], window_s: float = 5.0) -> None:
        self.id = op.id
        self.metadata = dict(op.metadata)
        self._clock = clock
        self._window_s = window_s
        self._samples: collections.deque[tuple[float, int]] = collections.deque()
        self.last_write = -float("inf")

    def processed(self, frames_processed: int) -> None:
        """Record the worker's count (monotone across restarts: a replay re-counts its frames)."""
        total = self.metadata.get("frames_total")
        done = max(int(self.metadata.get("frames_done") or 0), frames_processed)
        if total is not None:
            done = min(done, int(total))
        now = self._clock()
        self._samples.append((now, frames_processed))
        while len(self._samples) > 2 and self._samples[0][0] < now - self._window_s:
            self._samples.popleft()
        t0, n0 = self._samples[0]
        if now > t0 and frames_processed >= n0:
            self.metadata["fps"] = (frames_processed - n0) / (now - t0)
        self.metadata["frames_done"] = done
