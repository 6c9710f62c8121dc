"""slam_service.client and slam_service.upload.

- The transport against httpx.MockTransport: problems become ClientError with the body, 429 / 503 with
  Retry-After are retried only when safe, Server-Sent Events are parsed (WHATWG rules) and resumed with
  Last-Event-ID after a dropped connection.
- End to end with a real uvicorn on loopback (the service with the session manager, the uploads and the
  results routes): sessions, frames, samples, health; ``upload_sequence`` of the first 30 frames of
  ``tum_7scenes_a`` whose trajectory, keyframes, map and ATE are those of ``slam-service run``
  (``pipeline.run.run_sequence``) on the same frames, bit for bit; a simulated stereo sequence (tar.gz)
  followed with a progress callback, its events, and the same equality; cancel mid-way; the same
  Idempotency-Key again; a malicious archive.
- Crash: the server (``serve`` in a subprocess) is killed with SIGKILL mid-batch and restarted on the same
  data directory: the operation resumes and finishes, every frame stored before the kill is kept as it
  was, and the trajectory is within 1 cm ATE of the uninterrupted run.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from api.routers import SERVICE_ROUTERS
from api.routes_uploads import RunnerOptions, configure_uploads
from api.schemas import FrameErrorEvent, KeyframeEvent, Operation, PoseEvent, SessionEvent, TrackingEvent
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.client import ClientError, RawEvent, SlamClient, format_timestamp
from slam_service.eval import evaluate
from slam_service.io.ply import read_ply
from slam_service.io.trajectory_io import parse_tum, read_trajectory
from slam_service.pipeline.run import run_sequence
from slam_service.service.files import FrameStore
from slam_service.service.server import ThreadedServer
from slam_service.service.session_errors import CapacityError
from slam_service.service.sessions import SessionManager
from slam_service.service.store import ANY_OWNER
from slam_service.sim.sequence import SimulationConfig, simulate_sequence
from slam_service.upload import UploadError, upload_sequence, zip_folder

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 30


# ------------------------------------------------------------------------------- transport (mocked)
def mock_client(handler: Any) -> SlamClient:
    return SlamClient(http=httpx.Client(base_url="http://test", transport=httpx.MockTransport(handler)))


def test_a_problem_answer_raises_client_error_with_the_body() -> None:
    body = {
        "type": "tag:x",
        "title": "Invalid request",
        "status": 422,
        "detail": "1 invalid field: body.sensor: bad",
        "instance": "/v1/sessions",
        "errors": [{"loc": ["body", "sensor"], "msg": "bad"}],
    }
    c = mock_client(
        lambda req: httpx.Response(422, json=body, headers={"content-type": "application/problem+json"})
    )
    with pytest.raises(ClientError) as e:
        c.create_session({"sensor": "lidar"})
    assert e.value.status == 422 and e.value.detail == body["detail"]
    assert e.value.errors == [{"loc": ["body", "sensor"], "msg": "bad"}]
    assert "POST /v1/sessions: 422" in str(e.value)
    # an answer that does not fit the schema is an error too, not silently accepted
    c = mock_client(lambda req: httpx.Response(200, json={"status": "ok"}))
    with pytest.raises(ClientError, match="not a Health"):
        c.healthz()


def test_retry_after_is_honoured_only_for_safe_requests() -> None:
    calls: list[str] = []

    def handler(req: httpx.Request) -> httpx.Response:
        calls.append(req.method)
        if len(calls) % 2 == 1:
            return httpx.Response(
                429, json={"title": "x", "status": 429, "detail": "slow"}, headers={"Retry-After": "0"}
            )
        return httpx.Response(200, json={"status": "ok", "version": "1"})

    c = mock_client(handler)
    assert c.healthz().version == "1" and calls == ["GET", "GET"]
    calls.clear()
    with pytest.raises(ClientError) as e:  # a POST without an Idempotency-Key is never repeated
        c.create_session({"sensor": "mono"})
    assert e.value.status == 429 and calls == ["POST"]


def test_server_sent_events_are_parsed_and_resumed_with_last_event_id() -> None:
    T = np.eye(4).tolist()
    first = (
        "retry: 10\n\n: a comment\n"
        f"id: 1\nevent: pose\ndata: {json.dumps({'id': 1, 'type': 'pose', 'seq': 0, 't': 0.5, 'tracking': 'ok', 'T_w_c': T})}\n\n"
        f'id: 2\nevent: tracking\ndata: {{"id": 2, "type": "tracking",\ndata: "state": "weak", "seq": 1}}\n\n'
    )
    second = (
        f"id: 3\nevent: keyframe\ndata: {json.dumps({'id': 3, 'type': 'keyframe', 'kf_id': 0, 'seq': 1, 't': 1.0, 'T_w_c': T, 'landmarks': 5})}\n\n"
        'id: 4\nevent: frame_error\ndata: {"id": 4, "type": "frame_error", "seq": 2, "reason": "not decodable"}\n\n'
        "id: 5\nevent: novelty\ndata: {}\n\n"
    )  # ends without a session event: the service stopped; the client resumes
    last = (
        'id: 6\nevent: session\ndata: {"id": 6, "type": "session", "state": "closed"}\n\nid: 7\ndata: {}\n\n'
    )
    seen: list[str | None] = []

    class Dropped(httpx.SyncByteStream):
        def __iter__(self) -> Iterator[bytes]:
            yield first.encode()
            raise httpx.RemoteProtocolError("peer closed connection")

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append(req.headers.get("last-event-id"))
        if len(seen) == 1:
            return httpx.Response(200, stream=Dropped(), headers={"content-type": "text/event-stream"})
        body = second if len(seen) == 2 else last
        return httpx.Response(200, content=body.encode(), headers={"content-type": "text/event-stream"})

    events = list(mock_client(handler).events("s1"))
    assert seen == [None, "2", "5"]  # resumed after the last event received, each time
    assert isinstance(events[0], PoseEvent) and events[0].seq == 0
    assert isinstance(events[1], TrackingEvent) and events[1].state == "weak"  # data lines joined
    assert isinstance(events[2], KeyframeEvent) and events[2].landmarks == 5
    assert isinstance(events[3], FrameErrorEvent) and (events[3].seq, events[3].reason) == (
        2,
        "not decodable",
    )
    assert events[4] == RawEvent(5, "novelty", "{}")
    assert isinstance(events[5], SessionEvent) and events[5].state == "closed"
    assert len(events) == 6  # nothing after the session event


def test_timestamps_are_sent_exactly() -> None:
    assert format_timestamp(1_403_636_579_758_555_392) == "1403636579.758555392"
    assert format_timestamp(5) == "0.000000005"
    with pytest.raises(ValueError, match=">= 0"):
        format_timestamp(-1)


# --------------------------------------------------------------------------------- real server
@dataclass
class Reference:
    """A sequence folder and what ``slam-service run`` made of it."""

    folder: Path
    out: Path
    report: dict[str, Any]


def seven_scenes(shared: Path, dest: Path, n: int) -> Path:
    """The first ``n`` frames of tum_7scenes_a (colour, depth, ground truth, camera.yaml)."""
    src = shared / "tum_7scenes_a"
    dest.mkdir(parents=True)
    shutil.copy(src / "camera.yaml", dest)
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        lines = (src / name).read_text().splitlines()
        header = [x for x in lines if x.startswith("#")]
        rows = [x for x in lines if x and not x.startswith("#")][:n]
        (dest / name).write_text("\n".join(header + rows) + "\n")
        for row in rows if name != "groundtruth.txt" else []:
            rel = row.split()[1]
            (dest / rel).parent.mkdir(exist_ok=True)
            shutil.copy(src / rel, dest / rel)
    return dest


@pytest.fixture(scope="module")
def tum(tmp_path_factory: pytest.TempPathFactory, shared_data: Path) -> Reference:
    folder = seven_scenes(shared_data, tmp_path_factory.mktemp("tum") / "tum_7scenes_30", N_FRAMES)
    out = folder.parent / "run"
    return Reference(folder, out, run_sequence(folder, "rgbd", out))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    root = tmp_path_factory.mktemp("service") / "data"

    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(state.frames, max_live=2)
        m.start()
        return m

    # Uploads stay at most 2 frames ahead of the worker (16 by default): with a warm spare worker the 30
    # frames are tracked in about a second, and the cancel test needs the upload still midway.
    app = build_service_app(
        Settings(data_dir=root),
        routers=SERVICE_ROUTERS,
        hooks_factory=manager,
        status_for={CapacityError: 503},
    )
    configure_uploads(app, RunnerOptions(max_ahead=2))
    with ThreadedServer(app) as s:
        yield s


@pytest.fixture
def client(server: ThreadedServer) -> Iterator[SlamClient]:
    with SlamClient(server.url, timeout=60.0) as c:
        yield c


def png(seed: int, w: int = 64, h: int = 48) -> bytes:
    ok, buf = cv2.imencode(".png", np.random.default_rng(seed).integers(0, 255, (h, w), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def test_sessions_frames_samples_and_health(client: SlamClient) -> None:
    assert client.healthz().status == "ok"
    assert {c.name for c in client.readyz().checks} >= {"data_dir", "store"}
    setup = {
        "sensor": "mono",
        "name": "client test",
        "cameras": [
            {
                "model": "pinhole",
                "width": 64,
                "height": 48,
                "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
            }
        ],
    }
    s = client.create_session(setup)
    assert s.state == "open" and s.setup.name == "client test" and s.frames == 0
    ack = client.put_frame(s.id, 0, png(0), t_ns=1_403_636_579_758_555_392)
    assert ack.t_ns == 1_403_636_579_758_555_392 and not ack.duplicate and ack.parts == {"image": len(png(0))}
    assert client.put_frame(s.id, 0, png(0), t="1403636579.758555392").duplicate
    with pytest.raises(ClientError) as e:
        client.put_frame(s.id, 0, png(1), t_ns=1_403_636_579_758_555_392)
    assert e.value.status == 409 and "already stored with different content" in e.value.detail
    imu = [{"t": 1.0 + i * 0.005, "gyro": [0.0, 0.0, 0.1], "accel": [0.0, 0.0, 9.81]} for i in range(4)]
    assert client.post_imu(s.id, imu).appended == 4
    assert client.post_imu_csv(s.id, "2000000000,0,0,0,0,0,9.81\n").appended == 1
    assert client.post_odometry(s.id, [{"t": 1.0, "v": 0.5, "omega": 0.0}]).appended == 1
    assert client.post_gps(s.id, [{"t": 1.0, "p_w": [1.0, 2.0, 3.0], "sigma": 2.0}]).appended == 1
    with pytest.raises(ClientError) as e:
        client.post_gps(s.id, [{"t": 1.0, "p_w": [1.0, 2.0, 3.0], "sigma": -2.0}])
    assert e.value.status == 422 and e.value.errors[0]["loc"][:2] == ["body", 0]
    assert client.get_session(s.id).frames == 1
    assert s.id in {x.id for x in client.list_sessions()}
    assert "slam_frames_acknowledged_total" in client.metrics_text()
    client.delete_session(s.id)
    with pytest.raises(ClientError) as e:
        client.get_session(s.id)
    assert e.value.status == 404


def test_upload_sequence_gives_what_slam_service_run_gives(
    tum: Reference, server: ThreadedServer, tmp_path: Path
) -> None:
    """A folder of 30 real RGB-D frames, zipped by upload_sequence, through the service: the downloads
    are byte for byte the files `slam-service run` wrote, and the ATE is run's."""
    seen: list[Operation] = []
    out = tmp_path / "out"
    summary = upload_sequence(server.url, tum.folder, "rgbd", out, progress=seen.append)
    assert summary["state"] == "succeeded" and summary["frames_done"] == summary["frames_total"] == N_FRAMES
    assert (out / "trajectory.tum").read_text() == (tum.out / "trajectory.tum").read_text()
    assert (out / "keyframes.tum").read_text() == (tum.out / "keyframes.tum").read_text()
    ours, theirs = read_ply(out / "map.ply"), read_ply(tum.out / "map.ply")
    np.testing.assert_array_equal(ours.points, theirs.points)
    metrics = json.loads((out / "metrics.json").read_text())
    assert summary["ground_truth"] and summary["alignment"] == "se3"
    assert abs(metrics["ate"]["rmse"] - tum.report["evaluation"]["ate"]["rmse"]) < 1e-9
    assert summary["ate_rmse_m"] == metrics["ate"]["rmse"]
    # progress: stages in order, frames_done never going back
    stages = [op.metadata.stage for op in seen]
    order = ["queued", "unpacking", "tracking", "finished"]
    assert stages[-1] == "finished" and [order.index(s) for s in stages] == sorted(
        order.index(s) for s in stages
    )
    done = [op.metadata.frames_done for op in seen]
    assert done == sorted(done)
    with SlamClient(server.url) as c:  # the session is an ordinary one
        sid = summary["session_id"]
        assert c.get_session(sid).frames == N_FRAMES
        pose = c.pose(sid)
        assert pose.tracking in ("ok", "weak") and pose.seq == N_FRAMES - 1
        traj = c.trajectory(sid)
        ref = read_trajectory(tum.out / "trajectory.tum", "tum")
        assert [p.t_ns for p in traj.poses] == ref.t_ns.tolist()
        np.testing.assert_allclose([p.position for p in traj.poses], ref.positions, rtol=0, atol=1e-12)
        assert len(c.map(sid, limit=10).points) == min(10, len(theirs.points))
        assert c.map_bytes(sid, format="ply") == (out / "map.ply").read_bytes()
        assert c.trajectory_text(sid, format="tum", keyframes=True) == (out / "keyframes.tum").read_text()


