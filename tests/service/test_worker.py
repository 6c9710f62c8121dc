"""service.worker: a spawned worker runs the pipeline on durable frames; the oracle is the same pipeline
run in this process (the pipeline is deterministic: the results must be identical, bit for bit)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import threading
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
from slam_service.service.engine import (
    EngineError,
    Event,
    FrameErrorEvent,
    KeyframeEvent,
    PoseEvent,
    ReplaySnapshot,
    SessionSetup,
    Snapshot,
    TrackingEvent,
    WorkerDied,
)
from slam_service.service.files import FrameStore
from slam_service.service.store import StoreError
from slam_service.service.worker import (
    AUTOGROUP_ATTEMPTS,
    AUTOGROUP_RETRY_S,
    LOG_NAME,
    LocalProcessEngine,
    SparePool,
    set_autogroup_niceness,
)
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

SNAP_EARLY = 2  # snapshots after these seqs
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


@pytest.fixture(scope="module")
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


@pytest.fixture(scope="module")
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


def test_worker_reproduces_the_in_process_pipeline(setting: Setting, run: Run) -> None:
    ref = setting.ref
    np.testing.assert_array_equal(run.trajectory.t_ns, ref.trajectory.t_ns)
    np.testing.assert_array_equal(run.trajectory.poses, ref.trajectory.poses)
    np.testing.assert_array_equal(run.keyframes.poses, ref.keyframes.poses)
    for got, want in zip(run.landmarks, ref.landmarks, strict=True):
        np.testing.assert_array_equal(got, want)
    assert run.frames_processed == setting.n
    assert run.estimate_seq == setting.n - 1
    assert run.estimate_T is not None
    np.testing.assert_array_equal(run.estimate_T, ref.trajectory.poses[-1])
    assert run.pid is not None and run.pid != os.getpid()


def test_events_have_increasing_ids_and_rebuild_the_results(setting: Setting, run: Run) -> None:
    ids = [e.id for e in run.events]
    assert ids == list(range(1, len(ids) + 1))
    poses = [e for e in run.events if isinstance(e, PoseEvent)]
    assert [e.seq for e in poses] == list(range(setting.n))
    assert [e.t_ns for e in poses] == setting.t_ns
    assert [e.state for e in poses] == setting.ref.states
    # the last frame's pose is final (nothing corrects it after its event)
    np.testing.assert_array_equal(poses[-1].T_w_c, setting.ref.trajectory.poses[-1])
    # applying the keyframe events in order gives the final keyframe poses
    kf_events = [e for e in run.events if isinstance(e, KeyframeEvent)]
    assert len(kf_events) == len(setting.ref.keyframes)
    latest: dict[int, np.ndarray] = {}
    for e in kf_events:
        assert e.kf_id in e.updated_kf_ids.tolist()
        latest.update(zip(e.updated_kf_ids.tolist(), e.updated_T_w_c, strict=True))
    np.testing.assert_array_equal(np.stack([latest[k] for k in sorted(latest)]), setting.ref.keyframes.poses)
    tracking = [e for e in run.events if isinstance(e, TrackingEvent)]
    assert [(e.seq, e.previous, e.state) for e in tracking] == [(0, "initializing", "ok")]
    assert not any(isinstance(e, FrameErrorEvent) for e in run.events)


def test_snapshots_are_small_replay_records(run: Run) -> None:
    snap = ReplaySnapshot.decode(run.snapshots[SNAP_MID].data, "w1")
    assert run.snapshots[SNAP_MID].upto_seq == snap.upto_seq == SNAP_MID
    assert snap.frames_processed == SNAP_MID + 1
    assert snap.estimate.seq == SNAP_MID and snap.estimate.state == "ok"
    assert snap.last_event_id == max(e.id for e in run.events if e.id and getattr(e, "seq", -1) <= SNAP_MID)
    assert snap.versions["gtsam"].startswith("4.3")
    assert len(run.snapshots[SNAP_MID].data) < 4096


def test_restore_replays_to_the_same_state_and_events(setting: Setting, run: Run) -> None:
    events: list[Event] = []
    engine = LocalProcessEngine(setting.root)
    try:
        info = engine.open(
            "w1", setting.setup, None, snapshot=run.snapshots[SNAP_MID].data, on_event=events.append
        )
        assert info.restored_upto_seq == SNAP_MID
        for seq in range(SNAP_MID + 1, setting.n):  # the frames logged after the snapshot
            engine.ingest(seq)
        status = engine.wait_processed(setting.n - 1, timeout=120)
        assert status.restore_check == "identical" and not status.restoring
        assert status.restored_upto_seq == SNAP_MID
        np.testing.assert_array_equal(engine.trajectory().poses, setting.ref.trajectory.poses)
    finally:
        engine.close()
    # the replay re-emits the same events with the same ids (the session manager drops the known ones)
    assert [json.dumps(e.to_json()) for e in events] == [json.dumps(e.to_json()) for e in run.events]


def test_a_snapshot_the_replay_does_not_reproduce_is_reported(setting: Setting, run: Run) -> None:
    doc = json.loads(run.snapshots[SNAP_EARLY].data)
    doc["digest"] = "0" * 64  # as if the frames had given other results when it was taken
    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w1", setting.setup, None, snapshot=json.dumps(doc).encode())
        status = engine.wait_processed(SNAP_EARLY, timeout=120)
        assert status.restore_check == "diverged"
        assert status.frames_processed == SNAP_EARLY + 1
    finally:
        engine.close()
    log = (setting.root / "sessions" / "w1" / "logs" / LOG_NAME).read_text()
    assert "replay diverged from the snapshot at seq 2" in log


def _wait_dead(engine: LocalProcessEngine) -> None:
    deadline = time.monotonic() + 30
    while engine.alive and time.monotonic() < deadline:
        time.sleep(0.05)


def _thread_stat(pid: int, field: int) -> dict[int, int]:
    """Field ``field`` (1-based, proc(5)) of ``/proc/PID/task/TID/stat`` for every thread of ``pid``."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            out[int(task.name)] = int((task / "stat").read_text().rsplit(")", 1)[1].split()[field - 3])
    return out


