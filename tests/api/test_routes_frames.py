"""PUT /v1/sessions/{id}/frames/{seq} with TestClient: durable acknowledgement (read back through a second
Store connection and compared with the bytes sent; content digest recomputed from its documented framing
with hashlib), idempotent re-sends, 409 conflicts and every 4xx path (the image checks themselves:
tests/io/test_image_check.py)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_JSON
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.files import FrameStore
from slam_service.service.store import SessionRecord
from tests.support.images import H, W, crafted_jpeg, crafted_png, jpeg, png

RNG = np.random.default_rng(7)


def camera(**kw: Any) -> dict[str, Any]:
    cam: dict[str, Any] = {
        "model": "pinhole",
        "width": W,
        "height": H,
        "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
    }
    cam.update(kw)
    return cam


RIGHT_T = [[1.0, 0, 0, 0.1], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
SETUPS: dict[str, dict[str, Any]] = {
    "mono": {"sensor": "mono", "cameras": [camera()]},
    "stereo": {"sensor": "stereo", "cameras": [camera(), camera(T_b_c=RIGHT_T)]},
    "rgbd": {"sensor": "rgbd", "cameras": [camera()], "depth": {"scale": 5000.0}},
}


def frame_digest(parts: dict[str, bytes]) -> str:
    """files.content_sha256 from its docstring: name NUL len (8 bytes, big endian) bytes, by name."""
    h = hashlib.sha256()
    for name in sorted(parts):
        h.update(name.encode() + b"\0" + len(parts[name]).to_bytes(8, "big") + parts[name])
    return h.hexdigest()


class RecordingHooks:
    def __init__(self, fail_frames: bool = False) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.fail_frames = fail_frames

    def session_created(self, session: SessionRecord) -> None:
        self.calls.append(("created", session.id))

    def frame_committed(self, session_id: str, seq: int) -> None:
        self.calls.append(("frame", (session_id, seq)))
        if self.fail_frames:
            raise RuntimeError("worker is gone")

    def session_deleted(self, session_id: str) -> None:
        self.calls.append(("deleted", session_id))

    def close(self) -> None:
        self.calls.append(("close", None))


def make_client(tmp_path: Path, hooks: RecordingHooks | None = None, **kw: Any) -> TestClient:
    factory = None if hooks is None else (lambda _state: hooks)
    app = build_service_app(Settings(data_dir=tmp_path / "data", **kw), hooks_factory=factory)
    return TestClient(app)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with make_client(tmp_path) as c:
        yield c


def new_session(c: TestClient, sensor: str = "mono") -> str:
    r = c.post("/v1/sessions", json=SETUPS[sensor])
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def put(c: TestClient, sid: str, seq: int, files: dict[str, bytes], timestamp: str | None = None) -> Any:
    """PUT a frame; its timestamp defaults to ``seq + 1.5`` s (a live frame's stamp increases with seq)."""
    data = {"timestamp": f"{seq + 1.5}" if timestamp is None else timestamp}
    return c.put(
        f"/v1/sessions/{sid}/frames/{seq}",
        files={k: (f"{k}.bin", v, "application/octet-stream") for k, v in files.items()},
        data=data,
    )


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"]
    return body


def parts_for(sensor: str, seed: int = 0) -> dict[str, bytes]:
    parts = {"image": png(seed=seed)}
    if sensor == "stereo":
        parts["right"] = png(seed=seed + 1000)
    if sensor == "rgbd":
        parts["depth"] = png(dtype=np.uint16, seed=seed + 2000)
    return parts


# ---------------------------------------------------------------------------------- happy paths
@pytest.mark.parametrize("sensor", ["mono", "stereo", "rgbd"])
def test_a_frame_is_acknowledged_durable_and_read_back_byte_for_byte(tmp_path: Path, sensor: str) -> None:
    with make_client(tmp_path) as c:
        sid = new_session(c, sensor)
        parts = parts_for(sensor)
        r = put(c, sid, 3, parts, "1403636579.758555392")
        assert r.status_code == 202, r.text
        ack = r.json()
        assert ack["duplicate"] is False and ack["seq"] == 3 and ack["session_id"] == sid
        assert ack["t_ns"] == int(Decimal("1403636579.758555392") * 10**9)
        assert ack["parts"] == {k: len(v) for k, v in parts.items()}
        assert ack["sha256"] == frame_digest(parts)
        assert c.get(f"/v1/sessions/{sid}").json()["frames"] == 1
    # A second, independent connection to the data directory sees the committed row and the bytes.
    other = FrameStore.open(tmp_path / "data")
    try:
        stored = other.read_frame(sid, 3, verify=True)
        assert stored.parts == parts
        assert stored.record.t_ns == ack["t_ns"]
        for name, part in stored.record.parts.items():
            blob = (tmp_path / "data" / part.path).read_bytes()  # the session's segment: the part's span
            assert blob[part.offset : part.offset + part.size] == parts[name]
    finally:
        other.close()


def test_jpeg_frames_are_accepted(client: TestClient) -> None:
    sid = new_session(client)
    r = put(client, sid, 0, {"image": jpeg(progressive=True)})
    assert r.status_code == 202, r.text


def test_the_same_frame_again_is_a_duplicate_without_effect(client: TestClient) -> None:
    sid = new_session(client, "stereo")
    parts = parts_for("stereo")
    first = put(client, sid, 0, parts)
    again = put(client, sid, 0, parts)
    assert first.status_code == again.status_code == 202
    assert again.json() == {**first.json(), "duplicate": True}
    assert client.get(f"/v1/sessions/{sid}").json()["frames"] == 1
    metrics = client.get("/metrics").text
    assert 'slam_frames_acknowledged_total{result="created"} 1' in metrics
    assert 'slam_frames_acknowledged_total{result="duplicate"} 1' in metrics
    assert f"slam_frame_bytes_acknowledged_total {sum(map(len, parts.values()))}" in metrics


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"image": png(seed=99)}, "sha256"),
        ({"timestamp": "2.5"}, "t_ns"),
    ],
)
def test_other_content_for_a_taken_seq_is_a_conflict(
    client: TestClient, change: dict[str, Any], needle: str
) -> None:
    sid = new_session(client)
    parts = parts_for("mono")
    assert put(client, sid, 5, parts).status_code == 202
    timestamp = change.pop("timestamp", None)
    body = problem(put(client, sid, 5, {**parts, **change}, timestamp), 409)
    assert needle in body["detail"] and "seq 5" in body["detail"]
    # The stored frame is unchanged.
    again = put(client, sid, 5, parts)
    assert again.status_code == 202 and again.json()["duplicate"] is True


