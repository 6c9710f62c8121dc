"""A fake of the session manager as the result routes see it (``api.engine_calls.ResultSource`` and the
session hooks) over canned data: a random trajectory with keyframes, landmarks seen by those keyframes
through the session's camera, and an EventLog that records how it is read; with the app, session and
Server-Sent Events helpers the result and event route tests share."""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from pydantic import TypeAdapter
from scipy.spatial.transform import Rotation

from api.problems import PROBLEM_JSON
from api.routes_events import EventStreamOptions, configure_event_streams
from api.routes_results import results_router
from api.schemas import Event
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.messages import Trajectory
from slam_service.service.engine import (
    EngineInfo,
    EngineStatus,
    Estimate,
    FrameErrorEvent,
    KeyframeEvent,
    KeyframeMap,
    MapPoints,
    PoseCovariances,
    PoseEvent,
    TrackingEvent,
    camera_from_document,
)
from slam_service.service.engine import Event as EngineEvent
from slam_service.service.event_log import EventLog
from slam_service.service.store import ANY_OWNER, SessionRecord

FloatArray = NDArray[np.float64]
EVENTS = TypeAdapter(Event)


def camera(**kw: Any) -> dict[str, Any]:
    cam: dict[str, Any] = {
        "model": "pinhole",
        "width": 64,
        "height": 48,
        "intrinsics": {"fu": 50.0, "fv": 52.0, "cu": 31.5, "cv": 23.5},
    }
    cam.update(kw)
    return cam


SETUPS: dict[str, dict[str, Any]] = {
    "mono": {"sensor": "mono", "cameras": [camera()]},
    "rgbd": {"sensor": "rgbd", "cameras": [camera()], "depth": {"scale": 1000.0}},
    "skewed": {
        "sensor": "mono",
        "cameras": [camera(intrinsics={"fu": 50.0, "fv": 50.0, "cu": 31.5, "cv": 23.5, "skew": 0.5})],
    },
}


# ------------------------------------------------------------------------------------ canned data
def random_trajectory(rng: np.random.Generator, n: int, t0_ns: int = 1_000_000_000) -> Trajectory:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, rng=rng).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)
    return Trajectory(t0_ns + 33_333_333 * np.arange(n, dtype=np.int64), T)


def canned_events(traj: Trajectory) -> list[EngineEvent]:
    """What a worker emits: poses (one lost before any map), a tracking change, a keyframe with an
    earlier keyframe's correction, a frame error."""
    t, T = traj.t_ns, traj.poses
    return [
        PoseEvent(1, 0, int(t[0]), "lost", "initialisation needs depth", None, 0),
        PoseEvent(2, 1, int(t[1]), "ok", "initialised", T[1], 120),
        TrackingEvent(3, 1, "ok", "initializing", "initialised"),
        KeyframeEvent(4, 1, int(t[1]), 7, np.array([3, 7]), np.stack([T[0], T[1]]), 57),
        PoseEvent(5, 2, int(t[2]), "weak", "few PnP inliers", T[2], 14),
        TrackingEvent(6, 2, "weak", "ok", "few PnP inliers"),
        FrameErrorEvent(7, 3, "frame seq 3: PipelineError: undecodable"),
        PoseEvent(8, 4, int(t[4]), "ok", "tracked", T[4], 99),
    ]


class RecordingLog(EventLog):
    """An EventLog that records the ``limit`` of every read (the stream must always bound it)."""

    def __init__(self, maxlen: int = 10_000) -> None:
        super().__init__(maxlen)
        self.limits: list[int | None] = []
        self.largest_read = 0

    def after(self, after_id: int = 0, *, timeout: float = 0.0, limit: int | None = None) -> list[Any]:
        out = super().after(after_id, timeout=timeout, limit=limit)
        self.limits.append(limit)
        self.largest_read = max(self.largest_read, len(out))
        return out