def _thread_niceness(pid: int) -> dict[int, int]:
    """Niceness of every thread of ``pid``: field 19 of its stat."""
    return _thread_stat(pid, 19)


def _autogroup(pid: int) -> tuple[str, int] | None:
    """``/proc/PID/autogroup``: (group name, its niceness), None without autogroup scheduling."""
    try:
        fields = Path(f"/proc/{pid}/autogroup").read_text().split()
    except OSError:
        return None
    if len(fields) != 3:  # an empty file: autogroup scheduling is off (CI's sandbox reads it so)
        return None
    name, _, nice = fields
    return name, int(nice)


class _RateLimitedAutogroup:
    """An autogroup file that answers EAGAIN ``refusals`` times (the kernel's 100 ms rate limit), then takes
    the write; or refuses every write with ``error``."""

    def __init__(self, refusals: int, error: int = errno.EAGAIN) -> None:
        self.refusals, self.error, self.written, self.tries = refusals, error, "", 0

    def is_file(self) -> bool:
        return True

    def write_text(self, text: str) -> int:
        self.tries += 1
        if self.tries <= self.refusals:
            raise OSError(self.error, os.strerror(self.error))
        self.written = text
        return len(text)


def test_the_autogroup_niceness_is_retried_past_the_kernels_rate_limit(tmp_path: Path) -> None:
    slept: list[float] = []
    f = _RateLimitedAutogroup(refusals=3)
    assert set_autogroup_niceness(f, 17, sleep=slept.append)  # type: ignore[arg-type]
    assert f.written == "17" and f.tries == 4 and slept == [AUTOGROUP_RETRY_S] * 3
    assert AUTOGROUP_RETRY_S > 0.1  # the kernel's window: HZ / 10 jiffies
    slept.clear()
    never = _RateLimitedAutogroup(refusals=10**6)
    assert not set_autogroup_niceness(never, 17, sleep=slept.append)  # type: ignore[arg-type]
    assert never.tries == AUTOGROUP_ATTEMPTS and len(slept) == AUTOGROUP_ATTEMPTS - 1
    denied = _RateLimitedAutogroup(refusals=10**6, error=errno.EACCES)  # not the rate limit: no retry
    assert not set_autogroup_niceness(denied, 17, sleep=slept.append)  # type: ignore[arg-type]
    assert denied.tries == 1
    assert not set_autogroup_niceness(tmp_path / "absent", 17)  # autogroup scheduling compiled out


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
@pytest.mark.parametrize("background", [True, False])
def test_a_worker_and_all_its_threads_run_at_the_configured_priority(
    setting: Setting, background: bool
) -> None:
    own = os.nice(0)
    engine = LocalProcessEngine(setting.root, nice=7, background=background)
    try:
        engine.open("w1", setting.setup, None)
        for seq in range(3):  # the pipeline's own threads (OpenCV, the look-ahead observer) start now
            engine.ingest(seq)
        engine.wait_processed(2, timeout=120)
        pid = engine.pid
        assert pid is not None
        nice = _thread_niceness(pid)
        assert len(nice) >= 3  # the pipe thread, the processing thread and the observer at least
        assert set(nice.values()) == {min(own + 7, 19)}, nice  # tid -> niceness
        policy = _thread_stat(pid, 41)  # 0 SCHED_OTHER, 5 SCHED_IDLE
        assert set(policy.values()) == {os.SCHED_IDLE if background else os.SCHED_OTHER}, policy
        session = _thread_stat(pid, 6)[pid]
        group, mine = _autogroup(pid), _autogroup(os.getpid())
        if background:  # a session, hence a scheduling group, of its own, as nice as the worker
            assert session == pid
            assert group is None or (group[0] != (mine or ("", 0))[0] and group[1] == min(own + 7, 19))
        else:
            assert session == os.getsid(0) and group == mine
        me = threading.get_native_id()
        assert _thread_niceness(os.getpid())[me] == own  # the caller is untouched
        assert _thread_stat(os.getpid(), 41)[me] == os.SCHED_OTHER
    finally:
        engine.close()
    for bad in (-1, 20):
        with pytest.raises(StoreError, match="niceness"):
            LocalProcessEngine(setting.root, nice=bad)