def test_a_new_frame_below_the_latest_seq_is_a_409_naming_both(tmp_path: Path) -> None:
    hooks = RecordingHooks()
    with make_client(tmp_path, hooks) as c:
        sid = new_session(c)
        for seq in (0, 1, 5):  # gaps are fine
            assert put(c, sid, seq, {"image": png(seed=seq)}).status_code == 202
        body = problem(put(c, sid, 3, {"image": png(seed=3)}), 409)
        assert body["type"].endswith("/frame-out-of-order")
        assert (body["seq"], body["latest_seq"]) == (3, 5)
        assert "seq 3" in body["detail"] and "after seq 5" in body["detail"]
        assert "increasing seq order" in body["detail"]
        # nothing stored, nothing told to the manager; re-sends of stored seqs stay idempotent
        assert c.get(f"/v1/sessions/{sid}").json()["frames"] == 3
        again = put(c, sid, 1, {"image": png(seed=1)})
        assert again.status_code == 202 and again.json()["duplicate"] is True
        assert problem(put(c, sid, 1, {"image": png(seed=9)}), 409)["type"] == "about:blank"
        assert put(c, sid, 6, {"image": png(seed=6)}).status_code == 202
    other = FrameStore.open(tmp_path / "data")
    try:
        assert [r.seq for r in other.store.list_frames(sid)] == [0, 1, 5, 6]
    finally:
        other.close()
    assert [x[1][1] for x in hooks.calls if x[0] == "frame"] == [0, 1, 5, 6]


