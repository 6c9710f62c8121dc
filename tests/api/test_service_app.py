"""api.service_app and slam_service.service.server: building touches no file, start-up opens the store and
recovers after a crash, 503 before start-up, readiness and metrics, the session hooks' lifecycle, the
OpenAPI document (every $ref resolves), the import chain without gtsam, and end to end with a real uvicorn
on a free loopback port driven by httpx: in a thread (sessions, frames, re-sends, conflicts, samples,
restart on the same data directory, a real TUM RGB-D sequence) and as ``serve()`` in a subprocess stopped
by SIGTERM."""

from __future__ import annotations

import hashlib
import json
import queue
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import yaml
from fastapi import APIRouter
from fastapi.testclient import TestClient

from api.dependencies import Caller, State
from api.problems import PROBLEM_JSON
from api.routers import SERVICE_ROUTERS
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.files import FrameStore
from slam_service.service.server import ServerError, ThreadedServer, bind_socket
from slam_service.service.store import SessionRecord

REPO = Path(__file__).resolve().parents[2]
SETUP = {
    "sensor": "mono",
    "cameras": [
        {
            "model": "pinhole",
            "width": 64,
            "height": 48,
            "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
        }
    ],
}


def png(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, size=(48, 64), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def digest(parts: dict[str, bytes]) -> str:
    h = hashlib.sha256()
    for name in sorted(parts):
        h.update(name.encode() + b"\0" + len(parts[name]).to_bytes(8, "big") + parts[name])
    return h.hexdigest()


def service(c: TestClient) -> ServiceState:
    state: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return state


def metric(text: str, sample: str) -> float:
    for line in text.splitlines():
        if line.startswith(sample + " "):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{sample} not in the exposition")


# ---------------------------------------------------------------------------- build and start-up
def test_building_the_app_touches_no_file(tmp_path: Path) -> None:
    app = build_service_app(Settings(data_dir=tmp_path / "never"))
    assert app.openapi()["paths"]
    assert not (tmp_path / "never").exists()


def test_before_start_up_requests_are_503_and_not_ready(tmp_path: Path) -> None:
    client = TestClient(build_service_app(Settings(data_dir=tmp_path / "data")))  # no lifespan: not started
    r = client.get("/v1/sessions")
    assert r.status_code == 503 and r.headers["content-type"].startswith(PROBLEM_JSON)
    assert "not started" in r.json()["detail"]
    ready = client.get("/readyz")
    assert ready.status_code == 503
    assert {c["name"]: c["ok"] for c in ready.json()["checks"]} == {"data_dir": False, "store": False}
    assert client.get("/healthz").status_code == 200


def test_start_up_creates_the_store_and_shutdown_closes_it(tmp_path: Path) -> None:
    app = build_service_app(Settings(data_dir=tmp_path / "a" / "b"))
    with TestClient(app) as c:
        assert (tmp_path / "a" / "b" / "slam.db").is_file()
        ready = c.get("/readyz")
        assert ready.status_code == 200 and [x["name"] for x in ready.json()["checks"]] == [
            "data_dir",
            "store",
        ]
        state = service(c)
        assert state.store.journal_mode() == "wal"
    assert c.get("/v1/sessions").status_code == 503  # after shutdown the store is closed


def test_start_up_recovers_after_a_crash(tmp_path: Path) -> None:
    root = tmp_path / "data"
    frames = FrameStore.open(root)
    session = frames.store.create_session("mono", SETUP, owner_key_id=None)
    kept = frames.put_frame(session.id, 0, 1_000, {"image": png(0)}).record.parts["image"].path
    frames.close()
    frames_dir = root / "sessions" / session.id / "frames"
    (frames_dir / ".0000000001.image.png.tmp-abcdef").write_bytes(b"half")  # a put that crashed
    (frames_dir / "0000000002.image.png").write_bytes(png(2))  # renamed, row never committed
    (root / "sessions" / "ghost").mkdir()  # a session deleted from the store, not from the disk
    with TestClient(build_service_app(Settings(data_dir=root))) as c:
        report = service(c).recovery
        assert report is not None
        assert report.removed_temporary == [f"sessions/{session.id}/frames/.0000000001.image.png.tmp-abcdef"]
        assert report.removed_orphans == [f"sessions/{session.id}/frames/0000000002.image.png"]
        assert report.removed_session_dirs == ["sessions/ghost"] and report.missing == []
        text = c.get("/metrics").text
        for kind, n in (("temporary", 1), ("orphan", 1), ("session_dir", 1), ("missing", 0)):
            assert metric(text, f'slam_startup_recovery_files{{kind="{kind}"}}') == n
        assert c.get(f"/v1/sessions/{session.id}").json()["frames"] == 1
    assert [p.relative_to(root).as_posix() for p in frames_dir.iterdir()] == [kept]


def test_sessions_by_state_are_a_gauge(tmp_path: Path) -> None:
    with TestClient(build_service_app(Settings(data_dir=tmp_path / "data"))) as c:
        ids = [c.post("/v1/sessions", json=SETUP).json()["id"] for _ in range(3)]
        service(c).store.set_session_state(ids[0], "failed", owner=None)
        text = c.get("/metrics").text
        assert [metric(text, f'slam_sessions{{state="{s}"}}') for s in ("open", "closed", "failed")] == [
            2,
            0,
            1,
        ]


class Hooks:
    def __init__(self, state: ServiceState) -> None:
        self.opened_with = state.store.path
        self.calls: list[str] = []

    def session_created(self, session: SessionRecord) -> None:
        self.calls.append("created")

    def frame_committed(self, session_id: str, seq: int) -> None:
        self.calls.append("frame")

    def session_deleted(self, session_id: str) -> None:
        self.calls.append("deleted")

    def close(self) -> None:
        self.calls.append("close")


def test_the_hooks_are_built_on_the_open_store_and_closed_at_shutdown(tmp_path: Path) -> None:
    made: list[Hooks] = []

    def factory(state: ServiceState) -> Hooks:
        made.append(Hooks(state))
        return made[-1]

    with TestClient(build_service_app(Settings(data_dir=tmp_path / "data"), hooks_factory=factory)) as c:
        assert len(made) == 1 and made[0].opened_with == (tmp_path / "data" / "slam.db").resolve()
        assert service(c).hooks is made[0]
    assert made[0].calls == ["close"]


def test_a_failing_hooks_factory_fails_start_up(tmp_path: Path) -> None:
    def factory(state: ServiceState) -> Hooks:
        raise RuntimeError("no worker can start")

    app = build_service_app(Settings(data_dir=tmp_path / "data"), hooks_factory=factory)
    with pytest.raises(RuntimeError, match="no worker can start"), TestClient(app):
        pass
    assert app.state.service._frames is None  # the store was closed again


class CapacityReached(Exception):
    pass


def test_the_managers_errors_map_to_statuses(tmp_path: Path) -> None:
    class Full(Hooks):
        def session_created(self, session: SessionRecord) -> None:
            raise CapacityReached("all 2 live-session slots are taken; retry later")

    app = build_service_app(
        Settings(data_dir=tmp_path / "data"), hooks_factory=Full, status_for={CapacityReached: 503}
    )
    with TestClient(app) as c:
        r = c.post("/v1/sessions", json=SETUP)
        assert (
            r.status_code == 503 and r.json()["detail"] == "all 2 live-session slots are taken; retry later"
        )
        assert c.get("/v1/sessions").json()["sessions"] == []


def test_extra_routers_reach_the_state_through_the_dependency(tmp_path: Path) -> None:
    probe_router = APIRouter()  # one module-level router, mounted in two apps: each sees its own state

    @probe_router.get("/sessions/{session_id}/probe")
    def probe(session_id: str, state: State, caller: Caller) -> dict[str, Any]:
        return {"frames": state.store.frame_count(session_id), "root": str(state.settings.data_dir)}

    apps = [build_service_app(Settings(data_dir=tmp_path / d), routers=(probe_router,)) for d in "ab"]
    with TestClient(apps[0]) as a, TestClient(apps[1]) as b:
        sid = a.post("/v1/sessions", json=SETUP).json()["id"]
        assert a.get(f"/v1/sessions/{sid}/probe").json() == {"frames": 0, "root": str(tmp_path / "a")}
        assert b.get(f"/v1/sessions/{sid}/probe").json()["root"] == str(tmp_path / "b")
        assert b.get(f"/v1/sessions/{sid}").status_code == 404


# -------------------------------------------------------------------------------------- OpenAPI
def _refs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "$ref" and isinstance(v, str):
                yield v
            else:
                yield from _refs(v)
    elif isinstance(node, list):
        for v in node:
            yield from _refs(v)


def test_every_reference_of_the_openapi_document_resolves(tmp_path: Path) -> None:
    doc = build_service_app(Settings(data_dir=tmp_path / "data"), routers=SERVICE_ROUTERS).openapi()
    components = doc["components"]["schemas"]
    refs = set(_refs(doc))
    assert {
        "#/components/schemas/ImuBatch",
        "#/components/schemas/ImuSample",
        "#/components/schemas/GpsBatch",
    } <= refs
    for ref in refs:
        assert ref.startswith("#/components/schemas/") and ref.rsplit("/", 1)[1] in components, ref
    frame_body = doc["paths"]["/v1/sessions/{session_id}/frames/{seq}"]["put"]["requestBody"]["content"]
    assert frame_body["multipart/form-data"]["schema"]["required"] == ["image", "timestamp"]
    imu_body = doc["paths"]["/v1/sessions/{session_id}/imu"]["post"]["requestBody"]["content"]
    assert set(imu_body) == {"application/json"}  # the CSV form is its own operation
    csv_body = doc["paths"]["/v1/sessions/{session_id}/imu/csv"]["post"]["requestBody"]["content"]
    assert set(csv_body) == {"text/csv"}
    operation_ids = [op["operationId"] for path in doc["paths"].values() for op in path.values()]
    assert len(set(operation_ids)) == len(operation_ids) and "create_session" in operation_ids
    assert doc["components"]["securitySchemes"]["ApiKey"] == {
        "type": "apiKey",
        "in": "header",
        "name": "X-API-Key",
        "description": doc["components"]["securitySchemes"]["ApiKey"]["description"],
    }
    assert json.loads((REPO / "api" / "openapi.json").read_text()) == doc


def test_the_server_and_the_app_import_without_gtsam_or_opencv() -> None:
    code = (
        "import sys, api.service_app, slam_service.service.server; "
        "print(sorted(m for m in ('gtsam', 'cv2', 'pycolmap') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ------------------------------------------------------------------------------- the server itself
def test_binding_a_taken_port_is_one_clear_error() -> None:
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    port = taken.getsockname()[1]
    try:
        with pytest.raises(ServerError, match=f"cannot listen on 127.0.0.1:{port}"):
            bind_socket("127.0.0.1", port)
    finally:
        taken.close()


def test_an_unresolvable_host_is_one_clear_error() -> None:
    with pytest.raises(ServerError, match="cannot resolve"):
        bind_socket("no such host.invalid", 0)


def test_a_failed_start_up_is_a_server_error(tmp_path: Path) -> None:
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("x")
    app = build_service_app(Settings(data_dir=not_a_dir))
    with pytest.raises(ServerError, match="did not start"), ThreadedServer(app):
        pass


def test_end_to_end_over_a_real_socket(tmp_path: Path) -> None:
    root = tmp_path / "data"
    frames = {seq: png(seq) for seq in range(4)}
    with ThreadedServer(build_service_app(Settings(data_dir=root))) as server:
        assert server.url.startswith("http://127.0.0.1:")
        with httpx.Client(base_url=server.url, timeout=30.0) as http:
            assert http.get("/healthz").json()["status"] == "ok"
            assert http.get("/readyz").status_code == 200
            r = http.post("/v1/sessions", json=SETUP)
            assert r.status_code == 201
            sid = r.json()["id"]
            assert http.get(r.headers["location"]).json()["id"] == sid
            for seq, data in frames.items():
                ack = http.put(
                    f"/v1/sessions/{sid}/frames/{seq}",
                    files={"image": ("f.png", data, "image/png")},
                    data={"timestamp": f"{10 + seq / 20:.9f}"},
                )
                assert ack.status_code == 202, ack.text
                assert ack.json()["sha256"] == digest({"image": data})
            again = http.put(
                f"/v1/sessions/{sid}/frames/2",
                files={"image": ("f.png", frames[2], "image/png")},
                data={"timestamp": "10.1"},
            )
            assert again.status_code == 202 and again.json()["duplicate"] is True
            conflict = http.put(
                f"/v1/sessions/{sid}/frames/2",
                files={"image": ("f.png", frames[3], "image/png")},
                data={"timestamp": "10.1"},
            )
            assert conflict.status_code == 409 and conflict.headers["content-type"].startswith(PROBLEM_JSON)
            imu = [
                {"t": 10.0 + i * 0.005, "gyro": [0.0, 0.0, 0.1], "accel": [0.0, 0.0, 9.81]} for i in range(20)
            ]
            assert http.post(f"/v1/sessions/{sid}/imu", json=imu).json()["appended"] == 20
            csv = "".join(f"{10_200_000_000 + i * 5_000_000},0,0,0.1,0,0,9.81\n" for i in range(20))
            r = http.post(f"/v1/sessions/{sid}/imu", content=csv, headers={"content-type": "text/csv"})
            assert r.status_code == 202 and r.json()["appended"] == 20
            older = [{**imu[0], "t": 9.0}]
            assert http.post(f"/v1/sessions/{sid}/imu", json=older).status_code == 409  # older than stored
            odo = [{"t": 10.0 + i * 0.05, "v": 0.5, "omega": 0.0} for i in range(5)]
            assert http.post(f"/v1/sessions/{sid}/odometry", json=odo).status_code == 202
            gps = [{"t": 10.0, "p_w": [1.0, 2.0, 3.0], "sigma": 2.0}]
            assert http.post(f"/v1/sessions/{sid}/gps", json=gps).status_code == 202
            text = http.get("/metrics").text
            assert metric(text, 'slam_frames_acknowledged_total{result="created"}') == 4
            assert metric(text, 'slam_frames_acknowledged_total{result="duplicate"}') == 1
            assert metric(text, "slam_frame_bytes_acknowledged_total") == sum(map(len, frames.values()))
            assert metric(text, 'slam_samples_appended_total{stream="imu"}') == 40
    # A new server on the same data directory has every acknowledged frame.
    with (
        ThreadedServer(build_service_app(Settings(data_dir=root))) as server,
        httpx.Client(base_url=server.url) as http,
    ):
        assert http.get(f"/v1/sessions/{sid}").json()["frames"] == 4
        again = http.put(
            f"/v1/sessions/{sid}/frames/0",
            files={"image": ("f.png", frames[0], "image/png")},
            data={"timestamp": "10"},
        )
        assert again.status_code == 202 and again.json()["duplicate"] is True


def test_a_real_rgbd_sequence_over_a_real_socket(tmp_path: Path, shared_data: Path) -> None:
    seq_dir = shared_data / "tum_7scenes_a"
    cal = yaml.safe_load((seq_dir / "camera.yaml").read_text())
    setup = {
        "sensor": "rgbd",
        "cameras": [
            {
                "model": "pinhole",
                "width": cal["width"],
                "height": cal["height"],
                "intrinsics": {k: cal[k] for k in ("fu", "fv", "cu", "cv")},
            }
        ],
        "depth": {"scale": cal["depth_scale"], "invalid": cal["depth_invalid"]},
    }

    def listing(name: str) -> list[tuple[str, str]]:
        rows = [
            line.split() for line in (seq_dir / name).read_text().splitlines() if not line.startswith("#")
        ]
        return [(r[0], r[1]) for r in rows[:8]]

    with ThreadedServer(build_service_app(Settings(data_dir=tmp_path / "data"))) as server:
        with httpx.Client(base_url=server.url, timeout=30.0) as http:
            sid = http.post("/v1/sessions", json=setup).json()["id"]
            for seq, ((t, rgb), (_, depth)) in enumerate(
                zip(listing("rgb.txt"), listing("depth.txt"), strict=True)
            ):
                parts = {"image": (seq_dir / rgb).read_bytes(), "depth": (seq_dir / depth).read_bytes()}
                r = http.put(
                    f"/v1/sessions/{sid}/frames/{seq}",
                    files={k: (k, v, "application/octet-stream") for k, v in parts.items()},
                    data={"timestamp": t},
                )
                assert r.status_code == 202, r.text
                assert r.json()["sha256"] == digest(parts)
            assert http.get(f"/v1/sessions/{sid}").json()["frames"] == 8


def test_serve_runs_until_sigterm_and_keeps_what_it_acknowledged(tmp_path: Path) -> None:
    root = tmp_path / "data"
    script = (
        "import sys; from pathlib import Path\n"
        "from api.service_app import build_service_app\n"
        "from api.settings import Settings\n"
        "from slam_service.service.server import serve\n"
        f"settings = Settings(data_dir=Path({str(root)!r}), port=0)\n"
        "serve(settings, build_service_app(settings), log_level='warning', on_ready=lambda url: print(url, flush=True))\n"
        "print('stopped', flush=True)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    lines: queue.Queue[str] = queue.Queue()
    assert proc.stdout is not None
    stdout = proc.stdout

    def read_lines() -> None:
        for line in stdout:
            lines.put(line.strip())

    reader = threading.Thread(target=read_lines, daemon=True)
    reader.start()
    try:
        url = lines.get(timeout=60)
        assert url.startswith("http://127.0.0.1:"), url
        with httpx.Client(base_url=url, timeout=30.0) as http:
            assert http.get("/healthz").status_code == 200
            sid = http.post("/v1/sessions", json=SETUP).json()["id"]
            ack = http.put(
                f"/v1/sessions/{sid}/frames/0",
                files={"image": ("f.png", png(0), "image/png")},
                data={"timestamp": "1"},
            )
            assert ack.status_code == 202
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, proc.stderr.read() if proc.stderr else ""
        assert lines.get(timeout=10) == "stopped"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    frames = FrameStore.open(root)
    try:
        assert frames.read_frame(sid, 0).parts == {"image": png(0)}
    finally:
        frames.close()


def test_the_session_manager_plugs_in_as_the_hooks(tmp_path: Path, shared_data: Path) -> None:
    """slam_service.service.sessions.SessionManager as the hooks: creating a session opens its worker,
    acknowledged frames reach the pipeline, deleting the session stops it."""
    from slam_service.service.sessions import SessionManager

    seq_dir = shared_data / "tum_7scenes_a"
    setup = {
        "sensor": "rgbd",
        "cameras": [
            {
                "model": "pinhole",
                "width": 640,
                "height": 480,
                "intrinsics": {"fu": 585.0, "fv": 585.0, "cu": 320.0, "cv": 240.0},
            }
        ],
        "depth": {"scale": 1000.0, "invalid": [0, 65535]},
    }
    app = build_service_app(
        Settings(data_dir=tmp_path / "data"),
        hooks_factory=lambda state: SessionManager(state.frames, max_live=1),
    )
    with TestClient(app) as c:
        manager = service(c).hooks
        assert isinstance(manager, SessionManager)
        sid = c.post("/v1/sessions", json=setup).json()["id"]
        assert manager.live_sessions() == [sid]
        for i in range(6):
            parts = {
                "image": (seq_dir / f"rgb/{i:06d}.jpg").read_bytes(),
                "depth": (seq_dir / f"depth/{i:06d}.png").read_bytes(),
            }
            r = c.put(
                f"/v1/sessions/{sid}/frames/{i}",
                files={k: (k, v) for k, v in parts.items()},
                data={"timestamp": f"{i / 30:.6f}"},
            )
            assert r.status_code == 202, r.text
        status = manager.wait_processed(sid, 5, timeout=120)
        assert (status.last_processed_seq, status.frames_processed, status.frames_failed) == (5, 6, 0)
        assert manager.estimate(sid).state in ("ok", "weak")
        assert c.delete(f"/v1/sessions/{sid}").status_code == 204
        assert manager.live_sessions() == []
