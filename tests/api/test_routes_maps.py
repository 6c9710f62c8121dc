"""``/v1/maps`` and sessions from a map, end to end: uvicorn on a loopback port, the session manager's
worker processes, httpx and the client, on the bundled RGB-D sample (``data/sample``). The oracle is
``slam-service run --sensor rgbd --final-ba --map-out`` (``pipeline.run.run_sequence``) on the same frames.

- a finished RGB-D session is a map (id: the session's) whose file is the offline run's map file byte for
  byte; another key neither lists nor reads it; a finished mono session has no map;
- a session created from it with ``mode: localize``, fed frames of the same sequence, tracks them in the
  map's frame (the first session's poses at the same timestamps) and adds no keyframe; evicted, its worker
  replays from the map again to the same trajectory; a map of the first half extended (the default mode)
  by the second half adds its keyframes in the map's frame;
- bad input: ``mode`` without ``map_id`` 422, an unknown or another key's ``map_id`` 404, a map that does
  not fit the setup (cameras, sensor, loop closing off) 422 on ``body.map_id`` naming what differs; a
  start map the worker cannot take fails the session with the reason.
"""

from __future__ import annotations

import copy
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from slam_service.client import SlamClient
from slam_service.io.map_file import map_from_bytes
from slam_service.io.sequence import open_sequence
from slam_service.io.trajectory_io import parse_tum
from slam_service.pipeline.run import run_sequence
from slam_service.service.files import FrameStore
from slam_service.service.keys import KeyRing
from slam_service.service.server import ThreadedServer
from slam_service.service.upload_input import session_setup
from tests.support.live_service import live_service, manager_of

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"
LOCALIZE = range(20, 50)  # the frames the localising session gets (as tests/test_cli_map.py's run)


@dataclass(frozen=True)
class Sample:
    final: Path  # run --final-ba --map-out
    map_file: bytes
    report: dict[str, Any]
    setup: dict[str, Any]
    frames: list[tuple[int, bytes, bytes]]  # (t_ns, rgb, depth)


@dataclass(frozen=True)
class Service:
    server: ThreadedServer
    mine: str
    theirs: str


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Sample:
    root = tmp_path_factory.mktemp("sample")
    report = run_sequence(SAMPLE, "rgbd", root / "final", final_ba=True, map_out=root / "final.slammap")
    assert report["final_ba"] is not None and report["keyframes"] >= 2
    with open_sequence(SAMPLE) as seq:
        setup = session_setup(seq, "rgbd")
        frames = [(f.t_ns, f.image.load(), f.depth.load()) for f in seq.frame_list if f.depth is not None]
    assert len(frames) == report["frames_in"]
    return Sample(root / "final", (root / "final.slammap").read_bytes(), report, setup, frames)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    data = tmp_path_factory.mktemp("service") / "data"
    frames = FrameStore.open(data)
    try:
        ring = KeyRing(frames.store)
        mine, theirs = ring.create("mine").plaintext, ring.create("theirs").plaintext
    finally:
        frames.close()
    with live_service(data) as s:
        yield Service(s, mine, theirs)


def _http(service: Service, key: str) -> httpx.Client:
    return httpx.Client(base_url=service.server.url, timeout=120.0, headers={"X-API-Key": key})


def _seconds(t_ns: int) -> str:
    return f"{t_ns // 10**9}.{t_ns % 10**9:09d}"


