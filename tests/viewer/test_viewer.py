"""The web viewer (the viewer in headless Chromium).

The routes are checked with TestClient (content types, ETags, gzip, cache policy, no path traversal, the
CSP hash of the import map). The page runs in Debian's chromium driven by Playwright against a real uvicorn
on loopback serving :func:`api.app.create_app` with the viewer mounted and fake, schema-valid /v1 routes
(models of api/schemas.py; a simulated trajectory, seeded landmarks, an SSE endpoint fed by the test).
Oracles: the served JSON (the page's state and its GPU buffers equal it), scipy's quaternion -> matrix
(keyframe frusta), and landmark pixels predicted in numpy from the camera matrices (3D) or from the
documented top-view formula (2D), read back from a decoded screenshot.

Skips when /usr/bin/chromium or playwright is missing, unless SLAM_REQUIRE_SHARED_DATA=1 (CI): then fails.
"""

from __future__ import annotations

import asyncio
import base64
import gzip
import hashlib
import http.client
import json
import math
import os
import re
import threading
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import pytest
import uvicorn
from fastapi import APIRouter, FastAPI, Header, Query, Request
from fastapi.responses import StreamingResponse
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from api.app import create_app
from api.problems import ApiError
from api.routes_viewer import (
    MAX_ASSET_BYTES,
    VIEWER_DIR,
    ViewerError,
    load_assets,
    mount_viewer,
    page_csp,
    viewer_router,
)
from api.schemas import (
    KeyframeEvent,
    MapPoint,
    MapQuery,
    MapResponse,
    Pose,
    PoseEvent,
    Session,
    SessionCreate,
    SessionEvent,
    SessionList,
    TrackingEvent,
    TrajectoryPose,
    TrajectoryResponse,
    ns_to_seconds,
)
from api.settings import Settings

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
NO_WEBGL_ARGS = ["--disable-webgl", "--disable-3d-apis"]
VIEWPORT = {"width": 1100, "height": 720}
WALK, DONE = "walk-1", "done-2"
KEY = "viewer-test-key-0123456789"
N_POSES, KF_EVERY, N_LANDMARKS, N_GREY = 60, 10, 150, 20
T0_NS = 1_500_000_000_000_000_000
DT_NS = 33_333_333
NO_RGB = 176  # viewer.js: the grey of a landmark without a colour
TIMEOUT_MS = 60_000  # software WebGL on a loaded 2-core machine can be slow


# ------------------------------------------------------------------------------------- the fake world
def simulated_pose(i: int) -> tuple[NDArray[np.float64], Rotation]:
    """Frame i of a camera walking a wobbly circle of radius 2 m, looking along its path (y down)."""
    a = 2 * math.pi * i / 80
    p = np.array([2.0 * math.cos(a), -0.3 - 0.1 * math.sin(3 * a), 2.0 * math.sin(a)])
    R = Rotation.from_rotvec([0.0, -a, 0.0]) * Rotation.from_rotvec([0.08 * math.sin(2 * a), 0.0, 0.0])
    return p, R


def T_of(i: int) -> list[list[float]]:
    p, R = simulated_pose(i)
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    T[:3, 3] = p
    return [[float(x) for x in row] for row in T]


def trajectory_pose(i: int, kf_id: int | None = None) -> TrajectoryPose:
    p, R = simulated_pose(i)
    t_ns = T0_NS + i * DT_NS
    q = R.as_quat(scalar_first=True)
    return TrajectoryPose(
        t=ns_to_seconds(t_ns),
        t_ns=t_ns,
        position=[float(x) for x in p],
        quaternion=[float(x) for x in q],
        kf_id=kf_id,
    )


def make_landmarks(rng: np.random.Generator, first_id: int, n: int, n_grey: int) -> list[MapPoint]:
    r = rng.uniform(2.6, 4.0, n)
    a = rng.uniform(0.0, 2 * math.pi, n)
    y = rng.uniform(-1.2, 0.4, n)
    rgb = rng.integers(70, 256, (n, 3))
    grey = set(rng.choice(n, n_grey, replace=False).tolist()) if n_grey else set()
    return [
        MapPoint(
            id=first_id + k,
            xyz=[float(r[k] * math.cos(a[k])), float(y[k]), float(r[k] * math.sin(a[k]))],
            rgb=None if k in grey else [int(c) for c in rgb[k]],
        )
        for k in range(n)
    ]


def setup(name: str) -> SessionCreate:
    return SessionCreate.model_validate(
        {
            "sensor": "mono",
            "name": name,
            "cameras": [
                {
                    "model": "pinhole",
                    "width": 640,
                    "height": 480,
                    "intrinsics": {"fu": 500.0, "fv": 500.0, "cu": 319.5, "cv": 239.5},
                }
            ],
        }
    )


@dataclass
class FakeSession:
    resource: Session
    poses: list[TrajectoryPose]
    keyframes: list[TrajectoryPose]
    landmarks: list[MapPoint]
    events: list[Any] = field(default_factory=list)
    tracking: str = "ok"