def test_upload_with_final_ba_gives_what_run_final_ba_gives(server: ThreadedServer, tmp_path: Path) -> None:
    """A simulated stereo flight uploaded with final_ba: the session is finished (the final bundle
    adjustment) before the downloads, which are byte for byte `slam-service run --final-ba`'s files."""
    cfg = SimulationConfig.model_validate(
        {
            "layout": "euroc",
            "sensor": "stereo",
            "duration_s": 3.0,
            "seed": 4,
            "camera": {"width": 376, "height": 240},
        }
    )
    folder = tmp_path / "seq"
    simulate_sequence(cfg, folder)
    report = run_sequence(folder, "stereo", tmp_path / "run", final_ba=True)
    assert report["final_ba"] is not None
    out = tmp_path / "out"
    summary = upload_sequence(server.url, folder, "stereo", out, final_ba=True)
    assert (
        summary["finish_operation"] is not None
        and summary["final_ba"]["cost_after"] == report["final_ba"]["cost_after"]
    )
    for name in ("trajectory.tum", "keyframes.tum", "map.ply"):
        assert (out / name).read_bytes() == (tmp_path / "run" / name).read_bytes(), name
    assert summary["ate_rmse_m"] == pytest.approx(report["evaluation"]["ate"]["rmse"], rel=1e-6)
    with SlamClient(server.url) as c:
        assert c.get_session(summary["session_id"]).state == "closed"


