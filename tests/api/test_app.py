"""api.app with FastAPI's TestClient: health, readiness, Prometheus metrics (checked with a parser of the
text format written from its spec), problem bodies for 404 / 405 / 413 / 422 / 429 / 500, the body limit
on the app and on routes, the OpenAPI document, and that importing the API never loads gtsam."""

from __future__ import annotations

import importlib.metadata
import json
import logging
import math
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import pytest
from fastapi import APIRouter, Query, Request
from fastapi.testclient import TestClient

from api.app import MetricFamily, Sample, create_app, render_exposition
from api.problems import PROBLEM_JSON, TYPE_BASE, ApiError
from api.schemas import MapQuery, Pose, SessionCreate
from api.settings import Settings

LIMIT = 2048
REPO = Path(__file__).resolve().parents[2]


class LookupFailed(Exception):
    pass


def make_router() -> APIRouter:
    r = APIRouter()

    @r.post("/sessions", status_code=201)
    async def create(body: SessionCreate) -> dict[str, str]:
        return {"sensor": body.sensor}

    @r.post("/echo")
    async def echo(request: Request) -> dict[str, int]:
        return {"n": len(await request.body())}

    @r.post("/ignore")
    async def ignore() -> dict[str, bool]:
        return {"ok": True}

    @r.post("/big", max_body_size=10_000)
    async def big(request: Request) -> dict[str, int]:
        return {"n": len(await request.body())}

    @r.post("/small", max_body_size=1500)
    async def small(request: Request) -> dict[str, int]:
        return {"n": len(await request.body())}

    @r.get("/map")
    async def map_(q: Annotated[MapQuery, Query()]) -> dict[str, int]:
        return {"limit": q.effective_limit}

    @r.get("/sessions/{sid}/pose", response_model=Pose)
    async def bad_pose(sid: str) -> dict[str, Any]:
        return {"session_id": sid, "tracking": "ok"}  # invalid: ok without a pose -> a server bug

    @r.get("/boom")
    async def boom() -> None:
        raise RuntimeError("secret-token-xyz in /etc/slam/credentials")

    @r.get("/busy")
    async def busy() -> None:
        raise ApiError.too_many_requests(1.2, "key k1 is over its limit of 100 requests/s")

    @r.get("/lookup/{x}")
    async def lookup(x: str) -> None:
        raise LookupFailed(f"session {x!r} does not exist")

    return r


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(
        Settings(data_dir=tmp_path, max_body_bytes=LIMIT),
        routers=[make_router()],
        status_for={LookupFailed: 404},
    )
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def assert_problem(r: Any, status: int) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM_JSON
    body = r.json()
    assert body["status"] == status and body["title"] and body["detail"] and "type" in body
    return dict(body)


# ----------------------------------------------------------------------------- health, readiness
def test_healthz(client: TestClient) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200
    assert r.json() == {"status": "ok", "version": importlib.metadata.version("slam-service")}


def test_readyz(tmp_path: Path) -> None:
    ok = TestClient(create_app(Settings(data_dir=tmp_path))).get("/readyz")
    assert ok.status_code == 200
    assert ok.json() == {"status": "ready", "checks": [{"name": "data_dir", "ok": True, "detail": None}]}

    missing = tmp_path / "nope"
    r = TestClient(create_app(Settings(data_dir=missing))).get("/readyz")
    body = assert_problem(r, 503)
    assert body["type"] == TYPE_BASE + "not-ready"
    assert body["checks"] == [
        {"name": "data_dir", "ok": False, "detail": f"data directory {missing} does not exist"}
    ]

    def store_down() -> None:
        raise ConnectionError("sqlite: database is locked")

    app = create_app(Settings(data_dir=tmp_path), readiness_checks={"store": store_down})
    body = assert_problem(TestClient(app).get("/readyz"), 503)
    assert [c["ok"] for c in body["checks"]] == [True, False]
    assert "store (sqlite: database is locked)" in body["detail"]


@pytest.mark.parametrize("path", ["/healthz", "/readyz", "/viewer", "/viewer?session=abc", "/viewer?limit=0"])
def test_probes_and_the_viewer_answer_head_like_get(tmp_path: Path, path: str) -> None:
    """Load balancers and `curl -I` probe with HEAD: the GET's status and headers (not a 405)."""
    from api.routes_viewer import mount_viewer

    app = create_app(Settings(data_dir=tmp_path))
    mount_viewer(app)
    with TestClient(app) as c:
        get, head = c.get(path), c.head(path)
    assert head.status_code == get.status_code != 405
    assert head.content == b""
    for h in ("content-type", "content-length"):
        assert head.headers[h] == get.headers[h]


