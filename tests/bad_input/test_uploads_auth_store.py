"""Bad input against a real server (uvicorn on loopback, the session manager with real worker processes,
real SQLite): uploads, authentication and the store. Each row of the table is one case, what a client
does and what it gets:

============================================  ===========================================================
the client                                    gets
============================================  ===========================================================
deletes an upload's session mid-run           204; the worker is gone when DELETE returns, its live slot
                                              free; the operation ends ``cancelled`` (code 1, CANCELLED)
                                              naming the deleted session; no worker starts for it again
uploads an archive with ground truth          the session's metrics answer (200): the archive's
                                              ``groundtruth.txt`` is the session's ground truth
sends a frame or IMU samples to an upload's   409 ``session ... is closed``: the operation closed it when
session after the operation succeeded         it succeeded, so its result stays the uploaded one
sends wrong API keys again and again          401 for the first ``AUTH_FAILURE_BURST`` from one client
                                              address, then 429 with ``Retry-After`` for every request from
                                              it (a valid key too) until a token is back; other addresses
                                              and valid keys elsewhere are not affected
deletes a session with 100,000 samples        ``slam.db`` shrinks (incremental auto-vacuum)
============================================  ===========================================================
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.auth import AUTH_FAILURE_BURST, AUTH_FAILURE_RATE_PER_S
from api.routes_results import results_router
from api.routes_uploads import RunnerOptions, configure_uploads, uploads_router
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.client import ClientError, SlamClient
from slam_service.io.trajectory_io import parse_tum
from slam_service.service import results
from slam_service.service.server import ThreadedServer
from slam_service.service.session_errors import CapacityError
from slam_service.service.sessions import SessionManager
from slam_service.upload import zip_folder

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "data" / "sample"  # 3 s of RGB-D frames with ground truth (data/sample/README.md)
MAX_LIVE = 2
IMU = {
    "gyro_noise_density": 1.7e-4,
    "gyro_random_walk": 1.9e-5,
    "accel_noise_density": 2e-3,
    "accel_random_walk": 3e-3,
    "rate_hz": 200.0,
}
MONO_INERTIAL = {
    "sensor": "mono-inertial",
    "cameras": [
        {
            "model": "pinhole",
            "width": 64,
            "height": 48,
            "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
            "T_b_c": np.eye(4).tolist(),
        }
    ],
    "imu": IMU,
}


def wait_for(condition: Any, what: str, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


# ------------------------------------------------------------------------------- the server under test
@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    root = tmp_path_factory.mktemp("service") / "data"

    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(state.frames, max_live=MAX_LIVE)
        m.start()
        return m

    app = build_service_app(
        Settings(data_dir=root),
        routers=[uploads_router, results_router],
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


def manager_of(server: ThreadedServer) -> SessionManager:
    hooks = server.server.config.app.state.service.hooks
    assert isinstance(hooks, SessionManager)
    return hooks


@pytest.fixture(scope="module")
def sample_zip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return zip_folder(SAMPLE, tmp_path_factory.mktemp("archives") / "sample.zip")


# --------------------------------------------------------------------- deleting an upload's session
def test_deleting_an_uploads_session_mid_run_stops_its_worker_at_once(
    server: ThreadedServer, client: SlamClient, sample_zip: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    manager = manager_of(server)
    wait_processed, deleted = manager.wait_processed, threading.Event()

    def waiting(session_id: str, seq: int | None = None, timeout: float = 60.0) -> Any:
        # From frame 5 on the runner waits, inside a real call to the worker, for a frame that never
        # comes until the session is deleted: the upload is midway whatever the machine's speed.
        if seq is not None and seq >= 5 and not deleted.is_set():
            return wait_processed(session_id, 10**9, timeout)
        return wait_processed(session_id, seq, timeout)

    monkeypatch.setattr(manager, "wait_processed", waiting)
    op = client.upload(sample_zip, "rgbd")
    wait_for(lambda: client.get_operation(op.id).metadata.frames_done >= 5, "5 frames processed")
    pid = manager.status(op.id).pid
    assert pid is not None and process_exists(pid)
    client.delete_session(op.id)
    # when DELETE returns, the worker is gone and its live slot free
    assert not process_exists(pid)
    assert op.id not in manager.live_sessions() and len(manager.live_sessions()) < MAX_LIVE
    deleted.set()
    done = client.wait_operation(op.id, poll_s=0.05, timeout_s=60)
    assert op.id not in manager.live_sessions()  # no worker was started for it again
    assert done.metadata.state == "cancelled" and done.error is not None and done.error.code == 1
    assert f"session {op.id!r} was deleted" in done.error.message
    assert done.response is None
    with pytest.raises(ClientError) as e:
        client.get_session(op.id)
    assert e.value.status == 404


# ------------------------------------------------------------------------ an upload's ground truth
def test_an_upload_uses_the_archives_ground_truth_and_closes_its_session(
    server: ThreadedServer, client: SlamClient, sample_zip: Path
) -> None:
    done = client.wait_operation(client.upload(sample_zip, "rgbd").id, poll_s=0.1, timeout_s=300)
    assert done.metadata.state == "succeeded", done.error
    assert done.response is not None
    sid, n = done.response.session_id, done.metadata.frames_total
    assert n == len((SAMPLE / "rgb.txt").read_text().split("\n")) - 3  # two header lines, a final newline
    # the stored ground truth is the archive's groundtruth.txt (T_w_c of the camera already)
    state: ServiceState = server.server.config.app.state.service
    stored = results.read_ground_truth(state.frames.data_dir.exports_dir(sid))
    expected = parse_tum((SAMPLE / "groundtruth.txt").read_text(), "groundtruth.txt")
    assert stored is not None
    np.testing.assert_array_equal(stored.t_ns, expected.t_ns)
    np.testing.assert_allclose(stored.poses, expected.poses, rtol=0, atol=1e-9)
    metrics = client.metrics(sid)
    assert metrics.reference_poses == len(expected)
    assert metrics.matched == metrics.estimate_poses == len(client.trajectory(sid).poses) > 0
    assert 0.0 <= metrics.ate.rmse < 0.5  # a simulated sequence, tracked: far below the room's size
    # the session holds the uploaded result: closed, later frames and samples are refused
    assert client.get_session(sid).state == "closed"
    image = (SAMPLE / "rgb" / "3.950000000.jpg").read_bytes()
    depth = (SAMPLE / "depth" / "3.950000000.png").read_bytes()
    with pytest.raises(ClientError) as e:
        client.put_frame(sid, n, image, t="10.0", depth=depth)
    assert e.value.status == 409 and f"session {sid!r} is closed" in e.value.detail
    with pytest.raises(ClientError) as e:
        client.post_imu(sid, [{"t": 10.0, "gyro": [0.0, 0.0, 0.1], "accel": [0.0, 0.0, 9.81]}])
    assert e.value.status == 409 and f"session {sid!r} is closed" in e.value.detail
    assert client.get_session(sid).frames == n


# ------------------------------------------------------------------------------------ the store
def test_deleting_a_session_with_100000_samples_shrinks_slam_db(
    server: ThreadedServer, client: SlamClient
) -> None:
    state: ServiceState = server.server.config.app.state.service
    db = state.store.path
    sid = client.create_session(MONO_INERTIAL).id
    t0 = 1_000_000_000
    csv = "".join(f"{t0 + i * 5_000_000},0.1,0.2,0.3,0.0,0.0,9.81\n" for i in range(100_000))
    assert client.post_imu_csv(sid, csv).appended == 100_000
    state.store.db.rows("PRAGMA wal_checkpoint(TRUNCATE)")  # the samples' pages in slam.db itself
    full = db.stat().st_size
    client.delete_session(sid)
    after = db.stat().st_size
    assert full > 4 * 2**20  # 100,000 rows of eight numbers
    assert after < full - 3 * 2**20, (full, after)


# ------------------------------------------------------------------------------ failed authentication
class Clock:
    """A stepped monotonic clock (seconds) for the rate limiters: no sleeping, no timing race."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def http_from(url: str, address: str, key: str | None) -> httpx.Client:
    """A client whose connections leave from ``address`` (any 127.x.y.z is this host's loopback)."""
    headers = {} if key is None else {"X-API-Key": key}
    return httpx.Client(
        base_url=url, headers=headers, transport=httpx.HTTPTransport(local_address=address), timeout=30
    )