def test_a_simulated_stereo_upload_with_progress_and_events(tmp_path: Path, client: SlamClient) -> None:
    cfg = SimulationConfig.model_validate(
        {
            "layout": "euroc",
            "sensor": "stereo",
            "duration_s": 1.0,
            "seed": 4,
            "camera": {"width": 376, "height": 240},
        }
    )
    folder = tmp_path / "sim_stereo"
    simulate_sequence(cfg, folder)
    report = run_sequence(folder, "stereo", tmp_path / "run")
    with tarfile.open(tmp_path / "sim_stereo.tar.gz", "w:gz") as t:
        t.add(folder, folder.name)
    op = client.upload(tmp_path / "sim_stereo.tar.gz", "stereo")
    assert op.metadata.state == "pending"
    polls: list[Operation] = []
    done = client.wait_operation(op.id, progress=polls.append, poll_s=0.1, timeout_s=120)
    assert (
        done.metadata.state == "succeeded" and done.metadata.format == "euroc" and done.response is not None
    )
    assert polls[-1] == done and any(p.metadata.stage == "tracking" for p in polls)
    sid = done.response.session_id
    assert client.trajectory_text(sid) == (tmp_path / "run" / "trajectory.tum").read_text()
    # the events from the start: a pose per tracked frame
    ref = read_trajectory(tmp_path / "run" / "trajectory.tum", "tum")
    poses: list[PoseEvent] = []
    for ev in client.events(sid, read_timeout_s=30):
        if isinstance(ev, PoseEvent):
            poses.append(ev)
        if len(poses) == report["frames_tracked"]:
            break
    assert [p.id for p in poses] == sorted(p.id for p in poses)
    assert len(poses) == len(ref) and poses[-1].seq == report["frames_in"] - 1
    # live poses (before later optimisation) of the trajectory's frames; the last one is the estimate
    assert [round(p.t * 1e9) for p in poses] == ref.t_ns.tolist()
    assert client.pose(sid).T_w_c == poses[-1].T_w_c
    # resuming after the tenth event gives the rest
    rest = client.events(sid, last_event_id=poses[9].id, read_timeout_s=30)
    assert next(e for e in rest if isinstance(e, PoseEvent)).seq == poses[10].seq