def test_an_ack_says_where_its_time_went(client: TestClient) -> None:
    sid = new_session(client, "rgbd")
    r = put(client, sid, 0, parts_for("rgbd"))
    assert r.status_code == 202
    entries = {}
    for item in r.headers["server-timing"].split(","):
        name, dur = item.strip().split(";dur=")
        entries[name] = float(dur)
    steps = ("store.prepare", "store.queue", "store.write", "store.lock", "store.commit")
    assert {"session", "form", "check", "store", *steps, "store.cpu", "app"} <= set(entries)
    assert all(v >= 0 for v in entries.values())
    phases = sum(entries[k] for k in ("session", "form", "check", "store"))
    assert phases <= entries["app"] + 0.05  # the phases partition the handler (rounded to 0.01 ms)
    # the hand-over runs in the storing thread, after put_frame: inside the store phase
    assert sum(entries[k] for k in steps) + entries["handoff"] <= entries["store"] + 0.05
    dup = put(client, sid, 0, parts_for("rgbd"))  # a duplicate writes nothing: no store steps
    assert "store.write" not in dup.headers["server-timing"]


# ---------------------------------------------------------------------------------- error paths
BAD_FORMS: list[tuple[str, dict[str, Any], str | None, str, str]] = [
    # sensor, parts (bytes or "field:" text), timestamp, loc, needle in the message
    ("mono", {}, "1", "image", "required for a mono session"),
    ("stereo", {"image": png()}, "1", "right", "required for a stereo session"),
    ("rgbd", {"image": png()}, "1", "depth", "required for a rgbd session"),
    ("mono", {"image": png(), "depth": png(dtype=np.uint16)}, "1", "depth", "not for a mono session"),
    ("stereo", {"image": png(), "right": png(), "depth": png()}, "1", "depth", "not for a stereo session"),
    ("rgbd", {"image": png(), "depth": png(dtype=np.uint16), "right": png()}, "1", "right", "not for a rgbd"),
    ("mono", {"image": png(), "left": png()}, "1", "left", "unknown part 'left'"),
    ("mono", {"image": "field:not a file"}, "1", "image", "must be a file"),
    ("mono", {"image": png(), "timestamp": png()}, None, "timestamp", "plain form field"),
    ("mono", {"image": png()}, None, "timestamp", "is required"),
    ("mono", {"image": png()}, "-1", "timestamp", "non-negative decimal"),
    ("mono", {"image": png()}, "abc", "timestamp", "non-negative decimal"),
    ("mono", {"image": png()}, "1e400", "timestamp", "int64"),
    ("mono", {"image": b""}, "1", "image", "is empty"),
    ("mono", {"image": b"GIF89a not ours"}, "1", "image", "not a PNG or JPEG"),
    ("mono", {"image": png()[:20]}, "1", "image", "truncated"),
    ("mono", {"image": png(h=24, w=32)}, "1", "image", "is 32x24 but cameras[0] of the session is 64x48"),
    ("stereo", {"image": png(), "right": png(h=48, w=60)}, "1", "right", "cameras[1]"),
    ("rgbd", {"image": png(), "depth": png()}, "1", "depth", "16-bit single-channel PNG, got a 8-bit"),
    ("rgbd", {"image": png(), "depth": png(channels=3, dtype=np.uint16)}, "1", "depth", "3-channel"),
    ("rgbd", {"image": png(), "depth": jpeg(channels=1)}, "1", "depth", "JPEG"),
]