def test_a_tracked_frame_serves_a_positive_definite_pose_covariance(setting: Setting) -> None:
    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w1", setting.setup, None)
        for seq in range(6):
            engine.ingest(seq)
        engine.wait_processed(5, timeout=120)
        est = engine.estimate()
    finally:
        engine.close()
    assert est.state in ("ok", "weak") and est.covariance is not None
    C = np.asarray(est.covariance)
    assert C.shape == (6, 6) and np.array_equal(C, C.T)
    assert np.linalg.eigvalsh(C).min() > 0
    assert est.to_json()["covariance"] == C.tolist()
    # the same frame in this process: what the pipeline itself gives for the served pose
    with open_sequence(setting.seq_dir) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "rgbd"))
        res = [pipeline.process(f) for f in seq.frame_list[:6]][-1]
    expected = pipeline.covariance_c0(res)
    assert expected is not None
    np.testing.assert_array_equal(C, expected)


def test_bad_frames_are_reported_and_sigkill_is_detected(setting: Setting) -> None:
    frames = setting.frames
    good = frames.read_frame("w1", 0).parts
    frames.put_frame("w2", 0, setting.t_ns[0], good)
    frames.put_frame("w2", 1, setting.t_ns[1], {"image": b"not an image", "depth": good["depth"]})
    frames.put_frame("w2", 2, setting.t_ns[2], frames.read_frame("w1", 1).parts)
    events: list[Event] = []
    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w2", setting.setup, None, on_event=events.append)
        for seq in (0, 1, 2, 7, 2):  # 7 was never stored; the second 2 is late
            engine.ingest(seq)
        status = engine.wait_processed(7, timeout=120)
        assert (status.frames_processed, status.frames_failed, status.frames_late) == (4, 2, 1)
        errors = {e.seq: e.message for e in events if isinstance(e, FrameErrorEvent)}
        assert set(errors) == {1, 7}
        assert "not a decodable image" in errors[1]
        assert "frame seq 7 of session 'w2' not found" in errors[7]
        est = engine.estimate()
        assert est.seq == 2 and est.state in ("ok", "weak")  # 7 failed: frame 2 is the latest estimate
        pid = engine.pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _wait_dead(engine)
        assert not engine.alive
        with pytest.raises(WorkerDied, match="died \\(exit code -9\\)"):
            engine.estimate()
        with pytest.raises(WorkerDied):
            engine.ingest(3)
    finally:
        engine.close()


@pytest.mark.parametrize(
    ("config", "snapshot_of", "message"),
    [
        ({"tracking": {"ratio": 5.0}}, None, "session 'w2': config.tracking.ratio"),
        (None, "w1", "snapshot is of session 'w1', not 'w2'"),
    ],
)
def test_open_errors_come_back_from_the_worker(
    setting: Setting, run: Run, config: dict | None, snapshot_of: str | None, message: str
) -> None:
    snapshot = None if snapshot_of is None else run.snapshots[SNAP_EARLY].data
    engine = LocalProcessEngine(setting.root)
    with pytest.raises(EngineError) as e:
        engine.open("w2", setting.setup, config, snapshot=snapshot)
    assert message in str(e.value)
    assert not engine.alive
    engine.close()


def _wait_for(predicate: Callable[[], bool], timeout: float = 60.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.05)
    return predicate()


def _niceness_of(pid: int) -> int:
    return _thread_niceness(pid)[pid]