class World:
    """What the fake /v1 routes serve; the test thread changes it while the server thread reads it."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self.lock:
            rng = np.random.default_rng(20261214)
            created = "2026-12-14T10:00:00Z"
            walk = Session.model_validate(
                {
                    "id": WALK,
                    "state": "open",
                    "setup": setup("Walk around").model_dump(),
                    "frames": N_POSES,
                    "created_at": created,
                    "updated_at": created,
                }
            )
            done = Session.model_validate(
                {
                    "id": DONE,
                    "state": "closed",
                    "setup": setup("Finished run").model_dump(),
                    "frames": 3,
                    "created_at": "2026-12-14T11:00:00Z",
                    "updated_at": "2026-12-14T11:05:00Z",
                }
            )
            self.sessions = {
                WALK: FakeSession(
                    walk,
                    [trajectory_pose(i) for i in range(N_POSES)],
                    [trajectory_pose(i, i // KF_EVERY) for i in range(0, N_POSES, KF_EVERY)],
                    make_landmarks(rng, 0, N_LANDMARKS, N_GREY),
                ),
                DONE: FakeSession(
                    done,
                    [trajectory_pose(i) for i in range(3)],
                    [trajectory_pose(0, 0)],
                    make_landmarks(rng, 0, 10, 0),
                    events=[SessionEvent(id=1, state="closed")],
                ),
            }
            self.rng = rng
            self.required_key: str | None = None
            self.drop_after: int | None = None  # end the events response after this many events, once
            self.dropped = False
            self.last_event_ids: list[str | None] = []
            self.keys_seen: list[str | None] = []
            self.paths: list[str] = []

    # --------------------------------------------------------------------------- what the test does
    def next_id(self, s: FakeSession) -> int:
        return (s.events[-1].id if s.events else 0) + 1

    def publish_pose(self, i: int, tracking: str = "ok") -> PoseEvent:
        """Frame i tracked: its pose event, and the pose joins the trajectory (as a real server's)."""
        with self.lock:
            s = self.sessions[WALK]
            tp = trajectory_pose(i)
            ev = PoseEvent(id=self.next_id(s), seq=i, t=tp.t, tracking=tracking, T_w_c=T_of(i))  # type: ignore[arg-type]
            s.poses.append(tp)
            s.events.append(ev)
            return ev

    def publish(self, make: Any) -> Any:
        with self.lock:
            s = self.sessions[WALK]
            ev = make(self.next_id(s))
            s.events.append(ev)
            return ev

    def add_landmarks(self, n: int) -> None:
        with self.lock:
            s = self.sessions[WALK]
            s.landmarks += make_landmarks(self.rng, len(s.landmarks), n, 0)

    def events_after(self, sid: str, after: int) -> list[Any]:
        with self.lock:
            return [e for e in self.sessions[sid].events if e.id > after]


def fake_api(world: World) -> APIRouter:
    """The /v1 routes the viewer calls, answering models of api/schemas.py."""
    router = APIRouter()

    def check(request: Request, sid: str | None = None) -> FakeSession | None:
        key = request.headers.get("x-api-key")
        world.keys_seen.append(key)
        world.paths.append(str(request.url))
        if world.required_key is not None and key != world.required_key:
            raise ApiError.unauthorized("X-API-Key is missing or not a key of this server")
        if sid is None:
            return None
        if sid not in world.sessions:
            raise ApiError.not_found(f"session {sid} does not exist")
        return world.sessions[sid]

    @router.get("/sessions", response_model=SessionList)
    async def sessions(request: Request) -> SessionList:
        check(request)
        return SessionList(sessions=[s.resource for s in world.sessions.values()])

    @router.get("/sessions/{sid}", response_model=Session)
    async def session(sid: str, request: Request) -> Session:
        s = check(request, sid)
        assert s is not None
        return s.resource

    @router.get("/sessions/{sid}/trajectory", response_model=TrajectoryResponse)
    async def trajectory(
        sid: str, request: Request, format: str = "json", keyframes: bool = False
    ) -> TrajectoryResponse:
        s = check(request, sid)
        assert s is not None and format == "json"
        with world.lock:
            poses = list(s.keyframes if keyframes else s.poses)
        return TrajectoryResponse(session_id=sid, keyframes=keyframes, poses=poses)

    @router.get("/sessions/{sid}/map", response_model=MapResponse)
    async def map_(sid: str, request: Request, q: Annotated[MapQuery, Query()]) -> MapResponse:
        s = check(request, sid)
        assert s is not None and q.format == "json"
        with world.lock:
            pts = list(s.landmarks)
        shown = pts[: q.effective_limit]
        return MapResponse(session_id=sid, total=len(pts), truncated=len(shown) < len(pts), points=shown)

    @router.get("/sessions/{sid}/pose", response_model=Pose)
    async def pose(sid: str, request: Request) -> Pose:
        s = check(request, sid)
        assert s is not None
        with world.lock:
            last = s.poses[-1]
            seq = len(s.poses) - 1
        return Pose(session_id=sid, tracking=s.tracking, seq=seq, t=last.t, t_ns=last.t_ns, T_w_c=T_of(seq))  # type: ignore[arg-type]

    @router.get("/sessions/{sid}/events")
    async def events(
        sid: str, request: Request, last_event_id: Annotated[str | None, Header()] = None
    ) -> StreamingResponse:
        check(request, sid)
        world.last_event_ids.append(last_event_id)
        start = int(last_event_id) if last_event_id and last_event_id.isdigit() else 0

        async def stream() -> AsyncIterator[str]:
            after, sent = start, 0
            yield "retry: 150\n\n"
            while True:
                for ev in world.events_after(sid, after):
                    yield f"id: {ev.id}\nevent: {ev.type}\ndata: {ev.model_dump_json()}\n\n"
                    after, sent = ev.id, sent + 1
                    if world.drop_after is not None and sent >= world.drop_after and not world.dropped:
                        world.dropped = True
                        return  # the connection drops; the client resumes with Last-Event-ID
                    if ev.type == "session" and ev.state in ("closed", "failed"):
                        return
                if await request.is_disconnected():
                    return
                await asyncio.sleep(0.02)

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
        )

    return router