def _stream(
    service: Service, http: httpx.Client, body: dict[str, Any], frames: list[tuple[int, bytes, bytes]]
) -> str:
    """A new session of ``body`` with ``frames`` PUT one after the other (seq 0, 1, ...), all processed."""
    r = http.post("/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    sid: str = r.json()["id"]
    for seq, (t, rgb, depth) in enumerate(frames):
        r = http.put(
            f"/v1/sessions/{sid}/frames/{seq}",
            files={"image": ("c.jpg", rgb, "image/jpeg"), "depth": ("d.png", depth, "image/png")},
            data={"timestamp": _seconds(t)},
        )
        assert r.status_code == 202, r.text
    status = manager_of(service.server).wait_processed(sid, len(frames) - 1, timeout=600)
    assert (status.frames_processed, status.frames_failed) == (len(frames), 0)
    return sid


@pytest.fixture(scope="module")
def mapped(service: Service, sample: Sample) -> str:
    """A finished RGB-D session of every frame of the sample (mine): its id, the map's."""
    with _http(service, service.mine) as http:
        sid = _stream(service, http, sample.setup, sample.frames)
    with SlamClient(service.server.url, timeout=120.0, api_key=service.mine) as client:
        op = client.finish(sid, timeout_s=600)
    assert op.metadata.state == "succeeded" and op.response is not None and op.response.final_ba is not None
    return sid


def _tum(http: httpx.Client, sid: str, **params: str) -> Any:
    r = http.get(f"/v1/sessions/{sid}/trajectory/tum", params=params)
    assert r.status_code == 200, r.text
    return parse_tum(r.text, sid)


def test_a_finished_rgbd_session_is_a_map_with_the_offline_map_file(
    service: Service, sample: Sample, mapped: str
) -> None:
    with _http(service, service.mine) as http:
        listed = http.get("/v1/maps").json()["maps"]
        assert [m["id"] for m in listed] == [mapped]
        info = http.get(f"/v1/maps/{mapped}").json()
        assert info == listed[0]
        assert info["session_id"] == mapped and info["sensor"] == "rgbd"
        assert info["keyframes"] == sample.report["keyframes"] == sample.report["map_file"]["keyframes"]
        assert info["landmarks"] == sample.report["map_file"]["landmarks"] > 0
        assert info["size_bytes"] == len(sample.map_file)
        r = http.get(f"/v1/maps/{mapped}/file")
        assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
        assert r.content == sample.map_file  # run --final-ba --map-out's bytes
        assert http.get("/v1/maps", params={"limit": 0}).status_code == 422
        unknown = http.get("/v1/maps/nosuchmap")
        assert unknown.status_code == 404 and "nosuchmap" in unknown.json()["detail"]
    with SlamClient(service.server.url, timeout=120.0, api_key=service.mine) as client:
        assert [m.id for m in client.list_maps()] == [mapped]
        assert client.get_map(mapped).model_dump(mode="json") == info
        data = client.map_file(mapped)
        assert data == sample.map_file
        assert len(map_from_bytes(data).kf_ids) == info["keyframes"]
    with _http(service, service.theirs) as other:
        assert other.get("/v1/maps").json() == {"maps": []}
        assert other.get(f"/v1/maps/{mapped}").status_code == 404
        assert other.get(f"/v1/maps/{mapped}/file").status_code == 404


def test_a_finished_mono_session_has_no_map(service: Service, sample: Sample) -> None:
    """Mono has no loop closer: its finish stores no map file, and the map is not there."""
    body = {"sensor": "mono", "cameras": sample.setup["cameras"]}
    with _http(service, service.mine) as http:
        r = http.post("/v1/sessions", json=body)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        t, rgb, _ = sample.frames[0]
        put = http.put(
            f"/v1/sessions/{sid}/frames/0",
            files={"image": ("c.jpg", rgb, "image/jpeg")},
            data={"timestamp": _seconds(t)},
        )
        assert put.status_code == 202, put.text
        with SlamClient(service.server.url, timeout=120.0, api_key=service.mine) as client:
            assert client.finish(sid, timeout_s=600).metadata.state == "succeeded"
        r = http.get(f"/v1/maps/{sid}")
        assert r.status_code == 404 and "loop closer" in r.json()["detail"]
        assert sid not in [m["id"] for m in http.get("/v1/maps").json()["maps"]]


def test_a_session_from_the_map_localises_in_its_frame(service: Service, sample: Sample, mapped: str) -> None:
    frames = [sample.frames[k] for k in LOCALIZE]
    with _http(service, service.mine) as http:
        sid = _stream(service, http, {**sample.setup, "map_id": mapped, "mode": "localize"}, frames)
        setup = http.get(f"/v1/sessions/{sid}").json()["setup"]
        assert (setup["map_id"], setup["mode"]) == (mapped, "localize")
        placed = _tum(http, sid)
        assert len(placed.t_ns) >= len(frames) - 3
        mapped_traj = _tum(http, mapped, stage="final")
        same = np.isin(mapped_traj.t_ns, placed.t_ns)
        assert same.sum() == len(placed.t_ns)
        d = np.linalg.norm(mapped_traj.poses[same, :3, 3] - placed.poses[:, :3, 3], axis=1)
        assert d.max() < 0.03  # the map's frame: no alignment
        # no keyframe added: the keyframes are the map's, where the map has them
        keyframes = _tum(http, sid, keyframes="true")
        map_keyframes = _tum(http, mapped, keyframes="true", stage="final")
        assert np.array_equal(keyframes.t_ns, map_keyframes.t_ns)
        assert np.array_equal(keyframes.poses, map_keyframes.poses)
        assert manager_of(service.server).estimate(sid).keyframes == 0
        # a new worker (snapshot + replay) takes the map again: the same trajectory, bit for bit
        before = http.get(f"/v1/sessions/{sid}/trajectory/tum").text
        manager = manager_of(service.server)
        assert manager.evict(sid)
        status = manager.wait_processed(sid, len(frames) - 1, timeout=600)
        assert status.restore_check == "identical" and status.restored_upto_seq == len(frames) - 1
        assert http.get(f"/v1/sessions/{sid}/trajectory/tum").text == before
        # extend is the default mode with a map
        r = http.post("/v1/sessions", json={**sample.setup, "map_id": mapped})
        assert r.status_code == 201, r.text
        assert r.json()["setup"]["mode"] == "extend"


def test_a_session_extends_a_map_in_its_frame(service: Service, sample: Sample, mapped: str) -> None:
    """A map of the first half of the sample, extended by a session of the second half: the new keyframes
    join the map's (kept as they were, in its frame), the poses are the whole sample's session's, and its
    finish stores the larger map."""
    half = len(sample.frames) // 2
    with _http(service, service.mine) as http:
        first = _stream(service, http, sample.setup, sample.frames[:half])
        with SlamClient(service.server.url, timeout=120.0, api_key=service.mine) as client:
            assert client.finish(first, timeout_s=600).metadata.state == "succeeded"
            first_map = client.get_map(first)
            sid = _stream(service, http, {**sample.setup, "map_id": first}, sample.frames[half:])
            assert client.get_session(sid).setup.mode == "extend"
            assert client.finish(sid, timeout_s=600).metadata.state == "succeeded"
            extended = client.get_map(sid)
        assert extended.keyframes > first_map.keyframes and extended.landmarks > first_map.landmarks
        old = _tum(http, first, keyframes="true", stage="final")
        online = _tum(http, sid, keyframes="true", stage="online")
        assert np.array_equal(online.t_ns[: len(old.t_ns)], old.t_ns)
        assert np.array_equal(online.poses[: len(old.t_ns)], old.poses)  # moved only by the final BA
        assert len(online.t_ns) == extended.keyframes
        whole = _tum(http, mapped, stage="final")
        placed = _tum(http, sid, stage="final")
        assert len(placed.t_ns) >= len(sample.frames) - half - 3
        same = np.isin(whole.t_ns, placed.t_ns)
        assert same.sum() == len(placed.t_ns)
        d = np.linalg.norm(whole.poses[same, :3, 3] - placed.poses[:, :3, 3], axis=1)
        assert d.max() < 0.05  # the map's frame: no alignment


def test_bad_map_requests_are_clear_4xx(
    service: Service, sample: Sample, mapped: str, tmp_path: Path
) -> None:
    with _http(service, service.mine) as http:
        before = len(http.get("/v1/sessions").json()["sessions"])
        r = http.post("/v1/sessions", json={**sample.setup, "mode": "localize"})
        assert r.status_code == 422 and "map_id" in r.json()["detail"] and "mode" in r.json()["detail"]
        r = http.post("/v1/sessions", json={**sample.setup, "map_id": mapped, "mode": "later"})
        assert r.status_code == 422 and "mode" in r.text
        r = http.post("/v1/sessions", json={**sample.setup, "map_id": "nosuchmap"})
        assert r.status_code == 404 and "nosuchmap" in r.json()["detail"]
        other_camera = copy.deepcopy(sample.setup)
        other_camera["cameras"][0]["intrinsics"]["fu"] += 1.0
        r = http.post("/v1/sessions", json={**other_camera, "map_id": mapped})
        assert r.status_code == 422, r.text
        problem = r.json()
        assert problem["errors"][0]["loc"] == ["body", "map_id"] and "cameras[0]" in problem["detail"]
        mono = {"sensor": "mono", "cameras": sample.setup["cameras"], "map_id": mapped}
        r = http.post("/v1/sessions", json=mono)
        assert r.status_code == 422 and "rgbd map" in r.json()["detail"], r.text
        off = {**sample.setup, "map_id": mapped, "config": {"loop": {"enabled": False}}}
        r = http.post("/v1/sessions", json=off)
        assert r.status_code == 422 and "loop.enabled" in r.json()["detail"], r.text
        assert len(http.get("/v1/sessions").json()["sessions"]) == before  # nothing made by the refusals
        # what only the worker checks: the vocabulary of the map's bags of words (422, nothing created)
        vocab = tmp_path / "other.vocab"
        built = subprocess.run(
            [sys.executable, "-m", "slam_service.cli", "vocabulary", "build", "--out", str(vocab), "--k", "4",
             "--depth", "2", str(SAMPLE)],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert built.returncode == 0, built.stderr
        other_vocab = {**sample.setup, "map_id": mapped, "config": {"loop": {"vocabulary": str(vocab)}}}
        r = http.post("/v1/sessions", json=other_vocab)
        assert r.status_code == 422 and "vocabulary" in r.json()["detail"], r.text
        assert r.json()["errors"][0]["loc"] == ["body", "map_id"]
        assert len(http.get("/v1/sessions").json()["sessions"]) == before
        # a start map its worker cannot take at a later open (here its copy damaged on disk, the worker
        # evicted): the session is failed (the reason is in its worker's log)
        r = http.post("/v1/sessions", json={**sample.setup, "map_id": mapped})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        manager = manager_of(service.server)
        manager.frames.data_dir.start_map_path(sid).write_bytes(b"not a map")
        assert manager.evict(sid)
        t, rgb, depth = sample.frames[0]
        r = http.put(
            f"/v1/sessions/{sid}/frames/0",
            files={"image": ("c.jpg", rgb, "image/jpeg"), "depth": ("d.png", depth, "image/png")},
            data={"timestamp": _seconds(t)},
        )
        assert r.status_code == 202, r.text  # stored durably; its hand-over to the worker opens the session
        deadline = time.monotonic() + 120
        while http.get(f"/v1/sessions/{sid}").json()["state"] != "failed":
            assert time.monotonic() < deadline, "the session was not failed"
            time.sleep(0.2)
        later = http.put(
            f"/v1/sessions/{sid}/frames/1",
            files={"image": ("c.jpg", rgb, "image/jpeg"), "depth": ("d.png", depth, "image/png")},
            data={"timestamp": _seconds(t + 1)},
        )
        assert later.status_code == 409 and "failed" in later.json()["detail"], later.text
        pose = http.get(f"/v1/sessions/{sid}/pose")
        assert pose.status_code == 409 and pose.json()["type"].endswith("session-failed"), pose.text
    with _http(service, service.theirs) as other:
        r = other.post("/v1/sessions", json={**sample.setup, "map_id": mapped})
        assert r.status_code == 404 and mapped in r.json()["detail"]
