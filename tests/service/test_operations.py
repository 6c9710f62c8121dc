"""service.operations: an uploaded archive becomes an ordinary session (every frame stored with the archive's
bytes, in order, its ground truth the session's, the session closed once the operation succeeded),
progress and stages, cancel between frames, deleting the session mid-run, resume after a crash from the
frames already stored, idempotency keys, and bad archives failing with an error that names the problem.

The runner drives a real ``SessionManager`` and ``FrameStore`` over an in-process fake engine (the
SessionEngine protocol without a pipeline; a gate holds it at one frame so that a test can act mid-batch).
The oracles are the archives themselves (``zipfile`` / ``tarfile``) and the store. The real pipeline
through the service is tested in ``tests/test_client.py``.
"""

from __future__ import annotations

import io
import shutil
import tarfile
import time
import zipfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from slam_service.io.sequence import open_sequence
from slam_service.io.sequence_source import ArchiveLimits
from slam_service.service import results
from slam_service.service.files import FrameStore, PutResult
from slam_service.service.operations import OperationRunner
from slam_service.service.session_errors import CapacityError, SessionDeletedError
from slam_service.service.sessions import SessionManager
from slam_service.service.store import ANY_OWNER, ConflictError, NotFoundError, OperationRecord
from slam_service.service.upload_errors import ABORTED, CANCELLED, INVALID_ARGUMENT, UploadError
from slam_service.sim.sequence import SimulationConfig, simulate_sequence
from tests.support.fake_engine import FakeEngine, Gate
from tests.support.upload_data import CAMERA_YAML, png, tum_folder, zip_folder


# ------------------------------------------------------------------------------------- a fake engine
@dataclass
class Service:
    frames: FrameStore
    manager: SessionManager
    runner: OperationRunner
    made: list[FakeEngine]
    gate: Gate


def service(root: Path, gate: Gate | None = None, **kw: Any) -> Service:
    frames = FrameStore.open(root)
    made: list[FakeEngine] = []
    g = gate or Gate()
    manager = SessionManager(frames, engine_factory=lambda: FakeEngine(frames, g, made), max_live=2)
    runner = OperationRunner(frames, manager, poll_s=0.02, **kw)
    return Service(frames, manager, runner, made, g)


@pytest.fixture
def svc(tmp_path: Path) -> Iterator[Service]:
    s = service(tmp_path / "data")
    yield s
    s.runner.shutdown()
    s.manager.shutdown()
    s.frames.close()


def submit(
    runner: OperationRunner, archive: Path, sensor: str = "rgbd", camera: str | None = None, **kw: Any
):  # type: ignore[no-untyped-def]
    staged = runner.stage()
    shutil.copyfile(archive, staged.spool_path)
    if camera is not None:
        staged.camera_path.write_text(camera)
    return runner.submit(
        staged,
        archive_name=archive.name,
        sensor=sensor,  # type: ignore[arg-type]
        format=kw.pop("format", "auto"),
        owner_key_id=kw.pop("owner", None),
        **kw,
    )


def wait_done(s: Service, op_id: str, timeout_s: float = 30.0) -> OperationRecord:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        op = s.frames.store.get_operation(op_id, owner=ANY_OWNER)
        if op.done:
            return op
        time.sleep(0.02)
    raise AssertionError(f"operation {op_id} not done within {timeout_s} s")


# ------------------------------------------------------------------------------------------- tests
def test_an_upload_becomes_a_session_with_the_archives_frames_in_order(tmp_path: Path, svc: Service) -> None:
    archive = zip_folder(tum_folder(tmp_path / "seq", 7), tmp_path / "seq.zip")
    op, created = submit(svc.runner, archive, owner="key1")
    assert created and op.state == "pending" and op.metadata["stage"] == "queued"
    assert (svc.runner.folders.path(op.id) / "archive" / "seq.zip").read_bytes() == archive.read_bytes()
    done = svc.runner.run_operation(op.id)
    assert done.state == "succeeded", done.error
    sid = done.response["session_id"]  # type: ignore[index]
    assert done.session_id == sid and done.metadata["session_id"] == sid
    md = done.metadata
    assert (md["stage"], md["frames_total"], md["frames_done"], md["format"]) == ("finished", 7, 7, "tum")
    assert md["fps"] is not None and md["fps"] >= 0
    # an ordinary session of the caller: named after the folder, every frame stored with the archive's bytes
    record = svc.frames.store.get_session(sid, owner="key1")
    assert record.setup["name"] == "seq" and record.sensor == "rgbd"
    with zipfile.ZipFile(archive) as z:
        for i in range(7):
            data = svc.frames.read_frame(sid, i)
            assert data.parts == {
                "image": z.read(f"seq/rgb/{i:04d}.png"),
                "depth": z.read(f"seq/depth/{i:04d}.png"),
            }
            assert data.record.t_ns == 1_000_000_000 + round(i / 30 * 1e6) * 1000
    assert svc.made[-1].processed == list(range(7))
    assert not svc.runner.folders.path(op.id).exists()  # the archive goes once done