def build_app(world: World, tmp: Path) -> FastAPI:
    app = create_app(Settings(data_dir=tmp), routers=[fake_api(world)])
    mount_viewer(app)
    return app


# --------------------------------------------------------------------------------------- fixtures
def _require_browser() -> Any:
    problems = []
    if not CHROMIUM.exists():
        problems.append(f"{CHROMIUM} is missing (apt-get install chromium)")
    sync_api: Any = None
    try:
        from playwright import sync_api
    except ImportError:
        problems.append("the playwright package is missing (pip install playwright)")
    if problems:
        msg = "; ".join(problems)
        if os.environ.get("SLAM_REQUIRE_SHARED_DATA", "") == "1":
            pytest.fail(f"SLAM_REQUIRE_SHARED_DATA=1 but {msg}")
        pytest.skip(msg)
    return sync_api


@dataclass
class Server:
    url: str
    world: World


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    world = World()
    app = build_app(world, tmp_path_factory.mktemp("data"))
    config = uvicorn.Config(
        app, host="127.0.0.1", port=0, log_level="warning", timeout_graceful_shutdown=2, lifespan="on"
    )
    srv = uvicorn.Server(config)
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not srv.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    port = srv.servers[0].sockets[0].getsockname()[1]
    yield Server(f"http://127.0.0.1:{port}", world)
    srv.should_exit = True
    thread.join(10)


@pytest.fixture(scope="module")
def playwright_() -> Iterator[Any]:
    sync_api = _require_browser()
    with sync_api.sync_playwright() as pw:
        yield pw


@pytest.fixture(scope="module")
def browser(playwright_: Any) -> Iterator[Any]:
    b = playwright_.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    yield b
    b.close()


@pytest.fixture(scope="module")
def browser_no_webgl(playwright_: Any) -> Iterator[Any]:
    b = playwright_.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS + NO_WEBGL_ARGS)
    yield b
    b.close()


@dataclass
class Page:
    page: Any
    requests: list[str]
    problems: list[str]  # console errors and uncaught exceptions


def open_page(browser: Any, server: Server, query: str) -> Page:
    ctx = browser.new_context(viewport=VIEWPORT, device_scale_factor=1)
    page = ctx.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    out = Page(page, [], [])
    page.on("request", lambda r: out.requests.append(r.url))
    page.on("console", lambda m: out.problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: out.problems.append(f"uncaught: {e}"))
    page.goto(server.url + "/viewer" + query)
    return out


@pytest.fixture
def world(server: Server) -> World:
    server.world.reset()
    return server.world


def state(p: Page) -> dict[str, Any]:
    return p.page.evaluate("() => window.viewerState")  # type: ignore[no-any-return]


def wait_loaded(p: Page) -> dict[str, Any]:
    p.page.wait_for_function(
        "() => window.viewerState && window.viewerState.loaded && window.viewerState.renders > 0"
    )
    wait_rendered(p)
    return state(p)


def wait_rendered(p: Page) -> None:
    """Until the page has drawn everything it was given (a change is drawn one frame later)."""
    p.page.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")
    p.page.evaluate("() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)))")


def status(p: Page, name: str) -> str:
    return p.page.get_attribute(f"#status-{name}", "data-value")  # type: ignore[no-any-return]


def view_attr(p: Page, name: str) -> int:
    return int(p.page.get_attribute("#view", f"data-{name}"))


def screenshot(p: Page) -> NDArray[np.uint8]:
    png = p.page.locator("#view canvas").screenshot()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return np.ascontiguousarray(img[:, :, ::-1], dtype=np.uint8)  # RGB


# ------------------------------------------------------------------------------------------- oracles
def served_landmarks(world: World) -> tuple[list[int], NDArray[np.float64], NDArray[np.int64]]:
    pts = world.sessions[WALK].landmarks
    rgb = np.array([p.rgb if p.rgb is not None else [NO_RGB] * 3 for p in pts])
    return [p.id for p in pts], np.array([p.xyz for p in pts]), rgb