def observed_map(
    session: SessionRecord,
    kf_ids: NDArray[np.int64],
    t_ns: NDArray[np.int64],
    T_w_c: FloatArray,
    points: MapPoints,
) -> KeyframeMap:
    """Keyframes that observe every landmark in front of them and inside the image, at its projection
    through the session's camera (geometry.camera: the OpenCV pixel convention)."""
    cam, _ = camera_from_document(session.setup["cameras"][0])
    obs_image, obs_point, obs_uv = [], [], []
    for k, T in enumerate(T_w_c):
        p_c = (points.p_w - T[:3, 3]) @ T[:3, :3]  # R_c_w (p_w - p_w_c), row vectors
        uv, ok = cam.project(p_c)
        ok &= p_c[:, 2] > 0.1
        obs_image.append(np.full(int(ok.sum()), k, np.int64))
        obs_point.append(np.flatnonzero(ok).astype(np.int64))
        obs_uv.append(uv[ok])
    return KeyframeMap(
        cam,
        kf_ids.astype(np.int64),
        t_ns.astype(np.int64),
        T_w_c,
        points,
        np.concatenate(obs_image),
        np.concatenate(obs_point),
        np.concatenate(obs_uv),
    )


@dataclass
class Canned:
    estimate: Estimate
    trajectory: Trajectory
    keyframes: Trajectory
    landmarks: MapPoints
    log: RecordingLog
    kmap: KeyframeMap
    covariances: PoseCovariances | None = None  # the keyframes' (random SPD; the last keyframe has none)
    restoring: bool = False


@dataclass
class FakeResults:
    """The session hooks and result source of ``sessions.SessionManager``, over canned data."""

    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(7))
    sessions: dict[str, Canned] = field(default_factory=dict)
    error: Exception | None = None
    opened: list[str] = field(default_factory=list)
    closed: bool = False
    events_served: threading.Event = field(default_factory=threading.Event)  # set by events()

    def session_created(self, session: SessionRecord) -> None:
        traj = random_trajectory(self.rng, 40)
        kf = np.array([0, 9, 20, 33])
        ids = self.rng.permutation(300)[:200].astype(np.int64) + 5  # unsorted, as a map may hold them
        p_w = self.rng.uniform(-5.0, 5.0, size=(200, 3))
        colour = self.rng.integers(0, 256, size=(200, 3), dtype=np.uint8)
        est = Estimate(session.id, "initializing")
        log = RecordingLog()
        points = MapPoints(ids, p_w, colour)
        kmap = observed_map(session, kf, traj.t_ns[kf], traj.poses[kf], points)
        A = self.rng.normal(size=(kf.size - 1, 6, 6)) * 1e-2
        covs = PoseCovariances(traj.t_ns[kf[:-1]], A @ np.swapaxes(A, 1, 2) + 1e-6 * np.eye(6))
        self.sessions[session.id] = Canned(
            est, traj, Trajectory(traj.t_ns[kf], traj.poses[kf]), points, log, kmap, covs
        )

    def frame_committed(self, session_id: str, seq: int) -> None:
        pass

    def session_deleted(self, session_id: str) -> None:
        gone = self.sessions.pop(session_id, None)
        if gone is not None:
            gone.log.close()

    def close(self) -> None:
        self.closed = True

    def _get(self, session_id: str) -> Canned:
        if self.error is not None:
            raise self.error
        return self.sessions[session_id]

    def open(self, session_id: str) -> EngineInfo:
        self._get(session_id)
        self.opened.append(session_id)
        return EngineInfo(session_id, 1234, "rgbd")

    def status(self, session_id: str) -> EngineStatus:
        s = self._get(session_id)
        return EngineStatus(
            session_id, 1234, True, 39, 12 if s.restoring else 39, 40, 0, 0, 0, s.log.last_id,
            s.restoring, "pending" if s.restoring else "none", 30 if s.restoring else None,
        )  # fmt: skip

    def estimate(self, session_id: str) -> Estimate:
        return self._get(session_id).estimate

    def trajectory(self, session_id: str, *, keyframes: bool = False) -> Trajectory:
        s = self._get(session_id)
        return s.keyframes if keyframes else s.trajectory

    def landmarks(self, session_id: str) -> MapPoints:
        return self._get(session_id).landmarks

    def keyframe_map(self, session_id: str) -> KeyframeMap:
        return self._get(session_id).kmap

    def keyframe_covariances(self, session_id: str) -> PoseCovariances:
        covs = self._get(session_id).covariances
        assert covs is not None
        return covs

    def events(self, session_id: str) -> EventLog:
        log = self._get(session_id).log
        self.events_served.set()
        return log


