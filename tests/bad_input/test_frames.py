"""Bad frames against the service, as a table: what a client gets for each (status, problem type, the
field and the values it names), and that nothing was stored for a refused frame.

- images that are not whole (truncated, corrupted chunk, no end marker) are a 422 naming the part and
  where the file broke, before the acknowledgement (the API process never decodes them);
- a frame that passes and still fails in its worker (a PNG whose chunks are whole but whose pixel data
  does not inflate): with a real uvicorn server, the session manager and a worker process, a
  ``frame_error`` event with its seq and reason, and the session's ``frames_rejected`` / ``rejected_frames``;
- a live frame's timestamp that repeats or goes backwards is a 409 naming both frames and stamps, while
  re-sends of stored frames stay idempotent and gaps in seq stay allowed;
- ``{seq}`` out of range or not in canonical decimal is a 422 naming ``seq``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_JSON
from api.routes_results import results_router
from api.schemas import FrameErrorEvent
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.client import SlamClient
from slam_service.service.server import ThreadedServer
from slam_service.service.sessions import SessionManager
from tests.support.images import chunk

W, H = 64, 48
CAMERA = {
    "model": "pinhole",
    "width": W,
    "height": H,
    "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
}
RGBD = {"sensor": "rgbd", "cameras": [CAMERA], "depth": {"scale": 5000.0}}
MONO = {"sensor": "mono", "cameras": [CAMERA]}


def png(seed: int = 0, dtype: type = np.uint8, w: int = W) -> bytes:
    img = np.random.default_rng(seed).integers(0, np.iinfo(dtype).max, (H, w), dtype=dtype)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def jpeg(seed: int = 0) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.random.default_rng(seed).integers(0, 255, (H, W, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


def inflates_to_garbage(data: bytes) -> bytes:
    """``data`` (a PNG) with its pixel data replaced by bytes that are no zlib stream, in a chunk with a
    valid CRC: whole to the structural check, undecodable to OpenCV."""
    ihdr_end = 8 + 25
    bad = data[:ihdr_end] + chunk(b"IDAT", b"\x00not a zlib stream" * 8) + chunk(b"IEND", b"")
    assert cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_UNCHANGED) is None
    return bad


def flip(data: bytes, at: int) -> bytes:
    out = bytearray(data)
    out[at] ^= 0xFF
    return bytes(out)


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(build_service_app(Settings(data_dir=tmp_path / "data"))) as c:
        yield c


def new_session(c: TestClient, setup: dict[str, Any]) -> str:
    r = c.post("/v1/sessions", json=setup)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def put(
    c: TestClient | httpx.Client, sid: str, seq: str | int, parts: dict[str, bytes], t: str
) -> httpx.Response:
    files = {k: (f"{k}.bin", v, "application/octet-stream") for k, v in parts.items()}
    return c.put(f"/v1/sessions/{sid}/frames/{seq}", files=files, data={"timestamp": t})


def problem(r: httpx.Response, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"] and "Traceback" not in r.text
    return body


def stored_seqs(c: TestClient, sid: str) -> list[int]:
    state: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return [f.seq for f in state.store.list_frames(sid)]


# ------------------------------------------------------------------------ images that are not whole
GOOD_PNG, GOOD_JPEG, GOOD_DEPTH = png(), jpeg(), png(1, np.uint16)
IMAGE_CASES = [
    # (case, setup, parts, the problem's loc, what the message says)
    (
        "png cut in its pixels",
        MONO,
        {"image": GOOD_PNG[: len(GOOD_PNG) // 2]},
        "image",
        "PNG truncated in its IDAT",
    ),
    ("png without IEND", MONO, {"image": GOOD_PNG[:-12]}, "image", "no IEND chunk"),
    ("png chunk corrupted", MONO, {"image": flip(GOOD_PNG, 60)}, "image", "fails its CRC check"),
    (
        "jpeg cut in its scan",
        MONO,
        {"image": GOOD_JPEG[: len(GOOD_JPEG) * 2 // 3]},
        "image",
        "in the data of scan 1",
    ),
    ("jpeg without EOI", MONO, {"image": GOOD_JPEG[:-2]}, "image", "no EOI marker"),
    ("depth cut short", RGBD, {"image": GOOD_PNG, "depth": GOOD_DEPTH[:-40]}, "depth", "PNG truncated"),
    ("depth 8-bit", RGBD, {"image": GOOD_PNG, "depth": png(2)}, "depth", "16-bit single-channel PNG"),
    ("image of another size", MONO, {"image": png(3, w=W + 1)}, "image", "is 65x48 but cameras[0]"),
]


@pytest.mark.parametrize(
    ("setup", "parts", "part", "needle"), [c[1:] for c in IMAGE_CASES], ids=[c[0] for c in IMAGE_CASES]
)
def test_an_image_that_is_not_whole_is_a_422_naming_the_part(
    client: TestClient, setup: dict[str, Any], parts: dict[str, bytes], part: str, needle: str
) -> None:
    sid = new_session(client, setup)
    body = problem(put(client, sid, 0, parts, "1.0"), 422)
    assert [e["loc"] for e in body["errors"]] == [["body", part]]
    assert needle in body["errors"][0]["msg"] and f"'{part}'" in body["detail"]
    assert stored_seqs(client, sid) == []  # nothing acknowledged, nothing stored


def test_a_frame_over_a_mebibyte_is_checked_whole_too(client: TestClient) -> None:
    # over 1 MiB the check runs in a thread (api.routes_frames): the same 422, the same 202
    side = 1100
    big = cv2.imencode(".png", np.random.default_rng(5).integers(0, 255, (side, side), dtype=np.uint8))[1]
    data = big.tobytes()
    assert len(data) > 1 << 20
    cam = {
        **CAMERA,
        "width": side,
        "height": side,
        "intrinsics": {"fu": 800.0, "fv": 800.0, "cu": 550.0, "cv": 550.0},
    }
    sid = new_session(client, {"sensor": "mono", "cameras": [cam]})
    body = problem(put(client, sid, 0, {"image": data[: len(data) - 5000]}, "1.0"), 422)
    assert [e["loc"] for e in body["errors"]] == [["body", "image"]] and "PNG truncated" in body["detail"]
    assert stored_seqs(client, sid) == []
    assert put(client, sid, 0, {"image": data}, "1.0").status_code == 202


# ------------------------------------------------------------------- timestamps must increase with seq
def test_a_repeated_or_earlier_timestamp_is_a_409_naming_both_stamps(client: TestClient) -> None:
    sid = new_session(client, MONO)
    assert put(client, sid, 1, {"image": png(1)}, "1.0").status_code == 202
    for t in ("0.5", "1.0", "1.000000000"):  # backwards; the same stamp (written two ways)
        body = problem(put(client, sid, 2, {"image": png(2)}, t), 409)
        assert body["type"].endswith("/frame-timestamp-not-increasing")
        assert (body["seq"], body["previous_seq"]) == (2, 1)
        assert body["t_ns"] == int(float(t) * 1e9) and body["previous_t_ns"] == 1_000_000_000
        assert (body["t"], body["previous_t"]) == (float(t), 1.0)
        assert "seq 2" in body["detail"] and "seq 1" in body["detail"] and "1.000000000 s" in body["detail"]
    assert stored_seqs(client, sid) == [1]
    # a re-send of the stored frame is still idempotent; a later stamp after a gap in seq is fine
    again = put(client, sid, 1, {"image": png(1)}, "1.0")
    assert again.status_code == 202 and again.json()["duplicate"] is True
    assert put(client, sid, 5, {"image": png(5)}, "1.000000001").status_code == 202
    # a frame below the latest seq is refused for its order first, whatever its stamp
    body = problem(put(client, sid, 3, {"image": png(3)}, "9.0"), 409)
    assert body["type"].endswith("/frame-out-of-order") and (body["seq"], body["latest_seq"]) == (3, 5)
    # a re-send of an earlier seq is answered before either check
    assert put(client, sid, 1, {"image": png(1)}, "1.0").json()["duplicate"] is True
    assert stored_seqs(client, sid) == [1, 5]


# ---------------------------------------------------------------------------------- seq in the path
SEQ_CASES = [
    ("%205", "' 5'"),  # a leading space
    ("5%20", "'5 '"),
    ("+5", "'+5'"),
    ("05", "'05'"),
    ("5.0", "'5.0'"),
    ("1_0", "'1_0'"),
    ("%D9%A5", "'\u0665'"),  # ARABIC-INDIC DIGIT FIVE: str.isdigit() and int() take it
    ("-1", "'-1'"),
    ("0x5", "'0x5'"),
    (str(2**53), "less than or equal to 9007199254740991"),
    (str(2**63 - 1), "less than or equal to 9007199254740991"),
    (
        "9" * 5000,
        "seq of 5000 digits (99999999999999999999...) must be less than or equal to 9007199254740991",
    ),
]


@pytest.mark.parametrize(("seq", "needle"), SEQ_CASES, ids=[c[0][:20] for c in SEQ_CASES])
def test_a_seq_out_of_range_or_not_canonical_is_a_422_naming_seq(
    client: TestClient, seq: str, needle: str
) -> None:
    sid = new_session(client, MONO)
    body = problem(put(client, sid, seq, {"image": png()}, "1.0"), 422)
    assert [e["loc"] for e in body["errors"]] == [["path", "seq"]]
    assert needle in body["errors"][0]["msg"]
    assert stored_seqs(client, sid) == []


def test_the_bounds_of_seq_are_accepted(client: TestClient) -> None:
    sid = new_session(client, MONO)
    assert put(client, sid, "0", {"image": png(0)}, "1.0").status_code == 202
    top = put(client, sid, str(2**53 - 1), {"image": png(1)}, "2.0")
    assert top.status_code == 202 and top.json()["seq"] == 2**53 - 1
    assert stored_seqs(client, sid) == [0, 2**53 - 1]


# ------------------------------------------------------------ a frame that still fails in its worker
@pytest.fixture
def server(tmp_path: Path) -> Iterator[ThreadedServer]:
    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(state.frames, max_live=1)
        m.start()
        return m

    app = build_service_app(
        Settings(data_dir=tmp_path / "data"), routers=[results_router], hooks_factory=manager
    )
    with ThreadedServer(app) as s:
        yield s


@pytest.mark.timeout(300)
def test_a_frame_its_worker_cannot_decode_is_an_event_and_listed_as_rejected(server: ThreadedServer) -> None:
    with (
        SlamClient(server.url, timeout=60.0) as client,
        httpx.Client(base_url=server.url, timeout=60.0) as http,
    ):
        sid = client.create_session(MONO).id
        assert put(http, sid, 0, {"image": png(0)}, "1.0").status_code == 202
        ack = put(http, sid, 1, {"image": inflates_to_garbage(png(1))}, "1.1")
        assert ack.status_code == 202, ack.text  # whole to the API process: it never decodes
        assert put(http, sid, 2, {"image": png(2)}, "1.2").status_code == 202
        deadline = time.monotonic() + 60
        while (session := client.get_session(sid)).frames_rejected == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert session.frames == 3 and session.frames_rejected == 1
        assert [r.seq for r in session.rejected_frames] == [1]
        reason = session.rejected_frames[0].reason
        assert "seq 1" in reason and "not a decodable image" in reason
        assert [s.frames_rejected for s in client.list_sessions()] == [1]
        # the event came with it (recorded first, then sent): the stream has it, with the same reason
        event = next(e for e in client.events(sid, read_timeout_s=60.0) if isinstance(e, FrameErrorEvent))
        assert (event.seq, event.reason) == (1, reason)
