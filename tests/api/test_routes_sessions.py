"""/v1/sessions with TestClient: create (201 + Location, the setup stored with defaults resolved, as
``api.schemas.SessionCreate`` resolves it), list with filters, read, delete (rows and files gone), owner
scoping between API keys and open mode, the session manager's hooks, and every error path."""

from __future__ import annotations

import copy
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_JSON
from api.schemas import MAX_LISTED_REJECTED, SessionCreate
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.store import ConflictError, SessionRecord


def camera(**kw: Any) -> dict[str, Any]:
    cam: dict[str, Any] = {
        "model": "pinhole",
        "width": 64,
        "height": 48,
        "intrinsics": {"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5},
    }
    cam.update(kw)
    return cam


RIGHT_T = [[1.0, 0, 0, 0.1], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
IMU = {
    "gyro_noise_density": 1.7e-4,
    "gyro_random_walk": 1.9e-5,
    "accel_noise_density": 2e-3,
    "accel_random_walk": 3e-3,
    "rate_hz": 200.0,
}
IDENTITY = np.eye(4).tolist()
SETUPS: dict[str, dict[str, Any]] = {
    "mono": {"sensor": "mono", "name": "hand-held", "cameras": [camera()]},
    "stereo": {"sensor": "stereo", "cameras": [camera(), camera(T_b_c=RIGHT_T)]},
    "rgbd": {"sensor": "rgbd", "cameras": [camera()], "depth": {"scale": 5000.0}},
    "mono-inertial": {"sensor": "mono-inertial", "cameras": [camera(T_b_c=IDENTITY)], "imu": IMU},
    "stereo-inertial": {
        "sensor": "stereo-inertial",
        "cameras": [camera(T_b_c=IDENTITY), camera(T_b_c=RIGHT_T)],
        "imu": IMU,
        "config": {"features": {"name": "orb"}},
    },
}


class Hooks:
    def __init__(self, refuse: bool = False, fail_delete: bool = False) -> None:
        self.calls: list[tuple[str, str]] = []
        self.refuse = refuse
        self.fail_delete = fail_delete

    def session_created(self, session: SessionRecord) -> None:
        self.calls.append(("created", session.id))
        if self.refuse:
            raise ConflictError(f"no worker can take session {session.id}: the live-session cap is reached")

    def frame_committed(self, session_id: str, seq: int) -> None:
        self.calls.append(("frame", session_id))

    def session_deleted(self, session_id: str) -> None:
        self.calls.append(("deleted", session_id))
        if self.fail_delete:
            raise RuntimeError("worker did not answer")

    def close(self) -> None:
        self.calls.append(("close", ""))


def make_client(tmp_path: Path, hooks: Hooks | None = None, **kw: Any) -> TestClient:
    factory = None if hooks is None else (lambda _state: hooks)
    return TestClient(build_service_app(Settings(data_dir=tmp_path / "data", **kw), hooks_factory=factory))


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with make_client(tmp_path) as c:
        yield c


def service(c: TestClient) -> ServiceState:
    state: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return state


def problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"]
    return body


def create(c: TestClient, sensor: str = "mono", key: str | None = None) -> dict[str, Any]:
    headers = {} if key is None else {"X-API-Key": key}
    r = c.post("/v1/sessions", json=SETUPS[sensor], headers=headers)
    assert r.status_code == 201, r.text
    body: dict[str, Any] = r.json()
    return body


def png_frame(seq: int = 0) -> dict[str, Any]:
    """The multipart body of frame ``seq``, stamped ``seq + 0.5`` s (live stamps increase with seq)."""
    ok, buf = cv2.imencode(".png", np.zeros((48, 64), np.uint8))
    assert ok
    return {"files": {"image": ("a.png", buf.tobytes(), "image/png")}, "data": {"timestamp": f"{seq + 0.5}"}}


# ---------------------------------------------------------------------------------------- create
@pytest.mark.parametrize("sensor", list(SETUPS))
def test_create_answers_201_with_location_and_the_resolved_setup(client: TestClient, sensor: str) -> None:
    r = client.post("/v1/sessions", json=SETUPS[sensor])
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/sessions/{body['id']}"
    assert body["state"] == "open" and body["frames"] == 0
    assert body["created_at"] == body["updated_at"]
    # The oracle for "defaults resolved": the schema's own validation of the request body.
    assert body["setup"] == SessionCreate.model_validate(SETUPS[sensor]).model_dump(mode="json")
    assert body["setup"]["cameras"][0]["T_b_c"] == IDENTITY
    fetched = client.get(r.headers["location"])
    assert fetched.status_code == 200 and fetched.json() == body
    record = service(client).store.get_session(body["id"], owner=None)
    assert record.sensor == sensor and record.owner_key_id is None


@pytest.mark.parametrize(
    ("mutate", "loc_prefix", "needle"),
    [
        (lambda b: b.pop("cameras"), ["body", "cameras"], "Field required"),
        (lambda b: b.update(sensor="lidar"), ["body", "sensor"], "mono"),
        (lambda b: b.update(cameras=[camera(), camera()]), ["body"], "takes 1 camera"),
        (lambda b: b["cameras"][0].update(width=0), ["body", "cameras", 0, "width"], "greater than"),
        (
            lambda b: b["cameras"][0]["intrinsics"].update(fu="500"),
            ["body", "cameras", 0, "intrinsics", "fu"],
            "number",
        ),
        (lambda b: b.update(colour=True), ["body", "colour"], "Extra inputs"),
        (lambda b: b["cameras"][0]["intrinsics"].update(cu=1000.0), ["body"], "outside the image"),
        # the config tree, as the worker will read it (was a 500 at creation)
        (
            lambda b: b.update(config={"features": {"max_features": 0}}),
            ["body", "config", "features", "max_features"],
            "greater than or equal to 1",
        ),
        (lambda b: b.update(config={"colour": 1}), ["body", "config", "colour"], "Extra inputs"),
        (
            lambda b: b["cameras"][0].update(
                distortion={"model": "radtan", "coefficients": [0, 1e300, 0, 0]}
            ),
            ["body", "cameras", 0],
            "distortion.coefficients[1] (k2 = 1e+300)",
        ),
    ],
)
def test_an_invalid_setup_is_a_422_naming_the_field(
    client: TestClient, mutate: Any, loc_prefix: list[Any], needle: str
) -> None:
    body = copy.deepcopy(SETUPS["mono"])
    mutate(body)
    p = problem(client.post("/v1/sessions", json=body), 422)
    assert any(e["loc"][: len(loc_prefix)] == loc_prefix and needle in e["msg"] for e in p["errors"]), p
    assert client.get("/v1/sessions").json()["sessions"] == []


def test_a_repeated_key_is_a_422_naming_it(client: TestClient) -> None:
    text = json.dumps(SETUPS["mono"]).replace('"sensor": "mono"', '"sensor": "mono", "sensor": "rgbd"')
    p = problem(client.post("/v1/sessions", content=text, headers={"content-type": "application/json"}), 422)
    assert "duplicate key 'sensor'" in p["detail"] and p["errors"][0]["loc"] == ["body"]
    assert client.get("/v1/sessions").json()["sessions"] == []


def test_a_body_that_is_not_json_is_a_422(client: TestClient) -> None:
    p = problem(
        client.post("/v1/sessions", content=b"{not json", headers={"content-type": "application/json"}), 422
    )
    assert "JSON" in p["detail"]


@pytest.mark.parametrize("content_type", [None, "text/plain", "multipart/form-data; boundary=x"])
def test_a_body_that_is_not_json_is_a_415(client: TestClient, content_type: str | None) -> None:
    headers = {} if content_type is None else {"content-type": content_type}
    p = problem(client.post("/v1/sessions", content=b'{"sensor": "mono"}', headers=headers), 415)
    assert p["detail"].endswith("send one of application/json")


def test_a_camera_over_the_pixel_limit_is_refused_at_creation(tmp_path: Path) -> None:
    with make_client(tmp_path, max_image_pixels=3000) as c:
        body = {
            "sensor": "stereo",
            "cameras": [camera(width=50, height=50), camera(T_b_c=RIGHT_T, width=50, height=50)],
        }
        assert c.post("/v1/sessions", json=body).status_code == 201  # 2500 pixels
        p = problem(c.post("/v1/sessions", json=SETUPS["stereo"]), 422)  # 64 x 48 = 3072
        assert [e["loc"] for e in p["errors"]] == [["body", "cameras", 0], ["body", "cameras", 1]]
        assert "3072" in p["detail"] and "3000" in p["detail"]


# ------------------------------------------------------------------------------------ list, read
def test_list_is_oldest_first_with_state_and_limit_filters(client: TestClient) -> None:
    ids = [create(client, s)["id"] for s in ("mono", "stereo", "rgbd")]
    assert [s["id"] for s in client.get("/v1/sessions").json()["sessions"]] == ids
    assert [s["id"] for s in client.get("/v1/sessions", params={"limit": 2}).json()["sessions"]] == ids[:2]
    service(client).store.set_session_state(ids[1], "closed", owner=None)
    closed = client.get("/v1/sessions", params={"state": "closed"}).json()["sessions"]
    assert [s["id"] for s in closed] == [ids[1]] and closed[0]["state"] == "closed"
    assert [s["id"] for s in client.get("/v1/sessions", params={"state": "open"}).json()["sessions"]] == [
        ids[0],
        ids[2],
    ]


def test_frames_are_counted_in_the_resource(client: TestClient) -> None:
    sid = create(client)["id"]
    for seq in range(3):
        assert client.put(f"/v1/sessions/{sid}/frames/{seq}", **png_frame(seq)).status_code in (202,)
    assert client.get(f"/v1/sessions/{sid}").json()["frames"] == 3
    assert client.get("/v1/sessions").json()["sessions"][0]["frames"] == 3


def test_frames_rejected_by_the_worker_are_counted_and_listed(client: TestClient) -> None:
    sid = create(client)["id"]
    fresh = client.get(f"/v1/sessions/{sid}").json()
    assert (fresh["frames_rejected"], fresh["rejected_frames"]) == (0, [])
    n = MAX_LISTED_REJECTED + 3
    for seq in range(n + 1):
        assert client.put(f"/v1/sessions/{sid}/frames/{seq}", **png_frame(seq)).status_code == 202
    store = service(client).store
    for seq in reversed(range(1, n + 1)):  # what the session manager records of each frame_error event
        assert store.reject_frame(sid, seq, f"frame seq {seq}: not a decodable image")
    body = client.get(f"/v1/sessions/{sid}").json()
    assert body["frames"] == n + 1 and body["frames_rejected"] == n  # rejected frames stay counted
    listed = body["rejected_frames"]
    assert [r["seq"] for r in listed] == list(range(1, MAX_LISTED_REJECTED + 1))  # the first, in seq order
    assert listed[0] == {"seq": 1, "reason": "frame seq 1: not a decodable image"}
    (item,) = client.get("/v1/sessions").json()["sessions"]
    assert item["frames_rejected"] == n and item["rejected_frames"] == listed


@pytest.mark.parametrize(
    ("params", "loc"),
    [
        ({"limit": 0}, ["query", "limit"]),
        ({"limit": 1001}, ["query", "limit"]),
        ({"state": "running"}, ["query", "state"]),
        ({"colour": "red"}, ["query", "colour"]),
    ],
)
def test_a_bad_list_query_is_a_422(client: TestClient, params: dict[str, Any], loc: list[str]) -> None:
    p = problem(client.get("/v1/sessions", params=params), 422)
    assert [e["loc"] for e in p["errors"]] == [loc]


@pytest.mark.parametrize("method", ["get", "delete"])
def test_an_unknown_session_is_a_404(client: TestClient, method: str) -> None:
    p = problem(getattr(client, method)("/v1/sessions/doesnotexist"), 404)
    assert "doesnotexist" in p["detail"]


@pytest.mark.parametrize("sid", ["has space", "x" * 65, "semi;colon"])
def test_an_id_outside_the_pattern_is_a_422(client: TestClient, sid: str) -> None:
    p = problem(client.get(f"/v1/sessions/{sid}"), 422)
    assert p["errors"][0]["loc"] == ["path", "session_id"]


# ---------------------------------------------------------------------------------------- delete
def test_delete_removes_rows_and_files(tmp_path: Path) -> None:
    with make_client(tmp_path) as c:
        sid = create(c)["id"]
        assert c.put(f"/v1/sessions/{sid}/frames/0", **png_frame()).status_code == 202
        session_dir = tmp_path / "data" / "sessions" / sid
        assert (session_dir / "frames" / "frames.seg").stat().st_size > 0
        r = c.delete(f"/v1/sessions/{sid}")
        assert r.status_code == 204 and r.content == b""
        assert not session_dir.exists()
        problem(c.get(f"/v1/sessions/{sid}"), 404)
        problem(c.delete(f"/v1/sessions/{sid}"), 404)
        assert service(c).store.find_frame(sid, 0) is None


# ------------------------------------------------------------------------------------- ownership
def test_a_key_sees_only_its_own_sessions(client: TestClient) -> None:
    open_sid = create(client)["id"]  # made in open mode, before any key existed
    ring = service(client).keyring
    alice, bob = ring.create("alice"), ring.create("bob")
    a, b = {"X-API-Key": alice.plaintext}, {"X-API-Key": bob.plaintext}
    sa = create(client, "mono", alice.plaintext)["id"]
    sb = create(client, "rgbd", bob.plaintext)["id"]
    assert service(client).store.get_session(sa, owner=alice.record.id).owner_key_id == alice.record.id
    assert [s["id"] for s in client.get("/v1/sessions", headers=a).json()["sessions"]] == [sa]
    assert [s["id"] for s in client.get("/v1/sessions", headers=b).json()["sessions"]] == [sb]
    for sid in (sb, open_sid):  # another key's session and an open-mode one: both invisible to alice
        problem(client.get(f"/v1/sessions/{sid}", headers=a), 404)
        problem(client.delete(f"/v1/sessions/{sid}", headers=a), 404)
        problem(client.put(f"/v1/sessions/{sid}/frames/0", headers=a, **png_frame()), 404)
        imu = [{"t": 1.0, "gyro": [0.0, 0.0, 0.0], "accel": [0.0, 0.0, 9.81]}]
        problem(client.post(f"/v1/sessions/{sid}/imu", headers=a, json=imu), 404)
    # Bob's session survived alice's attempts.
    assert client.get(f"/v1/sessions/{sb}", headers=b).json()["frames"] == 0
    assert client.delete(f"/v1/sessions/{sb}", headers=b).status_code == 204
    problem(client.get("/v1/sessions"), 401)  # no more open mode


# ----------------------------------------------------------------------------------------- hooks
def test_the_manager_hears_of_creation_and_deletion(tmp_path: Path) -> None:
    hooks = Hooks()
    with make_client(tmp_path, hooks) as c:
        sid = create(c)["id"]
        assert c.delete(f"/v1/sessions/{sid}").status_code == 204
        assert hooks.calls == [("created", sid), ("deleted", sid)]
    assert hooks.calls[-1] == ("close", "")


def test_a_refused_session_is_not_kept(tmp_path: Path) -> None:
    hooks = Hooks(refuse=True)
    with make_client(tmp_path, hooks) as c:
        p = problem(c.post("/v1/sessions", json=SETUPS["mono"]), 409)
        assert "cap is reached" in p["detail"]
        assert c.get("/v1/sessions").json()["sessions"] == []
        assert service(c).store.session_ids() == set()


def test_a_failing_manager_does_not_block_deletion(tmp_path: Path) -> None:
    hooks = Hooks(fail_delete=True)
    with make_client(tmp_path, hooks) as c:
        sid = create(c)["id"]
        assert c.delete(f"/v1/sessions/{sid}").status_code == 204
        problem(c.get(f"/v1/sessions/{sid}"), 404)
    assert ("deleted", sid) in hooks.calls
