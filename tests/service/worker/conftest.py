"""Fixtures of the worker tests: a simulated RGB-D sequence stored as two sessions' frames, the same
pipeline run in this process (the oracle: the pipeline is deterministic, so a worker's results must be
identical, bit for bit), and one worker run over every frame, snapshotted on the way."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from slam_service.io.sequence import open_sequence
from slam_service.messages import Trajectory
from slam_service.pipeline.run import sensor_setup
from slam_service.pipeline.slam import SlamPipeline
from slam_service.service.engine import Event, SessionSetup, Snapshot
from slam_service.service.files import FrameStore
from slam_service.service.worker import LocalProcessEngine
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

SNAP_EARLY = 2  # the run snapshots the worker after these seqs
SNAP_MID = 15


@dataclass
class Reference:
    """The in-process run: per-frame states, final trajectories and map."""

    states: list[str]
    trajectory: Trajectory
    keyframes: Trajectory
    landmarks: tuple[np.ndarray, np.ndarray, np.ndarray]


@dataclass
class Setting:
    root: Path
    frames: FrameStore
    setup: SessionSetup
    n: int
    t_ns: list[int]
    ref: Reference
    seq_dir: Path


@pytest.fixture(scope="package")
def setting(tmp_path_factory: pytest.TempPathFactory) -> Setting:
    seq_dir = tmp_path_factory.mktemp("sim") / "seq"
    cfg = SimulationConfig.model_validate(
        {
            "layout": "tum",
            "sensor": "rgbd",
            "duration_s": 1.5,
            "seed": 3,
            "camera": {"width": 320, "height": 240},
        }
    )
    simulate_sequence(cfg, seq_dir)
    root = tmp_path_factory.mktemp("data")
    frames = FrameStore.open(root)
    with open_sequence(seq_dir) as seq:
        # the reference: the offline path (pipeline.run.sensor_setup), not the session JSON
        pipeline = SlamPipeline(sensor_setup(seq, "rgbd"))
        states: list[str] = [pipeline.process(f).state for f in seq.frame_list]
        ref = Reference(states, pipeline.trajectory(), pipeline.keyframe_trajectory(), pipeline.landmarks())
        setup = SessionSetup(
            "rgbd",
            tuple(seq.cameras[:1]),
            tuple(np.asarray(T) for T in seq.T_b_c[:1]),
            float(seq.depth_scale or 1000.0),
            tuple(float(v) for v in seq.depth_invalid) or (0.0,),
        )
        for sid in ("w1", "w2"):
            frames.store.create_session("rgbd", setup.to_document(), owner_key_id=None, session_id=sid)
        for f in seq.frame_list:
            assert f.depth is not None
            frames.put_frame("w1", f.seq, f.t_ns, {"image": f.image.load(), "depth": f.depth.load()})
        t_ns = [f.t_ns for f in seq.frame_list]
    assert states.count("ok") == len(states)  # the scene tracks: the comparison below means something
    return Setting(
        root, frames, SessionSetup.from_document(setup.to_document()), len(t_ns), t_ns, ref, seq_dir
    )


@dataclass
class Run:
    events: list[Event]
    snapshots: dict[int, Snapshot]
    trajectory: Trajectory
    keyframes: Trajectory
    landmarks: tuple[np.ndarray, np.ndarray, np.ndarray]
    estimate_T: np.ndarray | None
    estimate_seq: int | None
    frames_processed: int
    pid: int | None
    snap_early: int = SNAP_EARLY
    snap_mid: int = SNAP_MID


@pytest.fixture(scope="package")
def run(setting: Setting) -> Run:
    """One worker over all frames, snapshotted twice on the way."""
    events: list[Event] = []
    engine = LocalProcessEngine(setting.root)
    info = engine.open("w1", setting.setup, None, on_event=events.append)
    assert info.pipeline_mode == "rgbd" and info.pid == engine.pid and info.restored_upto_seq is None
    snapshots = {}
    try:
        for seq in range(setting.n):
            engine.ingest(seq)
            if seq in (SNAP_EARLY, SNAP_MID):
                engine.wait_processed(seq, timeout=120)
                snapshots[seq] = engine.snapshot()
        status = engine.wait_processed(setting.n - 1, timeout=120)
        est = engine.estimate()
        lm = engine.landmarks()
        return Run(
            events,
            snapshots,
            engine.trajectory(),
            engine.trajectory(keyframes=True),
            (lm.ids, lm.p_w, lm.colour),
            est.T_w_c,
            est.seq,
            status.frames_processed,
            engine.pid,
        )
    finally:
        engine.close()


def _thread_stat(pid: int, field: int) -> dict[int, int]:
    """Field ``field`` (1-based, proc(5)) of ``/proc/PID/task/TID/stat`` for every thread of ``pid``."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            out[int(task.name)] = int((task / "stat").read_text().rsplit(")", 1)[1].split()[field - 3])
    return out


@pytest.fixture
def thread_stat() -> Callable[[int, int], dict[int, int]]:
    """``thread_stat(pid, field)``: a field of every thread's stat (19 niceness, 41 policy, 6 session)."""
    return _thread_stat


def _wait_for(predicate: Callable[[], bool], timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.05)
    return predicate()


@pytest.fixture
def wait_for() -> Callable[..., bool]:
    """``wait_for(predicate, timeout=60)``: poll until the condition holds; whether it did."""
    return _wait_for