def multipart(items: list[tuple[str, bytes | str]]) -> tuple[bytes, str]:
    """A multipart/form-data body by hand: bytes values are file parts, str values plain fields."""
    boundary = "slam-test-boundary-7f3a"
    out = b""
    for name, value in items:
        if isinstance(value, bytes):
            head = f'Content-Disposition: form-data; name="{name}"; filename="{name}.png"\r\nContent-Type: image/png'
            payload = value
        else:
            head = f'Content-Disposition: form-data; name="{name}"'
            payload = value.encode()
        out += f"--{boundary}\r\n{head}\r\n\r\n".encode() + payload + b"\r\n"
    return out + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


@pytest.mark.parametrize(("sensor", "parts", "timestamp", "loc", "needle"), BAD_FORMS)
def test_a_bad_form_is_a_422_naming_the_part(
    client: TestClient, sensor: str, parts: dict[str, Any], timestamp: str | None, loc: str, needle: str
) -> None:
    sid = new_session(client, sensor)
    items: list[tuple[str, bytes | str]] = [
        (k, v.removeprefix("field:") if isinstance(v, str) else v) for k, v in parts.items()
    ]
    if timestamp is not None:
        items.append(("timestamp", timestamp))
    body_bytes, content_type = multipart(items)
    r = client.put(f"/v1/sessions/{sid}/frames/0", content=body_bytes, headers={"content-type": content_type})
    body = problem(r, 422)
    matching = [e for e in body["errors"] if e["loc"] == ["body", loc]]
    assert matching, body
    assert any(needle in e["msg"] for e in matching), body
    assert client.get(f"/v1/sessions/{sid}").json()["frames"] == 0


def test_a_part_given_twice_is_a_422(client: TestClient) -> None:
    sid = new_session(client)
    files = [("image", ("a.png", png(), "image/png")), ("image", ("b.png", png(seed=1), "image/png"))]
    body = problem(client.put(f"/v1/sessions/{sid}/frames/0", files=files, data={"timestamp": "1"}), 422)
    assert body["errors"] == [{"loc": ["body", "image"], "msg": "part 'image' is given more than once"}]


def test_a_form_with_too_many_files_is_a_400(client: TestClient) -> None:
    sid = new_session(client)
    files = [(f"p{i}", (f"{i}.png", b"x", "image/png")) for i in range(9)]
    body = problem(client.put(f"/v1/sessions/{sid}/frames/0", files=files, data={"timestamp": "1"}), 400)
    assert "files" in body["detail"].lower()


@pytest.mark.parametrize(
    ("image", "pixels"),
    [
        (crafted_png(100_000, 100_000), 10**10),
        (crafted_png(2**31 - 1, 2**31 - 1, 16, 6), (2**31 - 1) ** 2),
        (crafted_jpeg(65_535, 65_535), 65_535**2),
        (png(h=60, w=80), 4800),  # over the limit before its size is compared with the camera's
    ],
)
def test_an_image_over_the_pixel_limit_is_a_413_naming_the_limit(
    tmp_path: Path, image: bytes, pixels: int
) -> None:
    with make_client(tmp_path, max_image_pixels=4000) as c:
        sid = new_session(c)  # 64 x 48 = 3072 pixels: under the limit
        body = problem(put(c, sid, 0, {"image": image}), 413)
        assert "4000" in body["detail"] and "'image'" in body["detail"]
        assert body["limit_pixels"] == 4000 and body["pixels"] == pixels and body["part"] == "image"
        assert c.get(f"/v1/sessions/{sid}").json()["frames"] == 0


def test_a_body_over_the_request_limit_is_a_413(tmp_path: Path) -> None:
    with make_client(tmp_path, max_body_bytes=16 * 1024) as c:
        sid = new_session(c)
        noise = png(seed=3)  # random pixels do not compress: ~3 KB
        big = noise + b"\0" * 20_000
        body = problem(put(c, sid, 0, {"image": big}), 413)
        assert "16384" in body["detail"]


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"json": {"image": "x"}}, "application/json"),
        ({"content": b"raw"}, "(none)"),
        ({"content": b"a=1", "headers": {"content-type": "application/x-www-form-urlencoded"}}, "urlencoded"),
    ],
)
def test_a_body_that_is_not_multipart_is_a_415(
    client: TestClient, kwargs: dict[str, Any], needle: str
) -> None:
    sid = new_session(client)
    body = problem(client.put(f"/v1/sessions/{sid}/frames/0", **kwargs), 415)
    assert needle in body["detail"] and "multipart/form-data" in body["detail"]


