"""An in-process fake of the ``SessionEngine`` protocol (``slam_service.service.engine``) without a
pipeline, for tests of what drives engines (the session manager, the upload runner, the upload routes).

It processes a frame at once and synchronously by reading it back from the store (so the frame's content
digest is checked), tracks nothing (``initializing``, an empty trajectory and map) and snapshots the list
of frames it processed; a :class:`Gate` holds it at one frame so that a test can act mid-batch. The real
engine is tested in tests/service/test_worker.py.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from slam_service.messages import Trajectory
from slam_service.service.engine import (
    EngineError,
    EngineInfo,
    EngineStatus,
    Estimate,
    EventSink,
    FinishResult,
    KeyframeMap,
    MapPoints,
    PoseCovariances,
    SessionSetup,
    Snapshot,
    StageResults,
)
from slam_service.service.files import FrameStore


@dataclass
class Gate:
    """Holds the fake engine when it processes frame ``at`` until released (``reached`` tells it got there)."""

    at: int | None = None
    reached: threading.Event = field(default_factory=threading.Event)
    release: threading.Event = field(default_factory=threading.Event)


class FakeEngine:
    """Processes a frame by reading it from the store, synchronously; ``made`` collects every engine made."""

    def __init__(
        self, frames: FrameStore, gate: Gate | None = None, made: list[FakeEngine] | None = None
    ) -> None:
        self.frames = frames
        self.gate = gate or Gate()
        self.processed: list[int] = []
        self.setup: SessionSetup | None = None
        self.session_id = ""
        self._alive = False
        if made is not None:
            made.append(self)

    def open(
        self,
        session_id: str,
        setup: SessionSetup,
        config: Mapping[str, Any] | None = None,
        *,
        snapshot: bytes | None = None,
        on_event: EventSink | None = None,
    ) -> EngineInfo:
        self.session_id, self.setup, self._alive = session_id, setup, True
        if snapshot is not None:
            self.processed = list(json.loads(snapshot))
        return EngineInfo(session_id, None, setup.pipeline_mode)

    def ingest(self, seq: int) -> None:
        if seq == self.gate.at:
            self.gate.reached.set()
            assert self.gate.release.wait(30)
        self.frames.read_frame(self.session_id, seq)
        self.processed.append(seq)

    def status(self) -> EngineStatus:
        last = self.processed[-1] if self.processed else None
        return EngineStatus(
            self.session_id, None, True, last, last, len(self.processed), 0, 0, 0, 0, False, "none"
        )

    def estimate(self) -> Estimate:
        return Estimate(self.session_id, "initializing")

    def wait_processed(self, seq: int, timeout: float) -> EngineStatus:
        return self.status()

    def trajectory(self, *, keyframes: bool = False) -> Trajectory:
        return Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))

    def landmarks(self) -> MapPoints:
        return MapPoints(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))

    def keyframe_map(self) -> KeyframeMap:
        raise EngineError("the fake engine keeps no keyframes (the real one: tests/service/test_worker.py)")

    def keyframe_covariances(self) -> PoseCovariances:
        return PoseCovariances(np.zeros(0, np.int64), np.zeros((0, 6, 6)))

    def snapshot(self) -> Snapshot:
        return Snapshot(self.processed[-1] if self.processed else -1, json.dumps(self.processed).encode())

    def finish(self, timeout: float) -> FinishResult:
        """Its (empty) results as both stages: it keeps no keyframes, so no bundle adjustment runs."""
        assert self.setup is not None
        empty = KeyframeMap(
            self.setup.cameras[0],
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 4, 4)),
            self.landmarks(),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros((0, 2)),
        )
        results = StageResults(self.trajectory(), self.trajectory(keyframes=True), empty)
        note = "no final bundle adjustment: the session has 0 keyframes, and it needs at least 2"
        return FinishResult(results, results, len(self.processed), 0, None, note)

    def close(self) -> None:
        self._alive = False

    @property
    def alive(self) -> bool:
        return self._alive