# --------------------------------------------------------------------------------------- metrics
def _label_pairs(text: str) -> dict[str, str]:
    """Parse `a="x",b="y\\"z"` by the exposition format's escaping rules (\\\\, \\", \\n)."""
    out: dict[str, str] = {}
    i = 0
    while i < len(text):
        eq = text.index("=", i)
        name = text[i:eq].strip()
        assert text[eq + 1] == '"', text
        j, value = eq + 2, []
        while text[j] != '"':
            if text[j] == "\\":
                value.append({"\\": "\\", '"': '"', "n": "\n"}[text[j + 1]])
                j += 2
            else:
                value.append(text[j])
                j += 1
        out[name] = "".join(value)
        i = j + 1
        if i < len(text):
            assert text[i] == ",", text
            i += 1
    return out


def parse_exposition(text: str) -> tuple[dict[str, str], list[tuple[str, dict[str, str], float]]]:
    """Families' TYPEs and the samples, checking that each sample follows its family's TYPE line."""
    types: dict[str, str] = {}
    samples: list[tuple[str, dict[str, str], float]] = []
    current = None
    assert text.endswith("\n")
    for line in text.splitlines():
        if line.startswith("# HELP "):
            continue
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split(" ")
            assert name not in types
            types[name], current = kind, name
            continue
        if "{" in line:
            name, rest = line.split("{", 1)
            labels_text, value = rest.rsplit("} ", 1)
            labels = _label_pairs(labels_text)
        else:
            name, value = line.split(" ")
            labels = {}
        assert current is not None
        suffixes = ("_bucket", "_sum", "_count") if types[current] == "histogram" else ("",)
        assert any(name == current + s for s in suffixes), (name, current)
        samples.append((name, labels, float(value)))
    return types, samples


def value(samples: list[tuple[str, dict[str, str], float]], name: str, **labels: str) -> float:
    found = [v for n, lab, v in samples if n == name and all(lab.get(k) == x for k, x in labels.items())]
    assert len(found) == 1, (name, labels, found)
    return found[0]


def test_metrics_count_requests_by_route_template(client: TestClient) -> None:
    for _ in range(3):
        client.get("/healthz")
    client.get("/v1/lookup/a")
    client.get("/v1/lookup/b")
    client.get("/no/such/route")
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain; version=0.0.4")
    types, samples = parse_exposition(r.text)
    assert types["slam_http_requests_total"] == "counter"
    assert types["slam_http_request_duration_seconds"] == "histogram"
    total = "slam_http_requests_total"
    assert value(samples, total, method="GET", route="/healthz", status="200") == 3
    assert value(samples, total, method="GET", route="/v1/lookup/{x}", status="404") == 2  # the template
    assert value(samples, total, method="GET", route="unmatched", status="404") == 1
    assert value(samples, "slam_http_requests_in_flight") == 1  # this scrape
    assert value(samples, "slam_build_info", version=importlib.metadata.version("slam-service")) == 1
    # Histogram: cumulative buckets in increasing le, +Inf equal to the count.
    buckets = [
        (float(lab["le"]), v)
        for n, lab, v in samples
        if n == "slam_http_request_duration_seconds_bucket" and lab["route"] == "/healthz"
    ]
    les = [le for le, _ in buckets]
    assert les == sorted(les) and math.isinf(les[-1])
    counts = [c for _, c in buckets]
    assert counts == sorted(counts) and counts[-1] == 3
    assert value(samples, "slam_http_request_duration_seconds_count", method="GET", route="/healthz") == 3


def test_collectors_and_label_escaping(tmp_path: Path) -> None:
    tricky = 'a "quoted" \\ back\nslash'

    def sessions() -> list[MetricFamily]:
        return [
            MetricFamily(
                "slam_sessions_live",
                "gauge",
                "Live sessions",
                [Sample("slam_sessions_live", {"who": tricky}, 2)],
            )
        ]

    app = create_app(Settings(data_dir=tmp_path), collectors=[sessions])
    _, samples = parse_exposition(TestClient(app).get("/metrics").text)
    assert value(samples, "slam_sessions_live", who=tricky) == 2
    with pytest.raises(ValueError, match="invalid Prometheus metric name"):
        render_exposition([MetricFamily("bad-name", "gauge", "x")])
    with pytest.raises(ValueError, match="invalid Prometheus label name"):
        render_exposition([MetricFamily("ok", "gauge", "x", [Sample("ok", {"0bad": "v"}, 1)])])


