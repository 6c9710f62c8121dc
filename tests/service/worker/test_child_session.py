"""service.worker.child_session: the session inside a spawned worker runs the pipeline on durable frames;
the oracle is the same pipeline run in this process (conftest.py): results identical, bit for bit."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import sensor_setup
from slam_service.pipeline.slam import SlamPipeline
from slam_service.service.engine import (
    Event,
    FrameErrorEvent,
    KeyframeEvent,
    PoseEvent,
    ReplaySnapshot,
    TrackingEvent,
)
from slam_service.service.worker import LOG_NAME, LocalProcessEngine

if TYPE_CHECKING:  # the fixtures' types
    from conftest import Run, Setting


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
    snap = ReplaySnapshot.decode(run.snapshots[run.snap_mid].data, "w1")
    assert run.snapshots[run.snap_mid].upto_seq == snap.upto_seq == run.snap_mid
    assert snap.frames_processed == run.snap_mid + 1
    assert snap.estimate.seq == run.snap_mid and snap.estimate.state == "ok"
    assert snap.last_event_id == max(
        e.id for e in run.events if e.id and getattr(e, "seq", -1) <= run.snap_mid
    )
    assert snap.versions["gtsam"].startswith("4.3")
    assert len(run.snapshots[run.snap_mid].data) < 4096


def test_restore_replays_to_the_same_state_and_events(setting: Setting, run: Run) -> None:
    events: list[Event] = []
    engine = LocalProcessEngine(setting.root)
    try:
        info = engine.open(
            "w1", setting.setup, None, snapshot=run.snapshots[run.snap_mid].data, on_event=events.append
        )
        assert info.restored_upto_seq == run.snap_mid
        for seq in range(run.snap_mid + 1, setting.n):  # the frames logged after the snapshot
            engine.ingest(seq)
        status = engine.wait_processed(setting.n - 1, timeout=120)
        assert status.restore_check == "identical" and not status.restoring
        assert status.restored_upto_seq == run.snap_mid
        np.testing.assert_array_equal(engine.trajectory().poses, setting.ref.trajectory.poses)
    finally:
        engine.close()
    # the replay re-emits the same events with the same ids (the session manager drops the known ones)
    assert [json.dumps(e.to_json()) for e in events] == [json.dumps(e.to_json()) for e in run.events]


def test_a_snapshot_the_replay_does_not_reproduce_is_reported(setting: Setting, run: Run) -> None:
    doc = json.loads(run.snapshots[run.snap_early].data)
    doc["digest"] = "0" * 64  # as if the frames had given other results when it was taken
    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w1", setting.setup, None, snapshot=json.dumps(doc).encode())
        status = engine.wait_processed(run.snap_early, timeout=120)
        assert status.restore_check == "diverged"
        assert status.frames_processed == run.snap_early + 1
    finally:
        engine.close()
    log = (setting.root / "sessions" / "w1" / "logs" / LOG_NAME).read_text()
    assert f"replay diverged from the snapshot at seq {run.snap_early}" in log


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


def test_keyframe_covariances_are_served_and_the_query_changes_nothing(setting: Setting) -> None:
    """A query halfway and one at the end; the oracle: the same pipeline in this process."""
    engine = LocalProcessEngine(setting.root)
    mid = setting.n // 2
    try:
        engine.open("w1", setting.setup, None)
        for seq in range(setting.n):
            engine.ingest(seq)
            if seq == mid:
                engine.wait_processed(mid, timeout=120)
                early = engine.keyframe_covariances()
        engine.wait_processed(setting.n - 1, timeout=120)
        traj = engine.trajectory()
        kf_t = engine.trajectory(keyframes=True).t_ns
        covs = engine.keyframe_covariances()
    finally:
        engine.close()
    # the covariances are computed from the smoother without changing it: the results stay bit for bit
    np.testing.assert_array_equal(traj.poses, setting.ref.trajectory.poses)
    assert early.t_ns.size >= 1 and covs.t_ns.size >= 2
    assert np.all(np.diff(covs.t_ns) > 0) and set(covs.t_ns.tolist()) <= set(kf_t.tolist())
    assert covs.covariance.shape == (covs.t_ns.size, 6, 6)
    assert np.linalg.eigvalsh(covs.covariance).min() > 0
    with open_sequence(setting.seq_dir) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "rgbd"))
        for f in seq.frame_list:
            pipeline.process(f)
    want = pipeline.keyframe_covariances()
    got = dict(zip(covs.t_ns.tolist(), covs.covariance, strict=True))
    before = dict(zip(early.t_ns.tolist(), early.covariance, strict=True))
    for t, C in got.items():
        # the window's keyframes as this process computes them; one that left keeps the halfway value
        np.testing.assert_array_equal(C, want[t] if t in want else before[t])
    assert set(want) <= set(got)


def test_finish_adjusts_once_after_every_queued_frame_as_the_offline_run(setting: Setting) -> None:
    """Every frame ingested, then the finish at once (it queues behind them); asked again, the same
    result without a second adjustment. The oracle: the same pipeline and final_bundle_adjustment here."""
    engine = LocalProcessEngine(setting.root)
    try:
        engine.open("w1", setting.setup, None)
        for seq in range(setting.n):
            engine.ingest(seq)
        result = engine.finish(timeout=300)
        again = engine.finish(timeout=300)
        status = engine.status()
        after = engine.trajectory()
    finally:
        engine.close()
    with open_sequence(setting.seq_dir) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "rgbd"))
        for f in seq.frame_list:
            pipeline.process(f)
        ba = pipeline.final_bundle_adjustment()
    assert result.frames_processed == status.frames_processed == setting.n and status.pending == 0
    assert result.keyframes == pipeline.stats.keyframes >= 2 and result.note is None
    assert result.bundle_adjustment is not None
    assert result.bundle_adjustment["cost_after"] == ba.cost_after
    assert result.bundle_adjustment["iterations"] == ba.iterations
    np.testing.assert_array_equal(result.online.trajectory.poses, setting.ref.trajectory.poses)
    np.testing.assert_array_equal(result.final.trajectory.poses, pipeline.trajectory().poses)
    np.testing.assert_array_equal(result.final.keyframes.poses, pipeline.keyframe_trajectory().poses)
    np.testing.assert_array_equal(result.final.points.p_w, pipeline.landmarks()[1])
    assert not np.array_equal(result.final.trajectory.poses, result.online.trajectory.poses)
    # asked again: the same adjusted map, not adjusted twice (the engine's trajectory is the final one)
    np.testing.assert_array_equal(again.final.trajectory.poses, result.final.trajectory.poses)
    np.testing.assert_array_equal(after.poses, result.final.trajectory.poses)
    assert again.bundle_adjustment == result.bundle_adjustment


def test_bad_frames_are_reported_and_the_session_goes_on(setting: Setting) -> None:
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
    finally:
        engine.close()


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
def test_a_long_queue_is_observed_in_an_observer_process_with_the_same_results(
    setting: Setting, wait_for: Callable[..., bool]
) -> None:
    """Every frame queued at once (a batch): the worker starts an observer process (pipeline/observe.py)
    and the results are still the in-process pipeline's, bit for bit."""
    engine = LocalProcessEngine(setting.root)
    engine.open("w1", setting.setup, None, on_event=lambda e: None)
    try:
        assert engine.pid is not None
        for seq in range(setting.n):
            engine.ingest(seq)
        assert wait_for(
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
