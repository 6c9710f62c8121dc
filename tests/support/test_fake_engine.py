"""tests.support.fake_engine: the fake reads each frame back from a real FrameStore, holds at its gate, and
resumes from its own snapshot."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.service.engine import EngineError, SessionSetup
from slam_service.service.files import FrameStore
from slam_service.service.store import NotFoundError
from tests.support.fake_engine import FakeEngine, Gate

SETUP = {
    "sensor": "mono",
    "cameras": [
        {
            "model": "pinhole",
            "width": 4,
            "height": 3,
            "intrinsics": {"fu": 5.0, "fv": 5.0, "cu": 1.5, "cv": 1.0},
        }
    ],
}


def _setup() -> SessionSetup:
    return SessionSetup("mono", (CameraModel(4, 3, 5.0, 5.0, 1.5, 1.0),), (np.eye(4),))


def test_frames_are_read_from_the_store_held_at_the_gate_and_snapshotted(tmp_path: Path) -> None:
    frames = FrameStore.open(tmp_path / "data")
    try:
        record = frames.store.create_session("mono", SETUP, owner_key_id=None)
        for seq in range(3):
            frames.put_frame(record.id, seq, 1_000 + seq, {"image": bytes([seq]) * 8})
        made: list[FakeEngine] = []
        gate = Gate(at=1)
        engine = FakeEngine(frames, gate, made)
        assert made == [engine] and not engine.alive
        engine.open(record.id, _setup())
        engine.ingest(0)
        worker = threading.Thread(target=engine.ingest, args=(1,))
        worker.start()
        assert gate.reached.wait(10) and engine.processed == [0]  # held at frame 1
        gate.release.set()
        worker.join(10)
        assert engine.processed == [0, 1] and engine.status().frames_processed == 2
        with pytest.raises(NotFoundError):
            engine.ingest(7)  # not in the store
        assert engine.processed == [0, 1]
        again = FakeEngine(frames)
        again.open(record.id, _setup(), snapshot=engine.snapshot().data)
        assert again.processed == [0, 1] and engine.snapshot().upto_seq == 1
        with pytest.raises(EngineError):
            engine.keyframe_map()
        engine.close()
        assert not engine.alive
    finally:
        frames.close()