def isolated(px: NDArray[np.float64], radius: float) -> NDArray[np.bool_]:
    d = np.linalg.norm(px[:, None, :] - px[None, :, :], axis=-1)
    np.fill_diagonal(d, np.inf)
    return np.asarray(d.min(axis=1) > radius)


def colour_hits(img: NDArray[np.uint8], px: NDArray[np.float64], rgb: NDArray[np.int64], tol: int) -> float:
    """Fraction of the isolated, on-screen points whose centre pixel has their colour."""
    h, w = img.shape[:2]
    ij = np.floor(px).astype(int)
    ok = (ij[:, 0] >= 2) & (ij[:, 0] < w - 2) & (ij[:, 1] >= 2) & (ij[:, 1] < h - 2) & isolated(px, 4.0)
    assert ok.sum() >= 30, f"only {ok.sum()} landmarks fall isolated inside the picture"
    got = img[ij[ok, 1], ij[ok, 0]].astype(int)
    return float(np.mean(np.all(np.abs(got - rgb[ok]) <= tol, axis=1)))


def project_3d(
    debug: dict[str, Any], xyz: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Pixel coordinates of world points through the page's camera (three.js stores column-major)."""
    V = np.array(debug["view"]).reshape(4, 4).T
    P = np.array(debug["projection"]).reshape(4, 4).T
    rel = np.c_[xyz - np.array(debug["origin"]), np.ones(len(xyz))]
    clip = rel @ (P @ V).T
    ndc = clip[:, :3] / clip[:, 3:]
    px = np.c_[(ndc[:, 0] + 1) / 2 * debug["width"], (1 - ndc[:, 1]) / 2 * debug["height"]]
    return px, (clip[:, 3] > 0) & (np.abs(ndc[:, 2]) < 1)


def project_top(debug: dict[str, Any], xyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """render2d.js's documented top view: u = (p - o).right, v = (p - o).forward, then pixels."""
    rel = xyz - np.array(debug["origin"])
    u = rel @ np.array(debug["up"]["right"])
    v = rel @ np.array(debug["up"]["forward"])
    return np.c_[
        debug["width"] / 2 + (u - debug["cx"]) * debug["scale"],
        debug["height"] / 2 - (v - debug["cy"]) * debug["scale"],
    ]


# ------------------------------------------------------------------------------------ routes alone
@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    with TestClient(build_app(World(), tmp_path)) as c:
        yield c


def test_page_and_assets_are_served_with_types_and_cache_headers(client: TestClient) -> None:
    r = client.get("/viewer")
    assert r.status_code == 200 and r.headers["content-type"] == "text/html; charset=utf-8"
    assert r.headers["cache-control"] == "no-cache" and r.headers["x-content-type-options"] == "nosniff"
    assert 'id="status-frames"' in r.text and 'id="view"' in r.text
    expect = {
        "viewer.js": "text/javascript; charset=utf-8",
        "viewer.css": "text/css; charset=utf-8",
        "vendor/three-0.187.0/three.module.min.js": "text/javascript; charset=utf-8",
        "vendor/three-0.187.0/OrbitControls.js": "text/javascript; charset=utf-8",
        "vendor/three-0.187.0/LICENSE": "text/plain; charset=utf-8",
    }
    for path, ctype in expect.items():
        a = client.get(f"/viewer/assets/{path}", headers={"Accept-Encoding": "identity"})
        assert a.status_code == 200 and a.headers["content-type"] == ctype, path
        assert a.content == (VIEWER_DIR / path).read_bytes()
        assert a.headers["etag"] == '"' + hashlib.sha256(a.content).hexdigest()[:32] + '"'
        vendored = path.startswith("vendor/three-0.187.0/")
        assert a.headers["cache-control"] == (
            "public, max-age=31536000, immutable" if vendored else "no-cache"
        )
        # revalidation answers 304 without a body, also for a weak or listed tag
        for inm in (a.headers["etag"], "W/" + a.headers["etag"], '"other", ' + a.headers["etag"], "*"):
            n = client.get(
                f"/viewer/assets/{path}", headers={"If-None-Match": inm, "Accept-Encoding": "identity"}
            )
            assert n.status_code == 304 and n.content == b"", (path, inm)
        assert client.get(f"/viewer/assets/{path}", headers={"If-None-Match": '"x"'}).status_code == 200
    # three.js r187 and its licence are what is vendored
    three = (VIEWER_DIR / "vendor/three-0.187.0/three.module.min.js").read_bytes()
    assert b'="187"' in three and b"SPDX-License-Identifier: MIT" in three
    assert "MIT License" in (VIEWER_DIR / "vendor/three-0.187.0/LICENSE").read_text()


def test_gzip_is_negotiated(client: TestClient) -> None:
    path = "/viewer/assets/vendor/three-0.187.0/three.module.min.js"
    raw = (VIEWER_DIR / path.removeprefix("/viewer/assets/")).read_bytes()
    # httpx decodes gzip itself; read the wire bytes through a streamed response
    with client.stream("GET", path, headers={"Accept-Encoding": "gzip"}) as r:
        wire = b"".join(r.iter_raw())
        assert r.headers["content-encoding"] == "gzip" and r.headers["vary"] == "Accept-Encoding"
        etag = r.headers["etag"]
    assert gzip.decompress(wire) == raw and len(wire) < len(raw) / 2
    assert etag.endswith('-gz"')
    assert client.get(path, headers={"Accept-Encoding": "gzip", "If-None-Match": etag}).status_code == 304
    for ae in ("identity", "gzip;q=0", "br", "*;q=0"):
        r2 = client.get(path, headers={"Accept-Encoding": ae})
        assert "content-encoding" not in r2.headers and r2.content == raw, ae
    assert client.get(path, headers={"Accept-Encoding": "br, *;q=0.5"}).headers["content-encoding"] == "gzip"


def test_no_path_traversal_and_unknown_files_are_404_problems(server: Server) -> None:
    # http.client sends the path as written (httpx would normalise the dot segments away)
    host, port = server.url.removeprefix("http://").split(":")
    secrets = [(VIEWER_DIR.parent / "routes_viewer.py").read_bytes(), b"root:x:0:0"]
    for bad in (
        "../routes_viewer.py",
        "..%2Froutes_viewer.py",
        "%2e%2e/routes_viewer.py",
        "vendor/../../routes_viewer.py",
        "vendor/three-0.187.0/../../../routes_viewer.py",
        "/etc/passwd",
        "%2Fetc%2Fpasswd",
        "..%5Croutes_viewer.py",
        "....//routes_viewer.py",
        "index.html",  # the page has one address: /viewer
        "viewer.js%00.png",
        "nope.js",
        "vendor",
        "vendor/",
    ):
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("GET", f"/viewer/assets/{bad}")
        r = conn.getresponse()
        body = r.read()
        conn.close()
        assert r.status == 404, bad
        assert r.getheader("content-type") == "application/problem+json", bad
        assert "is not a file of the viewer" in json.loads(body)["detail"], bad
        assert not any(secret[:200] in body for secret in secrets), bad


def test_page_query_is_validated(client: TestClient) -> None:
    assert client.get("/viewer?session=walk-1&limit=5000&renderer=2d").status_code == 200
    for q in ("session=..%2Fx", "session=" + "a" * 65, "limit=0", "limit=x", "renderer=vr"):
        r = client.get("/viewer?" + q)
        assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json", q
    assert client.get("/openapi.json").json()["paths"].keys().isdisjoint({"/viewer", "/viewer/assets/{path}"})


def test_csp_allows_exactly_the_inline_import_map(client: TestClient) -> None:
    r = client.get("/viewer")
    csp = r.headers["content-security-policy"]
    maps = re.findall(r'<script type="importmap">(.*?)</script>', r.text, re.S)
    assert len(maps) == 1
    digest = base64.b64encode(hashlib.sha256(maps[0].encode()).digest()).decode()
    assert f"script-src 'self' 'sha256-{digest}'" in csp and "default-src 'none'" in csp
    assert "connect-src 'self'" in csp and "unsafe" not in csp
    assert page_csp(b"<p>no map</p>").startswith("default-src 'none'; script-src 'self';")


def test_no_cdn_in_our_files() -> None:
    for f in VIEWER_DIR.rglob("*"):
        if f.suffix in (".html", ".js", ".css") and "vendor" not in f.parts:
            assert not re.search(r"(src|href)=\"(https?:)?//", f.read_text()), f
            assert not re.search(r"from\s+[\"']https?:", f.read_text()), f
    for path, asset in load_assets().items():
        assert len(asset.body) <= MAX_ASSET_BYTES, path


def test_asset_folder_errors(tmp_path: Path) -> None:
    with pytest.raises(ViewerError, match=r"has no index\.html"):
        viewer_router(tmp_path)
    (tmp_path / "index.html").write_text("<p>x</p>")
    (tmp_path / "app.wasm").write_bytes(b"\0asm")
    with pytest.raises(ViewerError, match=r"app\.wasm.*suffix '\.wasm'"):
        load_assets(tmp_path)
    (tmp_path / "app.wasm").unlink()
    (tmp_path / "big.js").write_bytes(b" " * (MAX_ASSET_BYTES + 1))
    with pytest.raises(ViewerError, match=r"big\.js.*over the limit"):
        load_assets(tmp_path)
    (tmp_path / "big.js").unlink()
    outside = tmp_path.parent / f"{tmp_path.name}-secret.txt"
    outside.write_text("secret")
    (tmp_path / "link.txt").symlink_to(outside)
    with pytest.raises(ViewerError, match=r"link\.txt.*links outside"):
        load_assets(tmp_path)
    (tmp_path / "link.txt").unlink()
    (tmp_path / ".hidden.js").write_text("x")
    assert set(load_assets(tmp_path)) == {"index.html"}


# ---------------------------------------------------------------------------------------- in Chromium
def test_picker_lists_the_sessions_and_opens_one(browser: Any, server: Server, world: World) -> None:
    p = open_page(browser, server, "")
    p.page.wait_for_selector("#sessions tr")
    ids = p.page.eval_on_selector_all("#sessions tr", "rows => rows.map(r => r.dataset.sessionId)")
    assert ids == [WALK, DONE]
    cells = p.page.eval_on_selector_all("#sessions tr:first-child td", "tds => tds.map(t => t.textContent)")
    assert cells[:4] == [f"Walk around ({WALK})", "mono", "open", str(N_POSES)]
    assert p.page.is_hidden("#scene") and p.page.is_visible("#picker")
    p.page.click(f"#sessions tr[data-session-id='{WALK}'] a")
    p.page.wait_for_url(re.compile(rf"/viewer\?session={WALK}$"))
    s = wait_loaded(p)
    assert s["sessionId"] == WALK and s["frames"] == N_POSES
    assert p.problems == []
    p.page.context.close()


def test_webgl_page_holds_and_draws_the_served_data(browser: Any, server: Server, world: World) -> None:
    p = open_page(browser, server, f"?session={WALK}")
    s = wait_loaded(p)
    # WebGL through SwiftShader, three.js loaded from this server only (no CDN)
    assert s["renderer"] == "webgl" and s["rendererReason"] is None
    assert "SwiftShader" in s["rendererInfo"]["renderer"] and s["rendererInfo"]["version"].startswith(
        "WebGL 2"
    )
    origin = server.url + "/"
    assert all(u.startswith(origin) for u in p.requests), [u for u in p.requests if not u.startswith(origin)]
    assert any(u.endswith("/viewer/assets/vendor/three-0.187.0/three.module.min.js") for u in p.requests)
    # the page's state equals the JSON served
    sess = world.sessions[WALK]
    assert s["trajectory"] == [tp.position for tp in sess.poses]
    assert s["trajectoryT"] == [tp.t for tp in sess.poses]
    ids, xyz, rgb = served_landmarks(world)
    assert s["landmarks"]["ids"] == ids and s["landmarks"]["total"] == N_LANDMARKS
    assert s["landmarks"]["truncated"] is False
    np.testing.assert_array_equal(np.array(s["landmarks"]["xyz"]).reshape(-1, 3), xyz)
    np.testing.assert_array_equal(np.array(s["landmarks"]["rgb"]).reshape(-1, 3), rgb)
    assert [k["kf_id"] for k in s["keyframes"]] == [kf.kf_id for kf in sess.keyframes]
    for k, kf in zip(s["keyframes"], sess.keyframes, strict=True):
        T = np.array(k["T"])  # the page's quaternion -> matrix against scipy's
        R = Rotation.from_quat(kf.quaternion, scalar_first=True).as_matrix()
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
        np.testing.assert_array_equal(T[:3, 3], kf.position)
    assert s["tracking"] == "ok" and s["lastSeq"] == N_POSES - 1
    np.testing.assert_allclose(np.array(s["current"]["T"]), np.array(T_of(N_POSES - 1)), atol=0)
    # the status panel and what the renderer reports it drew
    assert status(p, "frames") == str(N_POSES) and status(p, "tracking") == "ok"
    assert status(p, "keyframes") == str(len(sess.keyframes)) and status(p, "landmarks") == str(N_LANDMARKS)
    assert status(p, "session") == WALK and status(p, "sensor") == "mono" and status(p, "state") == "open"
    assert status(p, "renderer") == "webgl" and status(p, "connection") == "live"
    assert p.page.text_content("#status-session") == f"Walk around ({WALK})"
    assert view_attr(p, "trajectory-points") == N_POSES
    assert view_attr(p, "keyframes") == len(sess.keyframes) and view_attr(p, "landmarks") == N_LANDMARKS
    # the GPU buffers hold the data (float32, relative to the origin)
    d = p.page.evaluate("() => window.viewer.debug()")
    assert d["origin"] == sess.poses[0].position
    np.testing.assert_allclose(
        np.array(d["trajectory"]).reshape(-1, 3), [tp.position for tp in sess.poses], atol=1e-6
    )
    np.testing.assert_allclose(np.array(d["landmarks"]).reshape(-1, 3), xyz, atol=1e-6)
    segs = np.array(d["keyframeSegments"]).reshape(len(sess.keyframes), 20, 3)
    for seg, kf in zip(segs, sess.keyframes, strict=True):
        np.testing.assert_allclose(seg[0], kf.position, atol=1e-6)  # the apex is the camera centre
        forward = seg[1:8:2].mean(axis=0) - seg[0]  # the centre of the image rectangle
        R = Rotation.from_quat(kf.quaternion, scalar_first=True).as_matrix()
        np.testing.assert_allclose(forward / np.linalg.norm(forward), R[:, 2], atol=1e-5)
        np.testing.assert_allclose(np.linalg.norm(forward), s["frustumSize"], rtol=1e-5)
    assert p.problems == []
    p.page.context.close()


def test_webgl_screenshot_shows_the_landmarks_where_the_camera_projects_them(
    browser: Any, server: Server, world: World
) -> None:
    p = open_page(browser, server, f"?session={WALK}")
    wait_loaded(p)
    img = screenshot(p)
    d = p.page.evaluate("() => window.viewer.debug()")
    assert img.shape[:2] == (d["height"], d["width"])
    background = np.array([0x10, 0x14, 0x1A])
    not_bg = np.any(np.abs(img.astype(int) - background) > 6, axis=2)
    assert 0.001 < not_bg.mean() < 0.5 and img.std() > 3.0
    trajectory = np.all(np.abs(img.astype(int) - [0x3F, 0xA7, 0xFF]) <= 40, axis=2)
    assert trajectory.sum() > 100
    _, xyz, rgb = served_landmarks(world)
    px, in_front = project_3d(d, xyz)
    assert in_front.all()
    hits = colour_hits(img, px, rgb, tol=3)
    assert hits > 0.8, hits
    # hiding the landmarks removes exactly those pixels
    r0 = state(p)["renders"]
    p.page.uncheck("#show-landmarks")
    p.page.wait_for_function(f"() => window.viewerState.renders > {r0}")
    wait_rendered(p)
    assert view_attr(p, "landmarks") == 0
    assert colour_hits(screenshot(p), px, rgb, tol=3) < 0.1
    # orbiting moves the camera; "Fit to data" brings the fitted view back
    before = d["view"]
    box = p.page.locator("#view canvas").bounding_box()
    p.page.mouse.move(box["x"] + 300, box["y"] + 300)
    p.page.mouse.down()
    p.page.mouse.move(box["x"] + 500, box["y"] + 350, steps=5)
    p.page.mouse.up()
    moved = p.page.evaluate("() => window.viewer.debug().view")
    assert not np.allclose(moved, before, atol=1e-3)
    p.page.click("#fit")
    np.testing.assert_allclose(p.page.evaluate("() => window.viewer.debug().view"), before, atol=1e-9)
    assert p.problems == []
    p.page.context.close()


def test_live_events_update_the_page(browser: Any, server: Server, world: World) -> None:
    p = open_page(browser, server, f"?session={WALK}")
    wait_loaded(p)
    p.page.wait_for_function("() => window.viewerState.connection === 'live'")
    sent = []
    for i in range(N_POSES, N_POSES + 6):
        sent.append(world.publish_pose(i))
        time.sleep(0.05)  # separate arrivals, so that the page measures a rate
    p.page.wait_for_function(f"() => window.viewerState.frames === {N_POSES + 6}")
    # the rate shows within a second of the poses and decays after 5 s without any (viewer.js): read it now
    p.page.wait_for_function("() => Number(document.getElementById('status-fps').dataset.value) > 0")
    fps = float(status(p, "fps"))
    s = state(p)
    assert s["trajectory"][N_POSES:] == [[row[3] for row in ev.T_w_c[:3]] for ev in sent]
    assert s["lastEventId"] == sent[-1].id and s["eventsApplied"] == 6 and s["eventsIgnored"] == 0
    wait_rendered(p)
    assert status(p, "frames") == str(N_POSES + 6) and status(p, "seq") == str(N_POSES + 5)
    assert view_attr(p, "trajectory-points") == N_POSES + 6
    assert math.isfinite(fps) and fps > 0
    # a pose that is not after the last one is not drawn twice
    world.publish(
        lambda i: PoseEvent(id=i, seq=3, t=world.sessions[WALK].poses[3].t, tracking="ok", T_w_c=T_of(3))
    )
    p.page.wait_for_function("() => window.viewerState.eventsStale === 1")
    assert state(p)["frames"] == N_POSES + 6
    # tracking state and reason
    world.publish(lambda i: TrackingEvent(id=i, state="weak", reason="few PnP inliers", seq=N_POSES + 5))
    p.page.wait_for_function("() => window.viewerState.tracking === 'weak'")
    wait_rendered(p)
    assert status(p, "tracking") == "weak" and p.page.text_content("#status-reason") == "few PnP inliers"
    # a keyframe: drawn, and the map is fetched again (it grew meanwhile)
    world.add_landmarks(30)
    kf = world.publish(
        lambda i: KeyframeEvent(
            id=i, kf_id=6, seq=N_POSES + 5, t=sent[-1].t, T_w_c=T_of(N_POSES + 5), landmarks=40
        )
    )
    p.page.wait_for_function(f"() => window.viewerState.landmarks.ids.length === {N_LANDMARKS + 30}")
    wait_rendered(p)
    s = state(p)
    assert s["keyframes"][-1]["kf_id"] == 6 and s["keyframes"][-1]["T"] == kf.T_w_c and s["mapLoads"] == 2
    assert view_attr(p, "keyframes") == 7 and view_attr(p, "landmarks") == N_LANDMARKS + 30
    assert status(p, "keyframes") == "7" and status(p, "landmarks") == str(N_LANDMARKS + 30)
    # a reload gets the grown trajectory and the events from the start: the old poses are stale
    p.page.reload()
    s = wait_loaded(p)
    p.page.wait_for_function(f"() => window.viewerState.lastEventId === {kf.id}")
    s = state(p)
    assert s["frames"] == N_POSES + 6 and s["eventsStale"] == 7 and s["tracking"] == "weak"
    assert p.problems == []
    p.page.context.close()


def test_event_source_resumes_with_last_event_id(browser: Any, server: Server, world: World) -> None:
    world.drop_after = 2
    p = open_page(browser, server, f"?session={WALK}")
    wait_loaded(p)
    p.page.wait_for_function("() => window.viewerState.connection === 'live'")
    sent = [world.publish_pose(i) for i in range(N_POSES, N_POSES + 4)]
    p.page.wait_for_function(f"() => window.viewerState.frames === {N_POSES + 4}")
    s = state(p)
    assert s["streamKind"] == "EventSource" and s["eventsIgnored"] == 0 and s["eventsApplied"] == 4
    assert s["trajectoryT"][N_POSES:] == [ev.t for ev in sent]
    assert world.last_event_ids == [None, str(sent[1].id)]  # EventSource resumed after the second
    assert p.problems == []
    p.page.context.close()


def test_a_closed_session_ends_its_stream(browser: Any, server: Server, world: World) -> None:
    p = open_page(browser, server, f"?session={DONE}")
    wait_loaded(p)
    p.page.wait_for_function("() => window.viewerState.connection === 'ended'")
    assert status(p, "state") == "closed" and state(p)["frames"] == 3
    time.sleep(0.5)  # EventSource would have reconnected by now (retry: 150 ms) had the page not closed it
    assert world.last_event_ids == [None]
    p.page.context.close()


def test_an_unknown_session_shows_the_problem(browser: Any, server: Server, world: World) -> None:
    p = open_page(browser, server, "?session=nope")
    p.page.wait_for_selector("#status-error", state="visible")
    assert p.page.text_content("#status-error") == "session nope: session nope does not exist"
    assert p.page.is_hidden("#key-form")
    p.page.context.close()


def test_api_key_is_asked_for_and_sent_with_every_request(browser: Any, server: Server, world: World) -> None:
    world.required_key = KEY
    world.drop_after = 1
    p = open_page(browser, server, f"?session={WALK}")
    p.page.wait_for_selector("#key-form", state="visible")
    assert "X-API-Key is missing" in p.page.text_content("#status-error")
    p.page.fill("#key-input", KEY)
    p.page.click("#key-submit")
    s = wait_loaded(p)
    assert s["frames"] == N_POSES and s["errors"] == []
    p.page.wait_for_function("() => window.viewerState.connection === 'live'")
    assert state(p)["streamKind"] == "fetch"  # EventSource cannot send the header
    sent = [world.publish_pose(i) for i in range(N_POSES, N_POSES + 3)]
    p.page.wait_for_function(f"() => window.viewerState.frames === {N_POSES + 3}")
    assert state(p)["eventsIgnored"] == 0
    assert world.last_event_ids[-2:] == [None, str(sent[0].id)]  # the fetch reader resumed too
    keyed = world.keys_seen[world.keys_seen.index(KEY) :]
    assert keyed and all(k == KEY for k in keyed)
    assert not any(KEY in u for u in p.requests + world.paths)  # the key never travels in a URL
    # the key came from the form; a key in the fragment works too and leaves the address bar
    p2 = open_page(browser, server, f"?session={WALK}#key={KEY}")
    wait_loaded(p2)
    assert p2.page.url.endswith(f"/viewer?session={WALK}") and state(p2)["errors"] == []
    p.page.context.close()
    p2.page.context.close()


def test_2d_fallback_without_webgl(browser_no_webgl: Any, server: Server, world: World) -> None:
    p = open_page(browser_no_webgl, server, f"?session={WALK}")
    s = wait_loaded(p)
    assert s["renderer"] == "2d" and s["rendererReason"] == "WebGL 2 is not available"
    assert not any("three.module" in u for u in p.requests)  # three.js is not even loaded
    assert p.page.get_attribute("#view", "data-renderer") == "2d"
    assert view_attr(p, "trajectory-points") == N_POSES and view_attr(p, "landmarks") == N_LANDMARKS
    assert view_attr(p, "keyframes") == len(world.sessions[WALK].keyframes)
    assert s["trajectory"] == [tp.position for tp in world.sessions[WALK].poses]
    img = screenshot(p)
    d = p.page.evaluate("() => window.viewer.debug()")
    assert img.shape[:2] == (d["height"], d["width"])
    _, xyz, rgb = served_landmarks(world)
    assert colour_hits(img, project_top(d, xyz), rgb, tol=0) > 0.8
    trajectory = np.all(np.abs(img.astype(int) - [0x3F, 0xA7, 0xFF]) <= 40, axis=2)
    assert trajectory.sum() > 100
    # live events reach the 2D view too
    world.publish_pose(N_POSES)
    p.page.wait_for_function(f"() => window.viewerState.frames === {N_POSES + 1}")
    wait_rendered(p)
    assert view_attr(p, "trajectory-points") == N_POSES + 1 and status(p, "frames") == str(N_POSES + 1)
    assert p.problems == []
    p.page.context.close()