# -------------------------------------------------------------------------------------- problems
def test_unknown_route_is_a_404_problem(client: TestClient) -> None:
    body = assert_problem(client.get("/v2/sessions"), 404)
    assert body == {
        "type": "about:blank",
        "title": "Not Found",
        "status": 404,
        "detail": "no resource at GET /v2/sessions",
        "instance": "/v2/sessions",
    }


def test_wrong_method_is_a_405_problem_with_allow(client: TestClient) -> None:
    r = client.delete("/healthz")
    body = assert_problem(r, 405)
    assert r.headers["allow"] == "GET"
    assert body["detail"] == "DELETE is not allowed on /healthz; allowed: GET"


def test_typed_errors_map_to_their_status(client: TestClient) -> None:
    body = assert_problem(client.get("/v1/lookup/s9"), 404)
    assert body["detail"] == "session 's9' does not exist"


def test_429_has_retry_after(client: TestClient) -> None:
    r = client.get("/v1/busy")
    body = assert_problem(r, 429)
    assert r.headers["retry-after"] == "2"
    assert body["detail"] == "key k1 is over its limit of 100 requests/s"


def _chunks(n: int, size: int = 512) -> Iterator[bytes]:
    for _ in range(n):
        yield b"x" * size


@pytest.mark.parametrize("path", ["/v1/echo", "/v1/ignore", "/v1/sessions", "/no/such/route"])
def test_bodies_over_the_limit_are_413_problems(client: TestClient, path: str) -> None:
    r = client.post(path, content=b"x" * (LIMIT + 1), headers={"content-type": "application/json"})
    body = assert_problem(r, 413)
    assert body["detail"] == f"the request body is larger than the limit of {LIMIT} bytes"
    assert body["limit_bytes"] == LIMIT and body["type"] == TYPE_BASE + "content-too-large"


def test_chunked_bodies_are_counted_too(client: TestClient) -> None:
    r = client.post("/v1/echo", content=_chunks(5))  # no Content-Length: counted as it arrives
    assert "content-length" not in r.request.headers
    body = assert_problem(r, 413)
    assert body["limit_bytes"] == LIMIT
    ok = client.post("/v1/echo", content=_chunks(4))  # exactly the limit
    assert ok.status_code == 200 and ok.json() == {"n": LIMIT}


def test_route_limits_override_the_app_limit(client: TestClient) -> None:
    assert client.post("/v1/big", content=b"x" * 9000).json() == {"n": 9000}
    assert assert_problem(client.post("/v1/big", content=b"x" * 10_001), 413)["limit_bytes"] == 10_000
    assert assert_problem(client.post("/v1/small", content=b"x" * 1501), 413)["limit_bytes"] == 1500
    assert assert_problem(client.post("/v1/small", content=_chunks(3)), 413)["limit_bytes"] == 1500


def test_validation_errors_name_the_field(client: TestClient) -> None:
    setup = {
        "sensor": "mono",
        "cameras": [
            {
                "model": "pinhole",
                "width": 64,
                "height": 48,
                "intrinsics": {"fu": -1, "fv": 50, "cu": 32, "cv": 24},
            }
        ],
    }
    body = assert_problem(client.post("/v1/sessions", json=setup), 422)
    assert body["type"] == TYPE_BASE + "validation-error"
    assert body["errors"] == [
        {"loc": ["body", "cameras", 0, "intrinsics", "fu"], "msg": "Input should be greater than 0"}
    ]
    assert body["detail"] == "1 invalid field: body.cameras.0.intrinsics.fu: Input should be greater than 0"
    setup["cameras"][0]["intrinsics"]["fu"] = 50  # type: ignore[index]
    assert client.post("/v1/sessions", json=setup).status_code == 201

    rule = assert_problem(client.post("/v1/sessions", json={**setup, "sensor": "stereo"}), 422)
    assert "sensor 'stereo' takes 2 cameras, got 1" in rule["errors"][0]["msg"]

    broken = assert_problem(
        client.post("/v1/sessions", content=b'{"sensor": ', headers={"content-type": "application/json"}), 422
    )
    assert broken["errors"][0]["msg"].startswith("JSON decode error at character")

    missing = assert_problem(client.post("/v1/sessions"), 422)
    assert missing["errors"] == [{"loc": ["body"], "msg": "Field required"}]

    query = assert_problem(client.get("/v1/map", params={"bbox": "0,0,0,1,1"}), 422)
    assert query["errors"][0]["loc"][:2] == ["query", "bbox"]
    assert "6 comma-separated numbers" in query["errors"][0]["msg"]