def test_cancel_midway_idempotency_and_a_malicious_archive(
    tum: Reference,
    tmp_path: Path,
    client: SlamClient,
    server: ThreadedServer,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    manager = server.server.config.app.state.service.hooks
    put_frame, reached, cancelled = manager.put_frame, threading.Event(), threading.Event()

    def held(session_id: str, seq: int, *args: Any) -> Any:
        if seq >= 5:  # the upload cannot finish before the cancel below lands, however slow the machine
            reached.set()
            assert cancelled.wait(60)
        return put_frame(session_id, seq, *args)

    monkeypatch.setattr(manager, "put_frame", held)
    archive = zip_folder(tum.folder, tmp_path / "seq.zip")
    op = client.upload(archive, "rgbd", idempotency_key="same-key")
    again = client.upload(archive, "rgbd", idempotency_key="same-key")
    assert again.id == op.id
    assert reached.wait(60)  # frames 0-4 stored, the upload midway
    assert client.cancel_operation(f"operations/{op.id}").metadata.cancel_requested
    cancelled.set()
    done = client.wait_operation(op.id, poll_s=0.1, timeout_s=60)
    assert done.metadata.state == "cancelled" and done.error is not None and done.error.code == 1
    assert 5 <= client.get_session(op.id).frames < N_FRAMES
    # a zip whose member climbs out of the archive
    evil = tmp_path / "evil.zip"
    with zipfile.ZipFile(archive) as src, zipfile.ZipFile(evil, "w") as z:
        for info in src.infolist():
            z.writestr(info, src.read(info))
        z.writestr("tum_7scenes_30/../../../etc/cron.d/x", b"* * * * * root echo pwned")
    bad = client.wait_operation(client.upload(evil, "rgbd").id, poll_s=0.1, timeout_s=60)
    assert bad.metadata.state == "failed" and bad.error is not None and bad.error.code == 3
    assert "path traversal" in bad.error.message and "evil.zip" in bad.error.message
    with pytest.raises(UploadError, match="path traversal"):
        upload_sequence(str(client.http.base_url), evil, "rgbd", tmp_path / "out")


@pytest.mark.slow
def test_sigkill_of_the_worker_mid_batch_is_invisible(
    tum: Reference, tmp_path: Path, server: ThreadedServer
) -> None:
    """The session's worker dies mid-upload: the manager restarts it and replays the stored frames; the
    operation goes on and the trajectory is still run's, byte for byte."""
    app: Any = server.server.config.app
    manager = app.state.service.hooks
    assert isinstance(manager, SessionManager)
    with SlamClient(server.url) as c:
        op = c.upload(zip_folder(tum.folder, tmp_path / "seq.zip"), "rgbd")
        deadline = time.monotonic() + 60
        while c.get_operation(op.id).metadata.frames_done < 5:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        pid = manager.status(op.id).pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        done = c.wait_operation(op.id, poll_s=0.1, timeout_s=120)
        assert done.metadata.state == "succeeded", done.error
        assert manager.status(op.id).pid != pid
        assert c.trajectory_text(op.id) == (tum.out / "trajectory.tum").read_text()


# -------------------------------------------------------------------------------------- crash test
SERVE = """
import sys
import time
from pathlib import Path
from api.routes_results import results_router
from api.routes_uploads import RunnerOptions, configure_uploads, uploads_router
from api.service_app import build_service_app
from api.settings import Settings
from slam_service.service.server import serve
from slam_service.service.session_errors import CapacityError
from slam_service.service.sessions import SessionManager

class SlowManager(SessionManager):
    # frames after the fifth take 0.2 s each to store: the kill lands mid-batch on a slow machine too

    def put_frame(self, session_id, seq, *args):
        if seq >= 5:
            time.sleep(0.2)
        return super().put_frame(session_id, seq, *args)


def manager(state):
    m = (SlowManager if len(sys.argv) > 2 and sys.argv[2] == "slow" else SessionManager)(state.frames, max_live=2)
    m.start()
    return m

if __name__ == "__main__":
    settings = Settings(data_dir=Path(sys.argv[1]), port=0)
    # uploads at most 2 frames ahead of the worker (as the in-process server above): the kill lands mid-batch
    app = build_service_app(settings, routers=[uploads_router, results_router], hooks_factory=manager,
                            status_for={CapacityError: 503})
    configure_uploads(app, RunnerOptions(max_ahead=2))
    serve(settings, app, log_level="warning", on_ready=lambda url: print(f"slam-service listening on {url}", flush=True))
"""


class ServerProcess:
    """``serve`` in a subprocess, the way ``slam-service serve`` runs it, with the uploads and results routes."""

    def __init__(self, script: Path, root: Path, *, slow: bool = False) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(script), str(root), *(["slow"] if slow else [])],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONPATH": str(REPO)},
        )
        lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        stdout = self.proc.stdout

        def read() -> None:
            for line in stdout:
                lines.put(line.strip())

        threading.Thread(target=read, daemon=True).start()
        try:
            line = lines.get(timeout=60)
        except queue.Empty:
            self.proc.kill()
            raise AssertionError(
                f"the server did not start: {self.proc.stderr.read() if self.proc.stderr else ''}"
            ) from None
        assert line.startswith("slam-service listening on http://127.0.0.1:"), line
        self.url = line.rsplit(" ", 1)[1]

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.mark.slow
def test_sigkill_mid_batch_then_restart_resumes_and_loses_nothing(tum: Reference, tmp_path: Path) -> None:
    script = tmp_path / "serve.py"
    script.write_text(SERVE)
    root = tmp_path / "data"
    archive = zip_folder(tum.folder, tmp_path / "seq.zip")
    first = ServerProcess(script, root, slow=True)
    try:
        with SlamClient(first.url) as c:
            op = c.upload(archive, "rgbd")
            deadline = time.monotonic() + 60
            while (m := c.get_operation(op.id).metadata).frames_done < 5:
                assert time.monotonic() < deadline and not m.state == "succeeded"
                time.sleep(0.02)
        first.kill()
    finally:
        first.stop()
    frames = FrameStore.open(root)
    try:
        mid = frames.store.get_operation(op.id, owner=ANY_OWNER)
        stored = {r.seq: (r.sha256, r.committed_ns) for r in frames.store.list_frames(op.id)}
    finally:
        frames.close()
    assert mid.state == "running" and 5 <= len(stored) < N_FRAMES, (mid, len(stored))
    second = ServerProcess(script, root)
    try:
        with SlamClient(second.url) as c:
            done = c.wait_operation(op.id, poll_s=0.1, timeout_s=120)
            assert done.metadata.state == "succeeded", done.error
            assert done.metadata.frames_done == N_FRAMES
            est = parse_tum(c.trajectory_text(op.id), "service")
    finally:
        second.stop()
    frames = FrameStore.open(root)
    try:
        after = {r.seq: (r.sha256, r.committed_ns) for r in frames.store.list_frames(op.id)}
        assert sorted(after) == list(range(N_FRAMES))
        assert {s: after[s] for s in stored} == stored  # every frame acknowledged before the kill, untouched
        with zipfile.ZipFile(archive) as z:
            rgb = [
                x.split()[1]
                for x in (tum.folder / "rgb.txt").read_text().splitlines()
                if not x.startswith("#")
            ]
            for seq in (0, len(stored) - 1, N_FRAMES - 1):
                assert frames.read_frame(op.id, seq).parts["image"] == z.read(f"tum_7scenes_30/{rgb[seq]}")
    finally:
        frames.close()
    ref = read_trajectory(tum.out / "trajectory.tum", "tum")
    assert est.t_ns.tolist() == ref.t_ns.tolist()
    ate = evaluate(est, ref, align="none").to_dict()["ate"]["rmse"]
    assert ate < 0.01
