"""api.routes_uploads with TestClient: POST /v1/uploads (202 + Location + the operation, idempotency keys,
413 over the upload limit with and without Content-Length, 415, 400 and every 422 known before accepting),
GET /v1/operations/{id} and :cancel (scoped to the caller's key), 503 without a session manager, a bad
archive failing its operation, the acknowledged-frames counter, resume across an app restart, and the
import chain without gtsam / OpenCV.

The session manager runs over an in-process fake engine (the real pipeline through the service is tested
in tests/test_client.py). Oracles: the archives (zipfile), the store, the OpenAPI schema models.
"""

from __future__ import annotations

import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_JSON
from api.routes_uploads import uploads_router
from api.schemas import Operation, Problem
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.files import FrameStore
from slam_service.service.finish import request_finish
from slam_service.service.operations import OperationRunner
from slam_service.service.session_errors import CapacityError
from slam_service.service.sessions import SessionManager
from slam_service.service.store import ANY_OWNER
from tests.support.fake_engine import FakeEngine, Gate

REPO = Path(__file__).resolve().parents[2]
W, H = 32, 24
CAMERA_YAML = f"model: pinhole\nwidth: {W}\nheight: {H}\nfu: 30.0\nfv: 30.0\ncu: 15.5\ncv: 11.5\n"


