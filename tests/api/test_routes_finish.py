"""``POST /v1/sessions/{id}:finish`` end to end: uvicorn on a loopback port, the session manager's worker
processes, httpx and the client. The oracle is ``slam-service run --sensor stereo --final-ba``
(``pipeline.run.run_sequence(final_ba=True)``) on the same simulated stereo flight (EuRoC layout), whose
final bundle adjustment moves the trajectory (so equal to it means adjusted, not merely tracked).

- a live session PUT frame by frame, then finished through the client: the operation succeeds with the
  offline run's ``final_ba`` figures, ``trajectory?stage=final`` (and the default once finished) is the
  offline ``--final-ba`` trajectory.tum and keyframes.tum byte for byte, ``stage=online`` the run
  without it, and so are the maps (map.ply) and the metrics (ATE); the event stream ends with
  ``finished`` then ``session`` (closed);
- a kill -9 of the worker during the final bundle adjustment (seen in the worker's log): the operation
  still succeeds, by a restarted worker (snapshot + replay), with the same bytes;
- errors: an unknown session 404, another key's session 404 (it cannot be finished), ``stage=final``
  before the finish 409, frames and samples after it 409, a bad stage 422, covariance with the final
  stage 422, cancelling a finish 409;
- idempotency: finishing again answers the same operation (200), also once done; a session with fewer
  than 2 keyframes is finished (closed) without an adjustment, and the response says why;
- a kill -9 of the API process (``slam-service serve``) during the finish: the next server resumes the
  operation to the same final trajectory.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from slam_service.client import ClientError, SlamClient
from slam_service.io.sequence import open_sequence
from slam_service.io.trajectory_io import format_tum
from slam_service.pipeline.run import run_sequence
from slam_service.service.engine import FinishedEvent
from slam_service.service.files import FrameStore
from slam_service.service.keys import KeyRing
from slam_service.service.server import ThreadedServer
from slam_service.service.upload_input import session_setup
from slam_service.sim.sequence import SimulationConfig, simulate_sequence
from tests.support.live_service import live_service, manager_of

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

REPO = Path(__file__).resolve().parents[2]
BA_STARTED = "final bundle adjustment of"  # the worker's log line as the adjustment starts
BA_DONE = "final bundle adjustment: done"


@dataclass(frozen=True)
class Flight:
    final: Path  # run --final-ba
    online: Path  # run without it
    report: dict[str, Any]
    online_report: dict[str, Any]
    setup: dict[str, Any]
    frames: list[tuple[int, bytes, bytes]]  # (t_ns, left, right)
    ground_truth: str  # TUM text of the left camera


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Flight:
    root = tmp_path_factory.mktemp("flight")
    folder = root / "seq"
    cfg = SimulationConfig.model_validate(
        {
            "layout": "euroc",
            "sensor": "stereo",
            "duration_s": 6.0,
            "seed": 4,
            "camera": {"width": 376, "height": 240},
        }
    )
    simulate_sequence(cfg, folder)
    report = run_sequence(folder, "stereo", root / "final", final_ba=True)
    online = run_sequence(folder, "stereo", root / "online")
    assert report["final_ba"] is not None and report["keyframes"] >= 2
    # the adjustment moves the trajectory: equal to the final run means the adjustment ran
    assert (root / "final/trajectory.tum").read_text() != (root / "online/trajectory.tum").read_text()
    with open_sequence(folder) as seq:
        setup = session_setup(seq, "stereo")
        frames = [(f.t_ns, f.image.load(), f.right.load()) for f in seq.frame_list if f.right is not None]
        gt = seq.ground_truth_cam0()
    assert len(frames) == report["frames_in"] and gt is not None
    return Flight(root / "final", root / "online", report, online, setup, frames, format_tum(gt, "gt"))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    with live_service(tmp_path_factory.mktemp("service") / "data") as s:
        yield s


def seconds(t_ns: int) -> str:
    return f"{t_ns // 10**9}.{t_ns % 10**9:09d}"  # exact: the frame route parses decimal seconds to ns


def put_frame(http: httpx.Client, sid: str, seq: int, frame: tuple[int, bytes, bytes]) -> httpx.Response:
    t, left, right = frame
    return http.put(
        f"/v1/sessions/{sid}/frames/{seq}",
        files={"image": ("l.png", left, "image/png"), "right": ("r.png", right, "image/png")},
        data={"timestamp": seconds(t)},
    )


def live_session(
    server: ThreadedServer, flight: Flight, frames: range, snapshot_at: int | None = None
) -> str:
    """A session with ``frames`` PUT one after the other (a snapshot after ``snapshot_at``), all processed."""
    manager = manager_of(server)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        r = http.post("/v1/sessions", json=flight.setup)
        assert r.status_code == 201, r.text
        sid: str = r.json()["id"]
        for k in frames:
            r = put_frame(http, sid, k, flight.frames[k])
            assert r.status_code == 202, r.text
            if k == snapshot_at:
                manager.wait_processed(sid, k, timeout=900)
                assert manager.snapshot(sid).upto_seq == k
    status = manager.wait_processed(sid, frames[-1], timeout=900)
    assert (status.frames_processed, status.frames_failed) == (len(frames), 0)
    return sid


def assert_final(http: httpx.Client, sid: str, flight: Flight) -> None:
    """The session's stages are the offline runs' files, byte for byte."""
    base = f"/v1/sessions/{sid}/trajectory"
    for name, keyframes in (("trajectory.tum", "false"), ("keyframes.tum", "true")):
        final = (flight.final / name).read_text()
        assert (
            http.get(base, params={"format": "tum", "keyframes": keyframes, "stage": "final"}).text == final
        )
        assert http.get(base, params={"format": "tum", "keyframes": keyframes}).text == final  # the default
        assert http.get(f"{base}/tum", params={"keyframes": keyframes, "stage": "final"}).text == final
        online = http.get(base, params={"format": "tum", "keyframes": keyframes, "stage": "online"}).text
        assert online == (flight.online / name).read_text()
    # the map: the offline runs' map.ply, byte for byte; the COLMAP model moves with the adjustment
    ply = f"/v1/sessions/{sid}/map/ply"
    assert http.get(ply).content == (flight.final / "map.ply").read_bytes()
    assert http.get(ply, params={"stage": "final"}).content == (flight.final / "map.ply").read_bytes()
    assert http.get(ply, params={"stage": "online"}).content == (flight.online / "map.ply").read_bytes()
    colmap = f"/v1/sessions/{sid}/map/colmap"
    final_zip, online_zip = (http.get(colmap, params={"stage": s}) for s in ("final", "online"))
    assert final_zip.status_code == online_zip.status_code == 200
    assert final_zip.content != online_zip.content


def test_finishing_a_live_session_is_the_offline_final_ba_run(flight: Flight, server: ThreadedServer) -> None:
    n = len(flight.frames)
    sid = live_session(server, flight, range(n))
    with SlamClient(server.url, timeout=120.0) as client:
        with pytest.raises(ClientError) as before:
            client.trajectory(sid, stage="final")
        assert before.value.status == 409 and ":finish" in before.value.detail
        events = client.events(sid, read_timeout_s=120.0)
        op = client.finish(sid, timeout_s=900)
        assert op.done and op.metadata.state == "succeeded", op
        assert op.metadata.kind == "finish" and op.metadata.session_id == sid
        assert op.metadata.stage == "finished" and op.metadata.frames_done == op.metadata.frames_total == n
        result = op.response
        assert result is not None and result.session_id == sid and result.note is None
        assert (result.frames, result.keyframes) == (n, flight.report["keyframes"])
        ba = result.final_ba
        offline = flight.report["final_ba"]
        assert ba is not None and ba.status == "ok"
        # the same problem and optimizer: the same costs and iterations to the last bit (time aside)
        for field in ("method", "cost_before", "cost_after", "rms_px_before", "rms_px_after", "iterations"):
            assert getattr(ba, field) == offline[field], field
        session = client.get_session(sid)
        assert session.state == "closed"
        final = client.trajectory(sid)  # JSON: the final stage by default, the same poses as stage=final
        assert final == client.trajectory(sid, stage="final")
        assert len(final.poses) == flight.report["frames_tracked"]
        # the stream: every frame's events, then `finished`, then the session's end
        got = list(events)
        kinds = [getattr(e, "type", None) for e in got]
        assert kinds[-2:] == ["finished", "session"], kinds[-5:]
        finished = got[-2]
        assert finished.bundle_adjustment is True and finished.operation_id == op.id
        assert got[-1].state == "closed" and op.id in (got[-1].detail or "")
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        assert_final(http, sid, flight)
        # the metrics of each stage are the offline runs' (the ground truth goes through TUM text)
        put = http.put(f"/v1/sessions/{sid}/ground-truth/tum", content=flight.ground_truth)
        assert put.status_code == 201, put.text
        for stage, report in (("final", flight.report), ("online", flight.online_report)):
            ate = http.get(f"/v1/sessions/{sid}/metrics", params={"stage": stage}).json()["ate"]["rmse"]
            assert ate == pytest.approx(report["evaluation"]["ate"]["rmse"], rel=1e-6), stage
        default = http.get(f"/v1/sessions/{sid}/metrics").json()["ate"]["rmse"]
        assert default == pytest.approx(flight.report["evaluation"]["ate"]["rmse"], rel=1e-6)


def finish_and_kill_during_the_adjustment(server: ThreadedServer, sid: str) -> tuple[str, int, int, bool]:
    """POST :finish, then kill -9 the worker as soon as its log says the final adjustment started;
    ``(operation id, pid killed, log offset before, whether the adjustment was still running)``."""
    manager = manager_of(server)
    pid = manager.status(sid).pid
    assert pid is not None
    log = manager.frames.data_dir.logs_dir(sid) / "worker.log"
    start = log.stat().st_size
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        r = http.post(f"/v1/sessions/{sid}:finish")
    assert r.status_code == 202, r.text
    op_id: str = r.json()["name"].removeprefix("operations/")
    assert r.headers["location"] == f"/v1/operations/{op_id}"
    deadline = time.monotonic() + 600
    while True:
        with open(log, "rb") as f:
            f.seek(start)
            text = f.read().decode(errors="replace")
        if BA_STARTED in text:
            os.kill(pid, signal.SIGKILL)
            break
        assert time.monotonic() < deadline, "the final bundle adjustment did not start"
        time.sleep(0.001)
    return op_id, pid, start, BA_DONE not in text


def test_a_kill_9_during_the_final_bundle_adjustment_leaves_it_finishable(
    flight: Flight, server: ThreadedServer
) -> None:
    """The adjustment takes about 0.1 s here: a kill that came after it is done tests nothing, so the
    test tries again on a new session (at most 3); the log after the kill proves where it landed."""
    manager = manager_of(server)
    n = len(flight.frames)
    for _attempt in range(3):
        sid = live_session(server, flight, range(n), snapshot_at=n // 2)
        op_id, pid, start, mid_adjustment = finish_and_kill_during_the_adjustment(server, sid)
        with SlamClient(server.url, timeout=120.0) as client:
            op = client.wait_operation(op_id, poll_s=0.2, timeout_s=900)
            assert op.metadata.state == "succeeded", op  # killed mid-adjustment or not
            assert client.finish(sid).id == op_id  # asked again: the same operation, done
        if mid_adjustment:
            break
    else:
        pytest.fail("3 kills in a row came after the adjustment was done: nothing was tested")
    status = manager.status(sid)  # the finished worker was evicted: a replay serves the status
    assert status.pid != pid
    log = manager.frames.data_dir.logs_dir(sid) / "worker.log"
    with open(log, "rb") as f:
        f.seek(start)
        after = f.read().decode(errors="replace")
    assert after.count(BA_STARTED) == 2 and after.count(BA_DONE) == 1  # killed once, then run again
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        assert_final(http, sid, flight)


def test_finish_errors(flight: Flight, server: ThreadedServer) -> None:
    sid = live_session(server, flight, range(12))
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        unknown = http.post("/v1/sessions/0123456789abcdef:finish")
        assert unknown.status_code == 404 and "not found" in unknown.json()["detail"]
        assert http.post("/v1/sessions/not%20an%20id:finish").status_code == 422
        r = http.get(f"/v1/sessions/{sid}/trajectory", params={"stage": "final"})
        assert r.status_code == 409 and r.json()["type"].endswith("/not-finished"), r.text
        assert ":finish" in r.json()["detail"]
        r = http.get(f"/v1/sessions/{sid}/trajectory", params={"stage": "best"})
        assert r.status_code == 422 and "stage" in r.text
        for path in ("map", "map/ply", "map/colmap", "trajectory/euroc"):
            r = http.get(f"/v1/sessions/{sid}/{path}", params={"stage": "final"})
            assert r.status_code == 409 and r.json()["type"].endswith("/not-finished"), (path, r.text)
        # online before the finish: the engine's, as ever
        assert http.get(f"/v1/sessions/{sid}/trajectory", params={"stage": "online"}).status_code == 200

        op = http.post(f"/v1/sessions/{sid}:finish").json()
        op_id = op["name"].removeprefix("operations/")
        # closed at once: frames and samples after the finish are refused, naming the reason
        late = put_frame(http, sid, 12, flight.frames[12])
        assert late.status_code == 409 and "closed" in late.json()["detail"], late.text
        sample = {"t": 100.0, "gyro": [0.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.81]}
        imu = http.post(f"/v1/sessions/{sid}/imu", json=[sample])
        assert imu.status_code == 409 and "closed" in imu.json()["detail"], imu.text
        cancel = http.post(f"/v1/operations/{op_id}:cancel")
        assert cancel.status_code in (200, 409)  # 200 only when it was done already (unchanged)
        if cancel.status_code == 409:
            assert "cannot be cancelled" in cancel.json()["detail"]
        with SlamClient(server.url, timeout=120.0) as client:
            done = client.wait_operation(op_id, timeout_s=900)
        assert done.metadata.state == "succeeded" and done.response is not None
        r = http.get(f"/v1/sessions/{sid}/trajectory", params={"covariance": "true"})
        assert r.status_code == 422 and "stage=online" in r.json()["detail"], r.text
        # the covariances are the online window's: a worker replays the session (503 while it does)
        deadline = time.monotonic() + 600
        while True:
            r = http.get(f"/v1/sessions/{sid}/trajectory", params={"covariance": "true", "stage": "online"})
            if r.status_code != 503 or time.monotonic() > deadline:
                break
            time.sleep(float(r.headers["retry-after"]))
        assert r.status_code == 200, r.text
        assert [p["t_ns"] for p in r.json()["poses"]] == [
            p["t_ns"]
            for p in http.get(f"/v1/sessions/{sid}/trajectory", params={"stage": "final"}).json()["poses"]
        ]


def test_another_key_cannot_finish_a_session(tmp_path: Path, flight: Flight) -> None:
    data = tmp_path / "data"
    frames = FrameStore.open(data)
    try:
        ring = KeyRing(frames.store)
        mine, theirs = ring.create("mine").plaintext, ring.create("theirs").plaintext
    finally:
        frames.close()
    with live_service(data) as server:
        with httpx.Client(base_url=server.url, timeout=120.0, headers={"X-API-Key": mine}) as http:
            r = http.post("/v1/sessions", json=flight.setup)
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
        with httpx.Client(base_url=server.url, timeout=120.0, headers={"X-API-Key": theirs}) as other:
            r = other.post(f"/v1/sessions/{sid}:finish")
            assert r.status_code == 404, r.text
        with SlamClient(server.url, timeout=120.0, api_key=mine) as client:
            assert client.get_session(sid).state == "open"  # untouched by the other key's request
            # one frame: no keyframe pair, so the finish closes it without an adjustment and says why
            t_ns, left, right = flight.frames[0]
            client.put_frame(sid, 0, left, right=right, t_ns=t_ns)
            first = client.finish(sid, wait=False)
            op = client.finish(sid, timeout_s=900)
            assert op.id == first.id and op.metadata.state == "succeeded"
            assert op.response is not None and op.response.final_ba is None
            assert op.response.note is not None and "at least 2" in op.response.note
            assert client.get_session(sid).state == "closed"
            online = client.trajectory_text(sid, stage="online")
            assert client.trajectory_text(sid, stage="final") == online  # nothing adjusted
        with httpx.Client(base_url=server.url, timeout=120.0, headers={"X-API-Key": theirs}) as other:
            assert other.get(f"/v1/operations/{op.id}").status_code == 404
            assert other.get(f"/v1/sessions/{sid}/trajectory", params={"stage": "final"}).status_code == 404
        events = manager_of(server).events(sid).after(0)
        finished = [e for e in events if isinstance(e, FinishedEvent)]
        assert len(finished) == 1 and finished[0].bundle_adjustment is False


def _serve(data: Path, log: Path) -> tuple[subprocess.Popen[str], str]:
    """``slam-service serve`` on a free port (its log appended to ``log``) and its URL."""
    with open(log, "a") as err:  # the child keeps its copy
        proc = subprocess.Popen(
            [sys.executable, "-m", "slam_service.cli", "serve", "--data-dir", str(data), "--port", "0"],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            cwd=REPO,
        )
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "listening on http://127.0.0.1:" in line, (line, log.read_text())
    return proc, line.strip().rsplit(" ", 1)[-1]


def test_a_finish_the_server_was_killed_during_resumes_at_its_next_start(
    flight: Flight, tmp_path: Path
) -> None:
    """kill -9 of the API process (its workers go with it) while the finish replays the session: the
    operation is unfinished in the store, and the next server resumes it to the same final trajectory."""
    data, log = tmp_path / "data", tmp_path / "serve.log"
    proc, url = _serve(data, log)
    try:
        with SlamClient(url, timeout=120.0) as client:
            sid = client.create_session(flight.setup).id
            for k, (t_ns, left, right) in enumerate(flight.frames):
                client.put_frame(sid, k, left, right=right, t_ns=t_ns)
        # a clean stop evicts the session: the finish below first replays every frame (seconds)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=120) == 0
        proc, url = _serve(data, log)
        with httpx.Client(base_url=url, timeout=120.0) as http:
            r = http.post(f"/v1/sessions/{sid}:finish")
        assert r.status_code == 202 and r.json()["done"] is False, r.text
        op_id = r.json()["name"].removeprefix("operations/")
        proc.kill()  # SIGKILL
        proc.wait(timeout=60)
        frames = FrameStore.open(data)
        try:
            op = frames.store.get_operation(op_id, owner=None)
            assert not op.done and frames.store.get_session(sid, owner=None).state == "closed"
        finally:
            frames.close()
        proc, url = _serve(data, log)  # its start-up resumes the unfinished operation
        with SlamClient(url, timeout=120.0) as client:
            done = client.wait_operation(op_id, timeout_s=900)
            assert done.metadata.state == "succeeded", done
            assert client.trajectory_text(sid, stage="final") == (flight.final / "trajectory.tum").read_text()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