def test_an_unknown_session_is_a_404(client: TestClient) -> None:
    body = problem(put(client, "nosuchsession", 0, {"image": png()}), 404)
    assert "nosuchsession" in body["detail"]


@pytest.mark.parametrize(
    ("path", "loc"),
    [
        ("/v1/sessions/bad%20id/frames/0", ["path", "session_id"]),
        ("/v1/sessions/abc/frames/-1", ["path", "seq"]),
        ("/v1/sessions/abc/frames/one", ["path", "seq"]),
        (f"/v1/sessions/abc/frames/{2**63}", ["path", "seq"]),
    ],
)
def test_an_invalid_path_is_a_422_naming_it(client: TestClient, path: str, loc: list[str]) -> None:
    body = problem(
        client.put(path, files={"image": ("a.png", png(), "image/png")}, data={"timestamp": "1"}), 422
    )
    assert [e["loc"] for e in body["errors"]] == [loc]


def test_a_closed_session_takes_no_frames(client: TestClient) -> None:
    sid = new_session(client)
    state: ServiceState = client.app.state.service  # type: ignore[attr-defined]
    state.store.set_session_state(sid, "closed", owner=None)
    body = problem(put(client, sid, 0, {"image": png()}), 409)
    assert "closed" in body["detail"]


def test_a_session_closed_or_deleted_after_its_first_frame_takes_no_more(client: TestClient) -> None:
    # The route remembers a session's setup after its first frame: the store still has the last word.
    state: ServiceState = client.app.state.service  # type: ignore[attr-defined]
    closed, deleted = new_session(client), new_session(client)
    for sid in (closed, deleted):
        assert put(client, sid, 0, {"image": png()}).status_code == 202
    state.store.set_session_state(closed, "closed", owner=None)
    assert "closed" in problem(put(client, closed, 1, {"image": png()}), 409)["detail"]
    assert client.delete(f"/v1/sessions/{deleted}").status_code in (200, 204)
    assert deleted in problem(put(client, deleted, 1, {"image": png()}), 404)["detail"]
    assert deleted in problem(put(client, deleted, 2, {"image": png()}), 404)["detail"]
    other = FrameStore.open(state.settings.data_dir)
    try:
        assert [r.seq for r in other.store.list_frames(closed)] == [0]
        assert other.data_dir.session_dir(deleted).exists() is False  # nothing written for it again
    finally:
        other.close()


# ---------------------------------------------------------------------------------------- hooks
def test_the_session_manager_hears_of_new_frames_only(tmp_path: Path) -> None:
    hooks = RecordingHooks()
    with make_client(tmp_path, hooks) as c:
        sid = new_session(c)
        for seq in (0, 1):
            assert put(c, sid, seq, {"image": png(seed=seq)}).status_code == 202
        assert put(c, sid, 1, {"image": png(seed=1)}).json()["duplicate"] is True
        assert problem(put(c, sid, 1, {"image": png(seed=5)}), 409)
    assert [x for x in hooks.calls if x[0] == "frame"] == [("frame", (sid, 0)), ("frame", (sid, 1))]


def test_a_failing_manager_does_not_lose_an_acknowledged_frame(tmp_path: Path) -> None:
    hooks = RecordingHooks(fail_frames=True)
    with make_client(tmp_path, hooks) as c:
        sid = new_session(c)
        r = put(c, sid, 0, {"image": png()})
        assert r.status_code == 202 and r.json()["duplicate"] is False
        assert c.get(f"/v1/sessions/{sid}").json()["frames"] == 1
    assert ("frame", (sid, 0)) in hooks.calls
