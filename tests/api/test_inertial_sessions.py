"""Stereo-inertial sessions end to end: uvicorn on a loopback port, the session manager's worker processes,
httpx. The oracle is ``slam-service run --sensor stereo-inertial`` (``pipeline.run.run_sequence``) on the
same simulated quadrotor sequence (EuRoC layout, IMU with noise and bias random walk), whose IMU is
initialised within it, so that the IMU changes the estimate.

- a live session (IMU posted ahead of each frame, frames PUT) gives its trajectory and keyframes byte for
  byte, every pose event says the IMU covered its frame, and ``/metrics`` has the session's pipeline gauges;
- the same after a snapshot and a kill -9 of the worker (the replay checks its digest);
- an upload of the archive fuses its IMU: the same trajectory;
- a frame whose IMU never comes is tracked after the server's horizon (``imu_covered: false``); IMU that
  comes later is late (a ``samples`` event), and a restore from a snapshot replays it the same.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from slam_service.client import SlamClient
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import run_sequence
from slam_service.service.engine import PoseEvent, SamplesEvent
from slam_service.service.server import ThreadedServer
from slam_service.service.upload_input import session_setup
from slam_service.sim.sequence import SimulationConfig, simulate_sequence
from tests.support.live_service import live_service, manager_of, upload_folder

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

IMU_WAIT_S = 0.5
CSV = {"content-type": "text/csv"}


@dataclass(frozen=True)
class Quad:
    folder: Path
    run: Path
    report: dict[str, Any]
    setup: dict[str, Any]
    imu: list[tuple[int, str]]  # (t_ns, the CSV line) of imu0/data.csv
    frames: list[tuple[int, bytes, bytes]]  # (t_ns, left, right)


@pytest.fixture(scope="module")
def quad(tmp_path_factory: pytest.TempPathFactory) -> Quad:
    folder = tmp_path_factory.mktemp("quad") / "quad"
    cfg = SimulationConfig.model_validate(
        {
            "layout": "euroc",
            "sensor": "stereo",
            "vehicle": "quadrotor",
            "duration_s": 6.0,
            "seed": 7,
            "camera": {"width": 376, "height": 240},
        }
    )
    simulate_sequence(cfg, folder)
    run = folder.parent / "run"
    report = run_sequence(folder, "stereo-inertial", run)
    # the IMU is initialised within the sequence and changes the estimate: equal to this run means fused
    assert report["inertial"]["initialised"] and report["frames_tracked"] == report["frames_in"]
    visual = folder.parent / "visual"
    run_sequence(folder, "stereo", visual)
    assert (visual / "trajectory.tum").read_text() != (run / "trajectory.tum").read_text()
    lines = (folder / "mav0/imu0/data.csv").read_text().splitlines()
    imu = [(int(line.split(",", 1)[0]), line) for line in lines if line and not line.startswith("#")]
    with open_sequence(folder) as seq:
        setup = session_setup(seq, "stereo-inertial")
        frames = [(f.t_ns, f.image.load(), f.right.load()) for f in seq.frame_list if f.right is not None]
    assert len(frames) == report["frames_in"]
    return Quad(folder, run, report, setup, imu, frames)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    with live_service(tmp_path_factory.mktemp("service") / "data", imu_wait_s=IMU_WAIT_S) as s:
        yield s


def seconds(t_ns: int) -> str:
    return f"{t_ns // 10**9}.{t_ns % 10**9:09d}"  # exact: the frame route parses decimal seconds to ns


def put_frame(http: httpx.Client, sid: str, seq: int, frame: tuple[int, bytes, bytes]) -> None:
    t, left, right = frame
    r = http.put(
        f"/v1/sessions/{sid}/frames/{seq}",
        files={"image": ("l.png", left, "image/png"), "right": ("r.png", right, "image/png")},
        data={"timestamp": seconds(t)},
    )
    assert r.status_code == 202, r.text


def post_imu(http: httpx.Client, sid: str, rows: list[tuple[int, str]]) -> dict[str, Any]:
    r = http.post(f"/v1/sessions/{sid}/imu", content="\n".join(line for _, line in rows) + "\n", headers=CSV)
    assert r.status_code == 202, r.text
    ack: dict[str, Any] = r.json()
    assert ack["appended"] == len(rows)
    return ack


def upto(quad: Quad, t_ns: int) -> int:
    """The number of IMU rows up to the first one at or after ``t_ns`` (those that cover it)."""
    return next((i + 1 for i, (t, _) in enumerate(quad.imu) if t >= t_ns), len(quad.imu))


def stream_live(http: httpx.Client, sid: str, quad: Quad, frames: range) -> None:
    """Frames PUT one after the other, each after the IMU up to the next frame's time (the IMU leads)."""
    posted = upto(quad, quad.frames[frames.start][0]) if frames.start else 0
    for k in frames:
        lead = quad.frames[k + 1][0] if k + 1 < len(quad.frames) else quad.imu[-1][0]
        n = upto(quad, lead)
        if n > posted:
            ack = post_imu(http, sid, quad.imu[posted:n])
            assert ack["used"] is True and ack["note"] is None  # stereo-inertial fuses the IMU
            posted = n
        put_frame(http, sid, k, quad.frames[k])


