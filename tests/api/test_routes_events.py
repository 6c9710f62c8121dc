"""api.routes_events: GET /v1/sessions/{id}/events, Server-Sent Events over a fake session manager
(tests.support.fake_results): the engine's events mapped 1:1 with their ids and checked against
``api.schemas.Event``, resume with Last-Event-ID (410 once dropped), the end on deletion and on failure;
and over a real uvicorn on loopback: incremental delivery, keep-alives, bounded batches, the end when the
server stops or is told it is stopping."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from slam_service.service import server as server_module
from slam_service.service.engine import Event as EngineEvent
from slam_service.service.engine import PoseEvent
from slam_service.service.server import ThreadedServer
from slam_service.service.store import ANY_OWNER
from tests.support.fake_results import (
    SETUPS,
    FakeResults,
    Reader,
    RecordingLog,
    canned_events,
    create,
    delete_later,
    events_of,
    make_app,
    parse_sse,
    problem,
    service,
)


@pytest.fixture
def fake() -> FakeResults:
    return FakeResults()


@pytest.fixture
def client(tmp_path: Path, fake: FakeResults) -> Iterator[TestClient]:
    with TestClient(make_app(tmp_path, fake, poll_s=0.005, check_s=0.02)) as c:
        yield c


# ----------------------------------------------------------------------------------------- events
def fill(fake: FakeResults, sid: str) -> list[EngineEvent]:
    events = canned_events(fake.sessions[sid].trajectory)
    for ev in events:
        fake.sessions[sid].log.append(ev)
    return events


@pytest.mark.timeout(60)
def test_events_map_the_engine_events_and_end_when_the_session_is_deleted(
    client: TestClient, fake: FakeResults
) -> None:
    sid = create(client)
    T = fake.sessions[sid].trajectory.poses
    t = fake.sessions[sid].trajectory.t_ns
    fill(fake, sid)
    timer = delete_later(client, fake, sid)
    r = client.get(f"/v1/sessions/{sid}/events")
    timer.join()
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
    assert r.headers["cache-control"] == "no-cache"
    messages = parse_sse(r.text)
    assert messages[0] == {"retry": "2000"}
    got = events_of(messages)
    # the lost-before-any-map pose (1) has no schema form; ids are the engine's
    assert [(e["id"], e["type"]) for e in got] == [
        (2, "pose"), (3, "tracking"), (4, "keyframe"), (5, "pose"),
        (6, "tracking"), (7, "frame_error"), (8, "pose"), (9, "session"),
    ]  # fmt: skip
    assert got[0] == {
        "id": 2,
        "type": "pose",
        "seq": 1,
        "t": t[1] / 1e9,
        "tracking": "ok",
        "T_w_c": T[1].tolist(),
    }
    assert got[1] == {"id": 3, "type": "tracking", "state": "ok", "reason": "initialised", "seq": 1}
    # the new keyframe with its own pose from the updates (keyframe 3's correction is not sent)
    assert got[2] == {
        "id": 4, "type": "keyframe", "kf_id": 7, "seq": 1, "t": t[1] / 1e9,
        "T_w_c": T[1].tolist(), "landmarks": 57,
    }  # fmt: skip
    assert got[4]["state"] == "weak" and got[4]["reason"] == "few PnP inliers"
    assert got[5] == {
        "id": 7, "type": "frame_error", "seq": 3, "reason": "frame seq 3: PipelineError: undecodable"
    }  # fmt: skip
    assert got[-1] == {"id": 9, "type": "session", "state": "closed", "detail": "the session was deleted"}
    assert r.text.endswith("\n\n")


@pytest.mark.timeout(60)
def test_events_resume_after_last_event_id(client: TestClient, fake: FakeResults) -> None:
    sid = create(client)
    fill(fake, sid)
    for last, first_sent in [(0, 2), (2, 3), (4, 5), (6, 7), (7, 8), (8, 9), (100, 101)]:
        timer = delete_later(client, fake, sid) if last == 100 else None
        if timer is None:
            # end each stream with a state change instead of a deletion: closed, drained first
            service(client).store.set_session_state(sid, "closed", owner=ANY_OWNER)
        r = client.get(f"/v1/sessions/{sid}/events", headers={"Last-Event-ID": str(last)})
        got = events_of(parse_sse(r.text))
        assert got[0]["id"] == first_sent and all(e["id"] > last for e in got)
        assert got[-1]["type"] == "session"
        if timer is not None:
            timer.join()
            assert got == [
                {"id": 101, "type": "session", "state": "closed", "detail": "the session was deleted"}
            ]
        else:
            assert got[-1] == {"id": 9, "type": "session", "state": "closed", "detail": None}
            service(client).store.set_session_state(sid, "open", owner=ANY_OWNER)


@pytest.mark.timeout(60)
def test_a_failed_session_ends_its_stream_with_a_failed_event(client: TestClient, fake: FakeResults) -> None:
    sid = create(client)
    fill(fake, sid)
    service(client).store.set_session_state(sid, "failed", owner=ANY_OWNER)
    got = events_of(parse_sse(client.get(f"/v1/sessions/{sid}/events").text))
    assert got[-1]["type"] == "session" and got[-1]["state"] == "failed" and got[-1]["detail"]
    assert fake.opened == [sid]  # the stream makes the session live (its events come back after a restart)


def test_events_too_old_to_resume_are_410(client: TestClient, fake: FakeResults) -> None:
    sid = create(client)
    log = fake.sessions[sid].log = RecordingLog(maxlen=3)
    for ev in canned_events(fake.sessions[sid].trajectory):
        log.append(ev)
    assert log.first_id == 6
    body = problem(client.get(f"/v1/sessions/{sid}/events", headers={"Last-Event-ID": "3"}), 410)
    assert "events 4 to 5 are no longer held" in body["detail"]
    assert body["type"].endswith("events-expired")


@pytest.mark.parametrize("value", ["abc", "-1", "1.5", str(2**63)])
def test_a_malformed_last_event_id_is_422(client: TestClient, value: str) -> None:
    sid = create(client)
    body = problem(client.get(f"/v1/sessions/{sid}/events", headers={"Last-Event-ID": value}), 422)
    assert body["errors"][0]["loc"] == ["header", "Last-Event-ID"]


# ------------------------------------------------------------------- event streams over real uvicorn
@pytest.fixture
def live(tmp_path: Path, fake: FakeResults) -> Iterator[tuple[ThreadedServer, FakeResults, Any]]:
    app = make_app(tmp_path, fake, poll_s=0.01, keepalive_s=0.3, check_s=0.05, batch=4)
    with ThreadedServer(app) as srv:
        yield srv, fake, app


@pytest.mark.timeout(60)
def test_events_arrive_live_with_keep_alives_in_bounded_batches(live: Any) -> None:
    srv, fake, _ = live
    sid = httpx.post(f"{srv.url}/v1/sessions", json=SETUPS["mono"]).json()["id"]
    traj = fake.sessions[sid].trajectory
    reader = Reader(f"{srv.url}/v1/sessions/{sid}/events")
    reader.start()
    reader.wait_for(lambda ms: any(m.get("comment") == "keep-alive" for m in ms))  # nothing yet: alive
    log = fake.sessions[sid].log
    for i in range(1, 31):  # events after the client connected reach it
        log.append(PoseEvent(i, i, int(traj.t_ns[i]), "ok", "tracked", traj.poses[i], 50))
    reader.wait_for(lambda ms: len(events_of(ms)) == 30)
    assert [e["id"] for e in events_of(reader.messages)] == list(range(1, 31))
    assert log.limits and set(log.limits) == {4} and log.largest_read <= 4  # never more than `batch`
    # a second client resumes after id 25
    resumed = Reader(f"{srv.url}/v1/sessions/{sid}/events", {"Last-Event-ID": "25"})
    resumed.start()
    resumed.wait_for(lambda ms: len(events_of(ms)) == 5)
    assert [e["id"] for e in events_of(resumed.messages)] == [26, 27, 28, 29, 30]
    assert httpx.delete(f"{srv.url}/v1/sessions/{sid}").status_code == 204
    for r in (reader, resumed):
        r.join(30)
        assert r.ended == "clean" and events_of(r.messages)[-1]["type"] == "session"


@pytest.mark.timeout(60)
def test_a_stream_ends_when_the_server_stops(
    tmp_path: Path, fake: FakeResults, monkeypatch: pytest.MonkeyPatch
) -> None:
    # uvicorn waits this long for open responses before it cancels them (then the lifespan closes)
    monkeypatch.setattr(server_module, "GRACEFUL_SHUTDOWN_S", 5)  # a clean end takes ~0.01 s of it
    before = set(threading.enumerate())
    app = make_app(tmp_path, fake, poll_s=0.01, keepalive_s=0.2, check_s=0.05)
    srv = ThreadedServer(app).start()
    sid = httpx.post(f"{srv.url}/v1/sessions", json=SETUPS["mono"]).json()["id"]
    reader = Reader(f"{srv.url}/v1/sessions/{sid}/events")
    reader.start()
    reader.wait_for(lambda ms: any("comment" in m for m in ms))
    srv.stop()
    reader.join(30)
    assert not reader.is_alive() and reader.ended is not None, reader.ended
    # the server told the app that shutdown began (app.state.stopping): the stream ended with a word,
    # not cut by uvicorn at its graceful-shutdown timeout
    assert reader.ended == "clean", reader.ended
    assert reader.messages[-1] == {
        "comment": "the service is stopping; reconnect with Last-Event-ID to resume"
    }
    assert not srv._thread.is_alive()
    assert fake.closed  # the server got through its shutdown: the lifespan closed the hooks
    # no thread of the server is left (uvicorn's, the event loop's executor); an idle AnyIO worker ends a
    # moment after its loop closed (seen once in a clean-clone run on a loaded machine): given 5 s to
    left = [t for t in threading.enumerate() if t not in before]
    for t in left:
        t.join(timeout=5.0)
    assert [t.name for t in left if t.is_alive()] == []


@pytest.mark.timeout(60)
def test_a_stream_ends_cleanly_once_told_the_service_is_stopping(tmp_path: Path, fake: FakeResults) -> None:
    stopping = threading.Event()
    app = make_app(tmp_path, fake, poll_s=0.01, keepalive_s=0.2, check_s=0.05, stopping=stopping)
    with ThreadedServer(app) as srv:
        sid = httpx.post(f"{srv.url}/v1/sessions", json=SETUPS["mono"]).json()["id"]
        fill(fake, sid)
        reader = Reader(f"{srv.url}/v1/sessions/{sid}/events")
        reader.start()
        reader.wait_for(lambda ms: len(events_of(ms)) == 7)
        stopping.set()  # what the server's owner does before uvicorn waits for open responses
        reader.join(30)
        assert reader.ended == "clean"
        assert reader.messages[-1] == {
            "comment": "the service is stopping; reconnect with Last-Event-ID to resume"
        }
        assert [e["id"] for e in events_of(reader.messages)] == [2, 3, 4, 5, 6, 7, 8]  # no session event


def test_an_inertial_pose_says_whether_the_imu_covered_it_and_late_samples_are_an_event() -> None:
    """Pose events of a session that fuses the IMU carry imu_covered (a visual session's have no such
    member, as before); a samples event says how many late samples reached the pipeline and were dropped."""
    from api.routes_events import sse_message
    from api.schemas import SamplesEvent as SamplesModel
    from slam_service.service.engine import SamplesEvent

    T = np.eye(4)
    for covered in (True, False):
        message = sse_message(PoseEvent(3, 2, 1_500_000_000, "ok", "", T, 80, covered))
        assert message is not None
        (ev,) = events_of(parse_sse(message))
        assert ev == {"id": 3, "type": "pose", "seq": 2, "t": 1.5, "tracking": "ok", "T_w_c": T.tolist(),
                      "imu_covered": covered}  # fmt: skip
    visual = sse_message(PoseEvent(3, 2, 1_500_000_000, "ok", "", T, 80))
    assert visual is not None and "imu_covered" not in visual
    message = sse_message(SamplesEvent(4, 10, "imu", 9, 3, "9 imu samples ...; 3 not used: older"))
    assert message is not None and message.startswith("id: 4\nevent: samples\n")
    (ev,) = events_of(parse_sse(message))
    assert SamplesModel.model_validate(ev).model_dump() == {
        "id": 4, "type": "samples", "seq": 10, "stream": "imu", "late": 9, "dropped": 3,
        "reason": "9 imu samples ...; 3 not used: older",
    }  # fmt: skip


def test_a_closed_loop_is_an_event() -> None:
    from api.routes_events import sse_message
    from api.schemas import LoopEvent as LoopModel
    from slam_service.service.engine import LoopEvent

    message = sse_message(LoopEvent(7, 120, 6_000_000_000, 21, 2, 1_150_000_000, 124, 119, 0.065, 2.27))
    assert message is not None and message.startswith("id: 7\nevent: loop\n")
    (ev,) = events_of(parse_sse(message))
    assert LoopModel.model_validate(ev).model_dump() == {
        "id": 7, "type": "loop", "seq": 120, "t": 6.0, "kf_id": 21, "loop_kf_id": 2, "loop_t": 1.15,
        "inliers": 124, "fused": 119, "correction_m": 0.065, "correction_deg": 2.27,
    }  # fmt: skip