def make_app(tmp_path: Path, fake: FakeResults | None, **stream_options: Any) -> Any:
    app = build_service_app(
        Settings(data_dir=tmp_path / "data"),
        routers=(results_router,),
        hooks_factory=None if fake is None else (lambda _state: fake),
    )
    if stream_options:
        configure_event_streams(app, EventStreamOptions(**stream_options))
    return app


def service(c: TestClient) -> ServiceState:
    state: ServiceState = c.app.state.service  # type: ignore[attr-defined]
    return state


def create(c: TestClient, kind: str = "mono", headers: dict[str, str] | None = None) -> str:
    r = c.post("/v1/sessions", json=SETUPS[kind], headers=headers or {})
    assert r.status_code == 201, r.text
    sid: str = r.json()["id"]
    return sid


def problem(r: httpx.Response, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    body: dict[str, Any] = r.json()
    assert body["status"] == status and body["detail"]
    return body


def parse_sse(text: str) -> list[dict[str, Any]]:
    """Messages of a text/event-stream body (HTML standard, 9.2.6): fields per message; comments kept."""
    out: list[dict[str, Any]] = []
    msg: dict[str, Any] = {}
    for line in text.split("\n"):
        if line == "":
            if msg:
                out.append(msg)
            msg = {}
        elif line.startswith(":"):
            out.append({"comment": line[1:].strip()})
        else:
            name, _, value = line.partition(":")
            msg[name] = value[1:] if value.startswith(" ") else value
    return out


def events_of(messages: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The data of the messages with an id, checked against ``api.schemas.Event`` and the SSE lines."""
    out = []
    for m in messages:
        if "data" not in m:
            continue
        data = json.loads(m["data"])
        EVENTS.validate_python(data)
        assert m["id"] == str(data["id"]) and m["event"] == data["type"]
        out.append(data)
    return out


def delete_later(c: TestClient, fake: FakeResults, sid: str) -> threading.Thread:
    """Delete the session as the DELETE route does (hooks, then rows and files), from another thread, once
    the events route holds the session's log (a deletion from then on ends the stream after its events)."""
    state = service(c)
    fake.events_served.clear()

    def go() -> None:
        assert fake.events_served.wait(30)
        state.session_deleted(sid)
        state.frames.delete_session(sid, owner=ANY_OWNER)

    thread = threading.Thread(target=go)
    thread.start()
    return thread


class Reader(threading.Thread):
    """Reads an event stream in a thread: messages as they arrive, and how the stream ended."""

    def __init__(self, url: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(daemon=True)
        self.url, self.headers = url, headers or {}
        self.messages: list[dict[str, Any]] = []
        self.arrived = threading.Condition()
        self.ended: str | None = None

    def run(self) -> None:
        buf = ""
        try:
            with httpx.stream("GET", self.url, headers=self.headers, timeout=60) as r:
                assert r.status_code == 200
                for chunk in r.iter_text():
                    buf += chunk
                    *complete, buf = buf.split("\n\n")
                    with self.arrived:
                        for block in complete:
                            self.messages.extend(parse_sse(block + "\n\n"))
                        self.arrived.notify_all()
            self.ended = "clean"
        except httpx.HTTPError as e:
            self.ended = type(e).__name__
        with self.arrived:
            self.arrived.notify_all()

    def wait_for(self, pred: Any, timeout: float = 30.0) -> None:
        with self.arrived:
            assert self.arrived.wait_for(lambda: pred(self.messages) or self.ended is not None, timeout)
        assert pred(self.messages), (self.messages, self.ended)