def test_unhandled_errors_are_500_problems_without_the_traceback(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    app = create_app(Settings(data_dir=tmp_path), routers=[make_router()])
    # raise_server_exceptions=True: the logged error does not propagate out of the app either.
    c = TestClient(app, raise_server_exceptions=True)
    with caplog.at_level(logging.ERROR, logger="api.problems"):
        r = c.get("/v1/boom")
    body = assert_problem(r, 500)
    assert "secret-token-xyz" not in r.text and "Traceback" not in r.text and "RuntimeError" not in r.text
    assert body["type"] == TYPE_BASE + "internal-error"
    incident = body["incident"]
    assert incident in body["detail"]
    records = [rec for rec in caplog.records if incident in rec.getMessage()]
    assert len(records) == 1 and records[0].exc_info is not None
    assert "secret-token-xyz" in str(records[0].exc_info[1])
    # A response that fails its own model is a server bug: 500 as well, not 422.
    body = assert_problem(c.get("/v1/sessions/s1/pose"), 500)
    assert "pose" not in body["detail"]


# --------------------------------------------------------------------------------------- OpenAPI
def test_openapi_and_docs(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    assert doc["info"]["title"] == "slam-service"
    responses = doc["paths"]["/v1/sessions"]["post"]["responses"]
    assert list(responses["422"]["content"]) == [PROBLEM_JSON]
    assert list(responses["413"]["content"]) == [PROBLEM_JSON]
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    assert list(doc["paths"]["/readyz"]["get"]["responses"]["503"]["content"]) == [PROBLEM_JSON]
    assert "text/plain; version=0.0.4" in doc["paths"]["/metrics"]["get"]["responses"]["200"]["content"]
    docs = client.get("/docs")
    assert docs.status_code == 200 and "swagger" in docs.text.lower()
    assert client.get("/redoc").status_code == 404


def test_the_api_never_imports_gtsam() -> None:
    code = "import sys, api.app, api.export_openapi; print(json.dumps(sorted(m for m in sys.modules if m.startswith('gtsam'))))"
    out = subprocess.run(
        [sys.executable, "-c", "import json; " + code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert json.loads(out.stdout) == []


# -------------------------------------------------------------------------------------- settings
def test_settings_defaults_and_bounds(tmp_path: Path) -> None:
    from pydantic import ValidationError

    from slam_service.io.sequence_source import ArchiveLimits

    s = Settings(data_dir=tmp_path)
    assert (s.host, s.port) == ("127.0.0.1", 8000)  # loopback by default
    limits = ArchiveLimits()
    assert (s.max_archive_member_bytes, s.max_archive_total_bytes, s.max_archive_members) == (
        limits.max_member_bytes,
        limits.max_total_bytes,
        limits.max_members,
    )
    assert s.max_archive_compression_ratio == limits.max_compression_ratio
    cases: list[tuple[dict[str, Any], str]] = [
        ({"port": 70000}, "port"),
        ({"max_body_bytes": 10}, "max_body_bytes"),
        ({"max_image_pixels": 2**31}, "max_image_pixels"),
        ({"rate_limit_per_s": 0}, "rate_limit_per_s"),
        ({"hots": "0.0.0.0"}, "hots"),
    ]
    for bad, field in cases:
        with pytest.raises(ValidationError) as info:
            Settings(data_dir=tmp_path, **bad)
        assert info.value.errors()[0]["loc"] == (field,)
    with pytest.raises(
        ValidationError, match=r"max_upload_bytes \(2048\) must be at least max_body_bytes \(4096\)"
    ):
        Settings(data_dir=tmp_path, max_body_bytes=4096, max_upload_bytes=2048)
    with pytest.raises(ValidationError, match="frozen"):
        s.port = 1  # type: ignore[misc]
    app = create_app(s)
    assert app.state.settings is s and app.max_body_size == s.max_body_bytes


def test_operation_ids_are_the_endpoint_names_and_unique(tmp_path: Path) -> None:
    first, second = APIRouter(), APIRouter()

    @first.get("/things/{thing}")
    def get_thing(thing: str) -> dict[str, str]:
        return {"thing": thing}

    app = create_app(Settings(data_dir=tmp_path), routers=[first])
    ops = {op["operationId"] for path in app.openapi()["paths"].values() for op in path.values()}
    assert ops == {"healthz", "readyz", "prometheus_metrics", "get_thing"}

    @second.get("/other/{thing}", name="get_thing")
    def other(thing: str) -> dict[str, str]:
        return {"thing": thing}

    with pytest.raises(
        RuntimeError, match=re.escape("operation id 'get_thing' of GET /v1/other/{thing} is taken by GET")
    ):
        create_app(Settings(data_dir=tmp_path), routers=[first, second]).openapi()