def test_an_inertial_upload_stores_the_imu_samples(tmp_path: Path, svc: Service) -> None:
    cfg = SimulationConfig.model_validate(
        {"layout": "euroc", "sensor": "stereo", "duration_s": 0.15, "camera": {"width": 64, "height": 48}}
    )
    simulate_sequence(cfg, tmp_path / "sim")
    with tarfile.open(tmp_path / "sim.tar.gz", "w:gz") as t:
        t.add(tmp_path / "sim", "sim")
    op, _ = submit(svc.runner, tmp_path / "sim.tar.gz", sensor="stereo-inertial")
    done = svc.runner.run_operation(op.id)
    assert done.state == "succeeded", done.error
    sid = done.session_id
    assert sid is not None
    with open_sequence(tmp_path / "sim") as seq:
        samples = svc.frames.store.read_samples(sid, "imu")
        np.testing.assert_array_equal(samples.t_ns, seq.imu_t_ns)
        np.testing.assert_array_equal(samples.values, np.concatenate([seq.imu_gyro, seq.imu_accel], axis=1))
        assert svc.frames.store.frame_count(sid) == len(seq)
        right, noise = seq.frame_list[0].right, seq.imu_noise
        assert right is not None and noise is not None
        assert svc.frames.read_frame(sid, 0).parts["right"] == right.load()
        assert svc.frames.store.get_session(sid, owner=ANY_OWNER).setup["imu"]["rate_hz"] == noise.rate_hz
        # EuRoC's ground truth is the body's: stored as the left camera's, as slam-service run uses it
        gt, expected = (
            results.read_ground_truth(svc.frames.data_dir.exports_dir(sid)),
            seq.ground_truth_cam0(),
        )
        assert gt is not None and expected is not None
        np.testing.assert_array_equal(gt.t_ns, expected.t_ns)
        np.testing.assert_allclose(gt.poses, expected.poses, rtol=0, atol=1e-8)


def test_a_successful_upload_stores_its_ground_truth_and_closes_its_session(
    tmp_path: Path, svc: Service
) -> None:
    op, _ = submit(svc.runner, zip_folder(tum_folder(tmp_path / "seq", 4), tmp_path / "seq.zip"))
    done = svc.runner.run_operation(op.id)
    assert done.state == "succeeded", done.error
    sid = op.id
    gt = results.read_ground_truth(svc.frames.data_dir.exports_dir(sid))
    assert gt is not None  # groundtruth.txt of tum_folder: "t i*0.01 0 0 0 0 0 1"
    assert gt.t_ns.tolist() == [1_000_000_000 + round(i / 30 * 1e6) * 1000 for i in range(4)]
    np.testing.assert_array_equal(gt.poses[:, :3, 3], [[i * 0.01, 0.0, 0.0] for i in range(4)])
    assert svc.frames.store.get_session(sid, owner=ANY_OWNER).state == "closed"
    with pytest.raises(ConflictError, match=f"session {sid!r} is closed"):
        svc.frames.put_frame(sid, 4, 9_000_000_000, {"image": png(9), "depth": png(9, depth=True)})
    with pytest.raises(ConflictError, match=f"session {sid!r} is closed"):
        svc.frames.store.append_samples(sid, "imu", [9_000_000_000], [[0.0] * 6])