def png(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (H, W), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def tum_zip(dest: Path, n: int, *, camera: bool = True, extra: Mapping[str, bytes] | None = None) -> Path:
    """A mono TUM sequence of ``n`` frames in one top-level folder."""
    with zipfile.ZipFile(dest, "w") as z:
        lines = ["# rgb"]
        for i in range(n):
            z.writestr(f"seq/rgb/{i:03d}.png", png(i))
            lines.append(f"{i / 10:.6f} rgb/{i:03d}.png")
        z.writestr("seq/rgb.txt", "\n".join(lines) + "\n")
        if camera:
            z.writestr("seq/camera.yaml", CAMERA_YAML)
        for name, data in (extra or {}).items():
            z.writestr(name, data)
    return dest


def make_app(root: Path, gate: Gate | None = None, *, manager: bool = True, **settings: Any) -> Any:
    g = gate or Gate()

    def hooks(state: ServiceState) -> SessionManager:
        return SessionManager(state.frames, engine_factory=lambda: FakeEngine(state.frames, g), max_live=2)

    return build_service_app(
        Settings(data_dir=root, **settings),
        routers=[uploads_router],
        hooks_factory=hooks if manager else None,
        status_for={CapacityError: 503},
    )


def state_of(c: TestClient) -> ServiceState:
    s: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return s


def upload(c: TestClient, archive: bytes, sensor: str | None = "mono", **kw: Any) -> Any:
    data = {} if sensor is None else {"sensor": sensor}
    data.update(kw.pop("data", {}))
    files = {"archive": ("seq.zip", archive, "application/zip"), **kw.pop("files", {})}
    return c.post("/v1/uploads", files=files, data=data, **kw)


def wait_done(c: TestClient, location: str, timeout_s: float = 30.0, key: str | None = None) -> Operation:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r = c.get(location, headers={"X-API-Key": key} if key else {})
        assert r.status_code == 200, r.text
        op = Operation.model_validate(r.json())
        if op.done:
            return op
        time.sleep(0.02)
    raise AssertionError(f"{location} not done within {timeout_s} s")


def problem(r: Any, status: int) -> Problem:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    return Problem.model_validate(r.json())


def uploads_left(c: TestClient) -> list[str]:
    d = state_of(c).settings.data_dir / "uploads"
    return sorted(p.name for p in d.iterdir()) if d.is_dir() else []


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(make_app(tmp_path / "data")) as c:
        yield c


# --------------------------------------------------------------------------------------- happy path
def test_an_upload_is_accepted_and_its_operation_makes_an_ordinary_session(
    tmp_path: Path, client: TestClient
) -> None:
    archive = tum_zip(tmp_path / "seq.zip", 5).read_bytes()
    r = upload(client, archive)
    assert r.status_code == 202, r.text
    op = Operation.model_validate(r.json())
    assert r.headers["location"] == f"/v1/operations/{op.id}"
    assert (op.done, op.metadata.state, op.metadata.stage, op.metadata.sensor) == (
        False,
        "pending",
        "queued",
        "mono",
    )
    done = wait_done(client, r.headers["location"])
    assert done.metadata.state == "succeeded" and done.error is None and done.response is not None
    assert (done.metadata.stage, done.metadata.frames_total, done.metadata.frames_done) == ("finished", 5, 5)
    assert done.metadata.format == "tum" and done.metadata.update_time >= done.metadata.create_time
    sid = done.response.session_id
    assert done.metadata.session_id == sid
    session = client.get(f"/v1/sessions/{sid}").json()
    assert (session["frames"], session["state"], session["setup"]["name"]) == (
        5,
        "closed",
        "seq",
    )  # the upload finished it
    with zipfile.ZipFile(tmp_path / "seq.zip") as z:
        stored = state_of(client).frames.read_frame(sid, 3).parts
        assert stored == {"image": z.read("seq/rgb/003.png")}
    metrics = client.get("/metrics").text
    assert 'slam_frames_acknowledged_total{result="created"} 5' in metrics
    assert uploads_left(client) == []


def test_the_openapi_document_has_the_routes() -> None:
    doc = make_app(Path("unused")).openapi()
    post = doc["paths"]["/v1/uploads"]["post"]
    assert "202" in post["responses"] and "413" in post["responses"]
    assert post["requestBody"]["content"]["multipart/form-data"]["schema"]["required"] == [
        "archive",
        "sensor",
    ]
    assert {p["name"] for p in post["parameters"]} == {"Idempotency-Key"}
    assert "get" in doc["paths"]["/v1/operations/{operation_id}"]
    assert "post" in doc["paths"]["/v1/operations/{operation_id}:cancel"]


# ------------------------------------------------------------------------------------- idempotency
def test_idempotency_keys_return_the_same_operation(tmp_path: Path, client: TestClient) -> None:
    archive = tum_zip(tmp_path / "seq.zip", 2).read_bytes()
    first = upload(client, archive, headers={"Idempotency-Key": "abc-1"})
    again = upload(client, archive, headers={"Idempotency-Key": "abc-1"})
    assert first.status_code == again.status_code == 202
    assert first.json()["name"] == again.json()["name"]
    assert again.headers["location"] == first.headers["location"]
    wait_done(client, first.headers["location"])
    later = upload(client, archive, headers={"Idempotency-Key": "abc-1"})  # also once it is done
    assert later.json()["name"] == first.json()["name"] and later.json()["done"] is True
    p = problem(upload(client, archive, sensor="rgbd", headers={"Idempotency-Key": "abc-1"}), 409)
    assert "already used for a different request" in p.detail
    other = upload(client, archive, headers={"Idempotency-Key": "abc-2"})
    assert other.json()["name"] != first.json()["name"]
    assert len(state_of(client).store.list_operations(owner=ANY_OWNER)) == 2
    p = problem(upload(client, archive, headers={"Idempotency-Key": "has space"}), 422)
    assert p.errors is not None and p.errors[0].loc == ["header", "Idempotency-Key"]


# ------------------------------------------------------------------------------------ limits, errors
def test_an_upload_over_the_limit_is_413_and_leaves_nothing(tmp_path: Path) -> None:
    big = tum_zip(tmp_path / "big.zip", 2, extra={"seq/pad.bin": np.random.default_rng(0).bytes(80_000)})
    app = make_app(tmp_path / "data", max_body_bytes=1024, max_upload_bytes=64 * 1024)
    with TestClient(app) as c:
        p = problem(upload(c, big.read_bytes()), 413)
        assert p.model_extra is not None and p.model_extra["limit_bytes"] == 64 * 1024
        body = big.read_bytes()
        boundary = "b0undary"
        chunks = [
            f'--{boundary}\r\nContent-Disposition: form-data; name="sensor"\r\n\r\nmono\r\n'.encode(),
            f'--{boundary}\r\nContent-Disposition: form-data; name="archive"; filename="a.zip"\r\n\r\n'.encode(),
            *(body[i : i + 8192] for i in range(0, len(body), 8192)),
            f"\r\n--{boundary}--\r\n".encode(),
        ]
        r = c.post(
            "/v1/uploads",
            content=iter(chunks),  # no Content-Length: chunked
            headers={"content-type": f"multipart/form-data; boundary={boundary}"},
        )
        problem(r, 413)
        assert uploads_left(c) == [] and state_of(c).store.list_operations(owner=ANY_OWNER) == []
        # under the limit (and over max_body_bytes, the limit of the other routes) it is accepted
        small = tum_zip(tmp_path / "small.zip", 2).read_bytes()
        assert len(small) > 1024
        assert upload(c, small).status_code == 202


def test_not_multipart_is_415_and_a_malformed_body_400(client: TestClient) -> None:
    problem(client.post("/v1/uploads", json={"sensor": "mono"}), 415)
    p = problem(
        client.post("/v1/uploads", content=b"x", headers={"content-type": "multipart/form-data"}), 400
    )
    assert "boundary" in p.detail
    bad = client.post(
        "/v1/uploads", content=b"garbage", headers={"content-type": "multipart/form-data; boundary=abc"}
    )
    assert "malformed" in problem(bad, 400).detail
    truncated = b'--abc\r\nContent-Disposition: form-data; name="sensor"\r\n\r\nmono'
    r = client.post(
        "/v1/uploads", content=truncated, headers={"content-type": "multipart/form-data; boundary=abc"}
    )
    assert "closing boundary" in problem(r, 400).detail
    assert uploads_left(client) == []


@pytest.mark.parametrize(
    ("case", "loc", "says"),
    [
        ("no archive", "archive", "required"),
        ("no sensor", "sensor", "required"),
        ("bad sensor", "sensor", "mono"),
        ("bad format", "format", "euroc"),
        ("unknown part", "extra", "unknown part"),
        ("duplicate part", "sensor", "more than once"),
        ("not an archive", "archive", "not a zip, tar or tar.gz"),
        ("bzip2", "archive", "bzip2"),
        ("empty archive", "archive", "empty"),
        ("bad camera", "camera", "camera.yaml:4"),
        ("camera not text", "camera", "not UTF-8"),
        ("sensor too long", "sensor", "larger than 64 bytes"),
    ],
)
def test_what_is_known_before_accepting_is_a_422(
    tmp_path: Path, client: TestClient, case: str, loc: str, says: str
) -> None:
    archive = tum_zip(tmp_path / "seq.zip", 2).read_bytes()
    zip_part = ("archive", ("seq.zip", archive, "application/zip"))
    table: dict[str, list[tuple[str, Any]]] = {
        "no archive": [("sensor", (None, "mono"))],
        "no sensor": [zip_part],
        "bad sensor": [zip_part, ("sensor", (None, "lidar"))],
        "bad format": [zip_part, ("sensor", (None, "mono")), ("format", (None, "rosbag"))],
        "unknown part": [zip_part, ("sensor", (None, "mono")), ("extra", (None, "1"))],
        "duplicate part": [zip_part, ("sensor", (None, "mono")), ("sensor", (None, "rgbd"))],
        "not an archive": [
            ("archive", ("seq.zip", b"hello, this is text", "application/zip")),
            ("sensor", (None, "mono")),
        ],
        "bzip2": [
            ("archive", ("s.tar.bz2", b"BZh91AY&SY" + bytes(600), "application/x-bzip2")),
            ("sensor", (None, "mono")),
        ],
        "empty archive": [("archive", ("seq.zip", b"", "application/zip")), ("sensor", (None, "mono"))],
        "bad camera": [
            zip_part,
            ("sensor", (None, "mono")),
            ("camera", ("camera.yaml", CAMERA_YAML.replace("fu: 30.0", "fu: -3"), "text/yaml")),
        ],
        "camera not text": [
            zip_part,
            ("sensor", (None, "mono")),
            ("camera", ("camera.yaml", b"\xff\xfe\x00", "text/yaml")),
        ],
        "sensor too long": [zip_part, ("sensor", (None, "m" * 65))],
    }
    r = client.post("/v1/uploads", files=table[case])
    p = problem(r, 422)
    assert p.errors is not None and any(e.loc[:2] == ["body", loc] for e in p.errors), p
    assert says in p.detail or any(says in e.msg for e in p.errors), p
    assert uploads_left(client) == [] and state_of(client).store.list_operations(owner=ANY_OWNER) == []


def test_a_bad_archive_fails_its_operation_with_the_reason(tmp_path: Path, client: TestClient) -> None:
    evil = tum_zip(tmp_path / "evil.zip", 2, extra={"seq/../../escape.txt": b"x"}).read_bytes()
    r = upload(client, evil)
    assert r.status_code == 202
    done = wait_done(client, r.headers["location"])
    assert done.metadata.state == "failed" and done.error is not None and done.response is None
    assert done.error.code == 3 and "path traversal" in done.error.message
    assert done.metadata.stage == "unpacking"
    nocal = tum_zip(tmp_path / "nocal.zip", 2, camera=False).read_bytes()
    done = wait_done(client, upload(client, nocal).headers["location"])
    assert done.error is not None and "no calibration" in done.error.message
    # with the camera part it goes through
    r = upload(client, nocal, files={"camera": ("camera.yaml", CAMERA_YAML, "text/yaml")})
    assert wait_done(client, r.headers["location"]).metadata.state == "succeeded"
    # a frame that does not match the calibration (the same header check as PUT frames)
    wrong = CAMERA_YAML.replace(f"width: {W}", "width: 40").replace("cu: 15.5", "cu: 19.5")
    r = upload(client, nocal, files={"camera": ("camera.yaml", wrong, "text/yaml")})
    done = wait_done(client, r.headers["location"])
    assert done.error is not None and done.error.message.startswith("frame 0 (seq.zip/seq/rgb/000.png)")
    assert "32x24 but cameras[0] of the session is 40x24" in done.error.message


# ------------------------------------------------------------------------------------- operations
def test_operations_are_scoped_to_the_callers_key(tmp_path: Path, client: TestClient) -> None:
    archive = tum_zip(tmp_path / "seq.zip", 2).read_bytes()
    open_mode = upload(client, archive).headers["location"]
    ring = state_of(client).keyring
    a, b = ring.create("a").plaintext, ring.create("b").plaintext
    assert problem(client.get(open_mode), 401)
    r = upload(client, archive, headers={"X-API-Key": a})
    mine = r.headers["location"]
    assert client.get(mine, headers={"X-API-Key": a}).status_code == 200
    problem(client.get(mine, headers={"X-API-Key": b}), 404)
    problem(client.post(f"{mine}:cancel", headers={"X-API-Key": b}), 404)
    problem(client.get("/v1/operations/nope", headers={"X-API-Key": a}), 404)
    problem(client.get("/v1/operations/bad id!", headers={"X-API-Key": a}), 422)
    done = wait_done(client, mine, key=a)
    assert done.response is not None
    sid = done.response.session_id
    assert client.get(f"/v1/sessions/{sid}", headers={"X-API-Key": a}).status_code == 200
    problem(client.get(f"/v1/sessions/{sid}", headers={"X-API-Key": b}), 404)


def test_cancel_stops_a_running_upload(tmp_path: Path) -> None:
    gate = Gate(at=2)
    with TestClient(make_app(tmp_path / "data", gate)) as c:
        r = upload(c, tum_zip(tmp_path / "seq.zip", 6).read_bytes())
        assert gate.reached.wait(30)
        mid = Operation.model_validate(c.post(f"{r.headers['location']}:cancel").json())
        assert mid.metadata.cancel_requested and not mid.done and mid.metadata.stage == "tracking"
        gate.release.set()
        done = wait_done(c, r.headers["location"])
        assert done.metadata.state == "cancelled" and done.error is not None and done.error.code == 1
        assert done.response is None and done.metadata.frames_total == 6
        again = c.post(f"{r.headers['location']}:cancel")
        assert again.status_code == 200 and again.json()["metadata"]["state"] == "cancelled"


def test_an_app_restart_resumes_the_upload(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "data"
    gate = Gate(at=3)
    archive = tum_zip(tmp_path / "seq.zip", 7).read_bytes()
    shutdown = OperationRunner.shutdown

    def stop_then_release(runner: OperationRunner, timeout_s: float = 60.0) -> None:
        runner._stop.set()  # the app's shutdown asked the runner to stop: only now does the held frame end
        gate.release.set()
        shutdown(runner, timeout_s)

    monkeypatch.setattr(OperationRunner, "shutdown", stop_then_release)
    with TestClient(make_app(root, gate)) as c:
        location = upload(c, archive).headers["location"]
        assert gate.reached.wait(30)
    frames = FrameStore.open(root)
    op_id = location.rsplit("/", 1)[1]
    try:  # the app stopped mid-batch: the operation is unfinished, its frames up to the gate stored
        assert frames.store.get_operation(op_id, owner=ANY_OWNER).state == "running"
        assert frames.store.frame_count(op_id) == 4
    finally:
        frames.close()
    with TestClient(make_app(root)) as c:
        done = wait_done(c, location)
        assert done.metadata.state == "succeeded", done
        assert c.get(f"/v1/sessions/{done.response.session_id}").json()["frames"] == 7  # type: ignore[union-attr]


def test_without_a_session_manager_uploads_are_503(tmp_path: Path) -> None:
    with TestClient(make_app(tmp_path / "data", manager=False)) as c:
        p = problem(upload(c, tum_zip(tmp_path / "seq.zip", 1).read_bytes()), 503)
        assert "session manager" in p.detail
        problem(c.get("/v1/operations/abc"), 404)
        assert uploads_left(c) == []


def test_the_routes_import_neither_gtsam_nor_opencv() -> None:
    code = (
        "import sys, api.routes_uploads, slam_service.service.operations, slam_service.client, "
        "slam_service.upload; print(sorted(m for m in ('gtsam', 'cv2') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_finish_operation_is_read_here_and_cannot_be_cancelled(client: TestClient) -> None:
    """``POST /v1/sessions/{id}:finish`` makes operations of kind finish (api.routes_finish, not mounted
    here): made in the store, never queued, it stays pending, as one the server has not reached yet."""
    store = state_of(client).store
    store.create_session("mono", {"sensor": "mono"}, owner_key_id=None, session_id="s1")
    op, _ = request_finish(store, "s1", owner=None)
    r = client.get(f"/v1/operations/{op.id}")
    assert r.status_code == 200, r.text
    got = Operation.model_validate(r.json())
    assert (got.metadata.kind, got.metadata.stage, got.metadata.session_id) == ("finish", "queued", "s1")
    assert not got.done and got.metadata.sensor == "mono" and got.metadata.frames_total == 0
    body = problem(client.post(f"/v1/operations/{op.id}:cancel"), 409)
    assert body.type.endswith("/not-cancellable") and "cannot be cancelled" in body.detail
    assert not store.get_operation(op.id, owner=None).cancel_requested