def assert_offline(http: httpx.Client, sid: str, quad: Quad) -> None:
    tum = http.get(f"/v1/sessions/{sid}/trajectory?format=tum").text
    assert tum == (quad.run / "trajectory.tum").read_text()
    keyframes = http.get(f"/v1/sessions/{sid}/trajectory?format=tum&keyframes=true").text
    assert keyframes == (quad.run / "keyframes.tum").read_text()


def metric(text: str, name: str, **labels: str) -> float:
    want = ",".join(f'{k}="{v}"' for k, v in labels.items())
    for line in text.splitlines():
        if line.startswith(f"{name}{{{want}}} "):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{name}{{{want}}} not in the exposition")


def test_a_live_stereo_inertial_session_is_the_offline_run(quad: Quad, server: ThreadedServer) -> None:
    manager = manager_of(server)
    n = len(quad.frames)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        r = http.post("/v1/sessions", json=quad.setup)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        stream_live(http, sid, quad, range(n))
        status = manager.wait_processed(sid, n - 1, timeout=900)
        assert (status.frames_processed, status.frames_failed) == (n, 0)
        assert_offline(http, sid, quad)
        poses = [e for e in manager.events(sid).after(0) if isinstance(e, PoseEvent)]
        assert [p.seq for p in poses] == list(range(n)) and all(p.imu_covered is True for p in poses)
        assert not any(isinstance(e, SamplesEvent) for e in manager.events(sid).after(0))

        # the session's pipeline gauges: what the offline run reports for the same frames
        text = http.get("/metrics").text
        assert metric(text, "slam_session_frames_processed", session=sid) == n
        assert metric(text, "slam_session_frames_tracked", session=sid) == quad.report["frames_tracked"]
        assert metric(text, "slam_session_keyframes", session=sid) == quad.report["keyframes"]
        assert metric(text, "slam_session_imu_initialised", session=sid) == 1.0
        states = {
            s: metric(text, "slam_session_tracking_state", session=sid, state=s) for s in ("ok", "weak")
        }
        assert sum(states.values()) == 1.0 and states[poses[-1].state] == 1.0
        # one backend update per frame that made keyframes, as the offline run times them
        updates = metric(text, "slam_session_backend_updates_total", session=sid)
        assert updates == quad.report["stage_ms"]["backend"]["count"]
        last = metric(text, "slam_session_backend_update_seconds_last", session=sid)
        total = metric(text, "slam_session_backend_update_seconds_total", session=sid)
        assert 0.0 < last <= total

    # the keyframes' window covariances through the client: symmetric positive definite 6x6 where present
    with SlamClient(server.url, timeout=120.0) as client:
        kfs = client.trajectory(sid, keyframes=True, covariance=True).poses
    assert len(kfs) == quad.report["keyframes"]
    covs = [np.asarray(p.covariance) for p in kfs if p.covariance is not None]
    assert covs and all(np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0 for C in covs)
    assert kfs[-1].covariance is not None  # the latest keyframe is in the window: computed on the query