def test_deleting_the_session_mid_run_stops_it_and_cancels_the_operation(tmp_path: Path) -> None:
    """The manager is told of the deletion at frame 3 (the route's first step; the rows are still there):
    the runner stops at its next call, no engine is made for the session again."""
    archive = zip_folder(tum_folder(tmp_path / "seq", 10), tmp_path / "seq.zip")
    engines: list[int] = []

    def on_frame(result: PutResult) -> None:
        if result.record.seq == 3:
            engines.append(len(s.made))
            s.manager.session_deleted(result.record.session_id)

    s = service(tmp_path / "data", on_frame=on_frame)
    try:
        op, _ = submit(s.runner, archive)
        done = s.runner.run_operation(op.id)
        assert done.state == "cancelled" and done.error is not None and done.error["code"] == CANCELLED
        assert f"session {op.id!r} was deleted" in done.error["message"]
        assert op.id not in s.manager.live_sessions() and len(s.made) == engines[0]
        assert s.frames.store.frame_count(op.id) == 4  # nothing stored after the deletion
        with pytest.raises(SessionDeletedError):
            s.manager.open(op.id)
        s.frames.delete_session(op.id, owner=ANY_OWNER)
        s.manager.maintain()  # the row is gone: the manager forgets the deletion, opening fails by itself
        with pytest.raises(NotFoundError) as e:
            s.manager.open(op.id)
        assert type(e.value) is NotFoundError and len(s.made) == engines[0]
    finally:
        s.runner.shutdown()
        s.manager.shutdown()
        s.frames.close()


def test_cancel_is_checked_between_frames(tmp_path: Path) -> None:
    archive = zip_folder(tum_folder(tmp_path / "seq", 10), tmp_path / "seq.zip")
    s = service(tmp_path / "data", Gate(at=3))
    try:
        op, _ = submit(s.runner, archive)
        s.runner.start()
        assert s.gate.reached.wait(30)
        mid = s.frames.store.get_operation(op.id, owner=ANY_OWNER)
        assert (mid.state, mid.metadata["stage"], mid.metadata["frames_total"]) == ("running", "tracking", 10)
        assert s.runner.cancel(op.id, owner=None).cancel_requested
        s.gate.release.set()
        done = wait_done(s, op.id)
        assert done.state == "cancelled" and done.error is not None and done.error["code"] == CANCELLED
        assert "after 4 of 10 frames" in done.error["message"] and done.session_id in done.error["message"]
        assert s.frames.store.frame_count(op.id) == 4  # the frame in flight finished; none after it
        # cancelling what is done changes nothing
        assert s.runner.cancel(op.id, owner=None).state == "cancelled"
    finally:
        s.runner.shutdown()
        s.manager.shutdown()
        s.frames.close()


def test_an_operation_cancelled_before_it_starts_makes_no_session(tmp_path: Path, svc: Service) -> None:
    op, _ = submit(svc.runner, zip_folder(tum_folder(tmp_path / "seq", 2), tmp_path / "seq.zip"))
    svc.runner.cancel(op.id, owner=None)
    done = svc.runner.run_operation(op.id)
    assert done.state == "cancelled" and done.session_id is None
    assert svc.frames.store.list_sessions(owner=ANY_OWNER) == []


def test_a_crash_mid_batch_resumes_from_the_stored_frames(tmp_path: Path) -> None:
    """The first runner stops at frame 4 (as a crash would: nothing finishes); a new runner on the same
    data directory resumes the operation: frames 0-4 are not stored again, the new engine processes every
    frame exactly once, in order."""
    archive = zip_folder(tum_folder(tmp_path / "seq", 9), tmp_path / "seq.zip")
    root = tmp_path / "data"
    first = service(root, Gate(at=4))
    op, _ = submit(first.runner, archive)
    first.runner.start()
    assert first.gate.reached.wait(30)
    first.runner._stop.set()  # the "crash": the runner leaves the operation unfinished
    first.gate.release.set()
    first.runner.shutdown()
    mid = first.frames.store.get_operation(op.id, owner=ANY_OWNER)
    assert mid.state == "running" and first.frames.store.frame_count(op.id) == 5
    committed = {r.seq: r.committed_ns for r in first.frames.store.list_frames(op.id)}
    first.frames.close()  # the first manager is abandoned with its engine, as after a kill

    second = service(root)
    try:
        assert second.runner.start() == [op.id]
        done = wait_done(second, op.id)
        assert done.state == "succeeded", done.error
        assert second.frames.store.frame_count(op.id) == 9
        assert {r.seq: r.committed_ns for r in second.frames.store.list_frames(op.id, limit=5)} == committed
        assert second.made[-1].processed == list(range(9))
        assert done.metadata["frames_done"] == 9
    finally:
        second.runner.shutdown()
        second.manager.shutdown()
        second.frames.close()