def test_a_warm_spare_opens_the_session_and_reproduces_the_pipeline(setting: Setting) -> None:
    pool = SparePool(setting.root, size=1)
    pool.start()
    try:
        assert _wait_for(lambda: pool.spawned == 1 and len(pool._ready) == 1)
        spare_pid = pool._ready[0].proc.pid
        engine = LocalProcessEngine(setting.root, spares=pool)
        try:
            info = engine.open("w1", setting.setup, None)
            assert engine.warm is True and info.pid == spare_pid == engine.pid
            assert _wait_for(lambda: pool.spawned == 2)  # taken: a replacement is on its way
            for seq in range(setting.n):
                engine.ingest(seq)
            engine.wait_processed(setting.n - 1, timeout=120)
            trajectory = engine.trajectory()
        finally:
            engine.close()
        np.testing.assert_array_equal(trajectory.poses, setting.ref.trajectory.poses)
        # from the open on, the spare's output is the session's log, not the spares' log
        session_log = (setting.root / "sessions" / "w1" / "logs" / LOG_NAME).read_text()
        assert f"worker[{spare_pid}]" in session_log and "session w1 open" in session_log
        assert "session w1 open" not in (setting.root / "logs" / "spare-worker.log").read_text()
        # the replacement waits at the caller's priority, in its own session, and takes the engine's at open
        assert _wait_for(lambda: len(pool._ready) == 1)
        spare = pool._ready[0].proc.pid
        assert spare is not None and _niceness_of(spare) == os.nice(0)
        other = LocalProcessEngine(setting.root, nice=3, background=True, spares=pool)
        try:
            other.open("w2", setting.setup, None)
            assert other.warm is True and other.pid == spare
            assert set(_thread_niceness(spare).values()) == {min(os.nice(0) + 3, 19)}
            assert set(_thread_stat(spare, 41).values()) == {os.SCHED_IDLE}
            assert _thread_stat(spare, 6)[spare] == spare  # its own session
        finally:
            other.close()
    finally:
        pool.close()
    assert pool.take() is None  # closed: nothing is handed out any more


def test_the_keyframe_map_gives_colmap_tracks_that_reproject(setting: Setting, tmp_path: Path) -> None:
    import io
    import zipfile

    import pycolmap

    from api.routes_results import colmap_zip

    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w1", setting.setup, None)
        for seq in range(setting.n):
            engine.ingest(seq)
        engine.wait_processed(setting.n - 1, timeout=120)
        kmap = engine.keyframe_map()
        keyframes = engine.trajectory(keyframes=True)
        points = engine.landmarks()
    finally:
        engine.close()
    # the same keyframes and landmarks as the other queries (rgbd: the pipeline's camera is cam0)
    np.testing.assert_array_equal(kmap.kf_t_ns, keyframes.t_ns)
    np.testing.assert_array_equal(kmap.T_w_c, keyframes.poses)
    np.testing.assert_array_equal(kmap.points.ids, points.ids)
    np.testing.assert_array_equal(kmap.points.p_w, setting.ref.landmarks[1])
    record = setting.frames.store.get_session("w1", owner=None)
    with zipfile.ZipFile(io.BytesIO(colmap_zip(record, kmap))) as z:
        z.extractall(tmp_path / "model")
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    assert rec.num_images() == kmap.kf_ids.size >= 2 and rec.num_points3D() == points.ids.size
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    assert lengths.sum() == kmap.obs_point.size
    assert np.mean(lengths >= 2) > 0.5  # most landmarks are seen from several keyframes
    errors = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.images[el.image_id]
            xy = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * p.xyz)
            errors.append(float(np.linalg.norm(xy - im.points2D[el.point2D_idx].xy)))
    errors_px = np.array(errors)
    # the simulator's images are exact: tracked features sit within about a pixel of the estimates
    assert np.median(errors_px) < 1.0 and np.percentile(errors_px, 95) < 3.0, np.percentile(
        errors_px, [50, 95, 100]
    )
    assert errors_px.size == kmap.obs_point.size and errors_px.mean() < 1.0


def _children_cmdlines(pid: int) -> list[str]:
    """Command lines of the child processes of ``pid``, found by their parent pid (field 4 of
    /proc/N/stat; /proc/PID/task/TID/children needs CONFIG_PROC_CHILDREN, which a sandbox may lack)."""
    out = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        with contextlib.suppress(OSError, IndexError, ValueError):
            if int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append((proc / "cmdline").read_bytes().replace(b"\0", b" ").decode())
    return out


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads /proc")
def test_a_long_queue_is_observed_in_an_observer_process_with_the_same_results(setting: Setting) -> None:
    """Every frame queued at once (a batch): the worker starts an observer process (pipeline/observe.py)
    and the results are still the in-process pipeline's, bit for bit."""
    engine = LocalProcessEngine(setting.root)
    engine.open("w1", setting.setup, None, on_event=lambda e: None)
    try:
        assert engine.pid is not None
        for seq in range(setting.n):
            engine.ingest(seq)
        assert _wait_for(
            lambda: any(
                "slam_service.pipeline.observer_main" in c for c in _children_cmdlines(engine.pid or 0)
            ),
            timeout=60,
        )
        engine.wait_processed(setting.n - 1, timeout=180)
        traj = engine.trajectory()
    finally:
        engine.close()
    np.testing.assert_array_equal(traj.t_ns, setting.ref.trajectory.t_ns)
    np.testing.assert_array_equal(traj.poses, setting.ref.trajectory.poses)