def test_an_inertial_session_survives_kill_9_of_its_worker(quad: Quad, server: ThreadedServer) -> None:
    manager = manager_of(server)
    n = len(quad.frames)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        sid = http.post("/v1/sessions", json=quad.setup).json()["id"]
        stream_live(http, sid, quad, range(60))
        manager.wait_processed(sid, 59, timeout=900)
        assert manager.snapshot(sid).upto_seq == 59
        stream_live(http, sid, quad, range(60, 90))
        pid = manager.status(sid).pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        stream_live(http, sid, quad, range(90, n))
        status = manager.wait_processed(sid, n - 1, timeout=900)
        assert status.pid != pid and status.restored_upto_seq == 59
        assert status.restore_check == "identical" and status.frames_failed == 0
        assert_offline(http, sid, quad)


def test_an_upload_of_a_stereo_inertial_archive_fuses_its_imu(
    quad: Quad, server: ThreadedServer, tmp_path: Path
) -> None:
    sid = upload_folder(server, quad.folder, "stereo-inertial", tmp_path)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        assert_offline(http, sid, quad)


def test_a_frame_whose_imu_never_comes_is_tracked_after_the_horizon(
    quad: Quad, server: ThreadedServer
) -> None:
    manager = manager_of(server)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        sid = http.post("/v1/sessions", json=quad.setup).json()["id"]
        covered = upto(quad, quad.frames[7][0])  # IMU up to frame 7: frames 8 and 9 get none
        post_imu(http, sid, quad.imu[:covered])
        for k in range(10):
            put_frame(http, sid, k, quad.frames[k])
        manager.wait_processed(sid, 9, timeout=900)
        poses = {e.seq: e for e in manager.events(sid).after(0) if isinstance(e, PoseEvent)}
        assert [poses[k].imu_covered for k in range(10)] == [True] * 8 + [False] * 2
        assert all(poses[k].T_w_c is not None for k in range(10))  # tracked all the same

        # the IMU of frames 8 and 9 comes now: late, before frame 10; frames 10 and 11 are covered
        later = upto(quad, quad.frames[12][0])
        post_imu(http, sid, quad.imu[covered:later])
        for k in (10, 11):
            put_frame(http, sid, k, quad.frames[k])
        manager.wait_processed(sid, 11, timeout=900)
        events = manager.events(sid).after(0)
        late = [e for e in events if isinstance(e, SamplesEvent)]
        t9 = quad.frames[9][0]
        expected = sum(1 for t, _ in quad.imu[covered:later] if t < t9)  # older than frame 9, routed already
        assert [(e.seq, e.stream, e.late) for e in late] == [(10, "imu", expected)]
        assert 0 <= late[0].dropped <= expected and late[0].message.startswith(f"{expected} imu samples")
        assert [e.imu_covered for e in events if isinstance(e, PoseEvent) and e.seq >= 10] == [True, True]
        before = http.get(f"/v1/sessions/{sid}/trajectory?format=tum").text

        # a restore replays the frames with the samples they had: the same trajectory, digest identical
        assert manager.snapshot(sid).upto_seq == 11
        pid = manager.status(sid).pid
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        status = manager.wait_processed(sid, 11, timeout=900)
        assert status.pid != pid and status.restored_upto_seq == 11 and status.restore_check == "identical"
        assert http.get(f"/v1/sessions/{sid}/trajectory?format=tum").text == before