def test_a_full_service_makes_the_upload_wait_for_a_slot(tmp_path: Path) -> None:
    """CapacityError (every live session busy) is retried, not a failure."""
    archive = zip_folder(tum_folder(tmp_path / "seq", 3), tmp_path / "seq.zip")
    s = service(tmp_path / "data", capacity_retry_s=0.01)
    refusals = iter([True, False, True, False])
    real_put, real_created = s.manager.put_frame, s.manager.session_created

    def busy(call: Any) -> Any:
        def wrapper(*a: Any, **kw: Any) -> Any:
            if next(refusals, False):
                raise CapacityError("2 live sessions (the cap), all processing frames")
            return call(*a, **kw)

        return wrapper

    s.manager.session_created = busy(real_created)  # type: ignore[method-assign]
    s.manager.put_frame = busy(real_put)  # type: ignore[method-assign]
    try:
        op, _ = submit(s.runner, archive)
        done = s.runner.run_operation(op.id)
        assert done.state == "succeeded", done.error
        assert s.made[-1].processed == [0, 1, 2]
    finally:
        s.manager.shutdown()
        s.frames.close()


def test_an_operation_whose_archive_was_never_placed_is_aborted(svc: Service) -> None:
    """A crash between the operation's commit and the rename of its files: nothing to resume."""
    op, _ = svc.frames.store.create_operation(
        "upload", {"stage": "queued", "sensor": "rgbd", "format": None, "frames_done": 0}, owner_key_id=None
    )
    done = svc.runner.run_operation(op.id)
    assert done.state == "failed" and done.error is not None and done.error["code"] == ABORTED
    assert "upload it again" in done.error["message"]


def test_the_same_idempotency_key_returns_the_same_operation(tmp_path: Path, svc: Service) -> None:
    archive = zip_folder(tum_folder(tmp_path / "seq", 2), tmp_path / "seq.zip")
    a, created_a = submit(svc.runner, archive, idempotency_key="k1", request_sha256="r1")
    b, created_b = submit(svc.runner, archive, idempotency_key="k1", request_sha256="r1")
    assert created_a and not created_b and a.id == b.id
    assert sorted(p.name for p in svc.runner.folders.root.iterdir()) == [a.id]  # the repeat was discarded
    with pytest.raises(ConflictError, match="different request"):
        submit(svc.runner, archive, idempotency_key="k1", request_sha256="r2")
    c, created_c = submit(svc.runner, archive, idempotency_key="k1", request_sha256="r1", owner="other")
    assert created_c and c.id != a.id  # keys are per owner
    assert sorted(p.name for p in svc.runner.folders.root.iterdir()) == sorted([a.id, c.id])


def _zip(members: dict[str, bytes], dest: Path, **kw: Any) -> Path:
    with zipfile.ZipFile(dest, "w", **kw) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return dest


def _tar_with_symlink(dest: Path) -> Path:
    with tarfile.open(dest, "w") as t:
        data = b"0.0 rgb/0.png\n"
        info = tarfile.TarInfo("seq/rgb.txt")
        info.size = len(data)
        t.addfile(info, io.BytesIO(data))
        link = tarfile.TarInfo("seq/camera.yaml")
        link.type = tarfile.SYMTYPE
        link.linkname = "/etc/passwd"
        t.addfile(link)
    return dest