# (who, the key it sends, status once 127.0.0.1 spent its failures); "good" is a valid key
AFTER_LOCKOUT = [
    ("the locked-out address, a wrong key", "127.0.0.1", "sk_wrong", 429),
    ("the locked-out address, no key", "127.0.0.1", None, 429),
    ("the locked-out address, a valid key", "127.0.0.1", "good", 429),
    ("another address, a wrong key", "127.0.0.2", "sk_wrong", 401),
    ("another address, a valid key", "127.0.0.2", "good", 200),
]


def test_failed_authentication_is_limited_per_client_address(tmp_path: Path) -> None:
    clock = Clock()
    app = build_service_app(Settings(data_dir=tmp_path / "data"), clock=clock)
    with ThreadedServer(app) as s:
        good = app.state.service.keyring.create("good").plaintext
        with http_from(s.url, "127.0.0.1", "sk_wrong") as wrong:
            statuses = [wrong.get("/v1/sessions").status_code for _ in range(AUTH_FAILURE_BURST)]
            assert statuses == [401] * AUTH_FAILURE_BURST
            r = wrong.get("/v1/sessions")
            assert r.status_code == 429 and r.headers["content-type"] == "application/problem+json"
            wait = 1.0 / AUTH_FAILURE_RATE_PER_S
            assert r.headers["retry-after"] == str(int(wait))
            assert "too many failed authentications" in r.json()["detail"]
            assert "127.0.0.1" in r.json()["detail"]
        for who, address, key, status in AFTER_LOCKOUT:
            with http_from(s.url, address, good if key == "good" else key) as c:
                assert c.get("/v1/sessions").status_code == status, who
        assert s.server.started
        clock.t += 1.0 / AUTH_FAILURE_RATE_PER_S  # one token back: one more attempt
        with http_from(s.url, "127.0.0.1", good) as c:
            assert c.get("/v1/sessions").status_code == 200
        with http_from(s.url, "127.0.0.1", "sk_wrong") as c:
            assert c.get("/v1/sessions").status_code == 401
            assert c.get("/v1/sessions").status_code == 429
        # health endpoints need no key and are never locked out
        with http_from(s.url, "127.0.0.1", None) as c:
            assert c.get("/healthz").status_code == 200