def bad_archives(tmp: Path) -> list[tuple[Path, str, str, dict[str, Any]]]:
    """(archive, sensor, what the error must say, runner options)."""
    good = tum_folder(tmp / "good", 2)
    return [
        (_zip({"../evil.txt": b"x", "rgb.txt": b""}, tmp / "traversal.zip"), "rgbd", "path traversal", {}),
        (_zip({"/etc/evil": b"x"}, tmp / "absolute.zip"), "rgbd", "absolute path", {}),
        (_tar_with_symlink(tmp / "link.tar"), "rgbd", "symbolic link", {}),
        (
            _zip({"seq/rgb.txt": b"\0" * (4 << 20)}, tmp / "bomb.zip", compression=zipfile.ZIP_DEFLATED),
            "rgbd",
            "max_compression_ratio",
            {},
        ),
        (_zip({"notes/readme.md": b"hello"}, tmp / "unknown.zip"), "rgbd", "unknown sequence layout", {}),
        (
            zip_folder(tum_folder(tmp / "nocal", 2, camera=False), tmp / "nocal.zip"),
            "rgbd",
            "no calibration",
            {},
        ),
        (zip_folder(good, tmp / "stereo.zip"), "stereo", "needs two cameras", {}),
        (zip_folder(good, tmp / "inertial.zip"), "mono-inertial", "needs IMU samples", {}),
        (
            zip_folder(good, tmp / "limits.zip"),
            "rgbd",
            "max_members",
            {"limits": ArchiveLimits(max_members=3)},
        ),
        (tmp / "garbage.zip", "rgbd", "not a readable zip", {}),
    ]


def test_bad_archives_fail_with_an_error_naming_the_problem(tmp_path: Path) -> None:
    (tmp_path / "garbage.zip").write_bytes(b"PK\x03\x04" + b"\0" * 100)
    root = tmp_path / "data"
    for archive, sensor, expected, options in bad_archives(tmp_path):
        s = service(root, **options)
        try:
            op, _ = submit(s.runner, archive, sensor=sensor)
            done = s.runner.run_operation(op.id)
            assert done.state == "failed" and done.error is not None, archive.name
            assert done.error["code"] == INVALID_ARGUMENT, (archive.name, done.error)
            assert expected in done.error["message"], (archive.name, done.error)
            assert (
                str(root) not in done.error["message"]
            )  # members are named by the archive, not the data dir
            assert s.frames.store.list_sessions(owner=ANY_OWNER) == []
        finally:
            s.manager.shutdown()
            s.frames.close()


def test_a_frame_the_check_refuses_fails_the_operation_naming_it(tmp_path: Path) -> None:
    archive = zip_folder(tum_folder(tmp_path / "seq", 4), tmp_path / "seq.zip")
    seen: list[dict[str, bytes]] = []

    def check(setup: dict[str, Any], parts: Mapping[str, bytes]) -> None:
        seen.append(dict(parts))
        if len(seen) == 3:
            raise UploadError(INVALID_ARGUMENT, "image: too big")

    s = service(tmp_path / "data", check_frame=check)
    try:
        op, _ = submit(s.runner, archive)
        done = s.runner.run_operation(op.id)
        assert done.state == "failed" and done.error is not None
        assert done.error["message"] == "frame 2 (seq.zip/seq/rgb/0002.png): image: too big"
        assert s.frames.store.frame_count(op.id) == 2
    finally:
        s.manager.shutdown()
        s.frames.close()


def test_a_camera_part_replaces_the_archives_calibration(tmp_path: Path, svc: Service) -> None:
    archive = zip_folder(tum_folder(tmp_path / "seq", 2, camera=False), tmp_path / "seq.zip")
    op, _ = submit(svc.runner, archive, camera=CAMERA_YAML.replace("fu: 50.0", "fu: 77.0"))
    done = svc.runner.run_operation(op.id)
    assert done.state == "succeeded", done.error
    setup = svc.frames.store.get_session(op.id, owner=ANY_OWNER).setup
    assert setup["cameras"][0]["intrinsics"]["fu"] == 77.0
    # a bad one fails naming camera.yaml and its line, not the data directory
    op, _ = submit(svc.runner, archive, camera=CAMERA_YAML.replace("fu: 50.0", "fu: -1"))
    done = svc.runner.run_operation(op.id)
    assert done.error is not None and done.error["message"].startswith("camera.yaml:4:")


def test_start_up_removes_leftovers_and_keeps_unfinished_uploads(tmp_path: Path, svc: Service) -> None:
    archive = zip_folder(tum_folder(tmp_path / "seq", 2), tmp_path / "seq.zip")
    pending, _ = submit(svc.runner, archive)
    finished, _ = submit(svc.runner, archive)
    svc.runner.run_operation(finished.id)
    (svc.runner.folders.root / finished.id).mkdir()  # as if the crash came before its removal
    staging = svc.runner.stage()  # an upload interrupted while it was received
    staging.spool_path.write_bytes(b"partial")
    svc.runner._cleanup()
    assert sorted(p.name for p in svc.runner.folders.root.iterdir()) == [pending.id]
