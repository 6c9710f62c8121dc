"""The FastAPI application factory (DESIGN.md, "Process model": this process never imports
gtsam, never decodes an image and never runs a pipeline).

``create_app(settings)`` builds the app: the request body limit (FastAPI's ``max_body_size``, 413), the
problem handlers of :mod:`api.problems`, ``/healthz``, ``/readyz``, ``/metrics`` (Prometheus text format
0.0.4, written here: prometheus_client is not a dependency), the OpenAPI document at ``/openapi.json``
with docs at ``/docs`` (each operation's id is its endpoint's name: :func:`operation_id`), and the
routers it is given mounted under ``/v1``.
"""

from __future__ import annotations

import asyncio
import importlib.metadata
import math
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.problems import (
    PROBLEM_JSON,
    TYPE_BASE,
    ProblemBodyMiddleware,
    install_problem_handlers,
    problem_body,
    problem_media_types,
    problem_responses,
)
from api.schemas import Check, Health, NotReadyProblem, Readiness
from api.settings import Settings


def _version() -> str:
    try:
        return importlib.metadata.version("slam-service")
    except importlib.metadata.PackageNotFoundError:  # a source tree that was never installed
        return "0.0.0+unknown"


VERSION: Final = _version()

#: Error statuses every /v1 route documents (they can happen on any of them).
V1_PROBLEMS: Final = (400, 401, 403, 404, 413, 422, 429, 500)
DESCRIPTION: Final = """\
A visual SLAM backend: sessions ingest frames (mono, stereo, RGB-D) with IMU, wheel odometry and GPS,
live or as an uploaded TUM RGB-D / EuRoC / KITTI archive, and serve the trajectory, the map, live events
and accuracy metrics.

Every error is an RFC 9457 problem (`application/problem+json`) whose `detail` says what was wrong;
422 problems list the invalid fields in `errors`. Units are metres, radians and seconds; poses `T_w_c`
map camera coordinates to world coordinates; quaternions are (w, x, y, z).
"""

ReadinessCheck = Callable[[], None]
"""A readiness probe: returns when the dependency is usable, raises with a reason when it is not."""


# ------------------------------------------------------------------------------ Prometheus metrics
_METRIC_NAME = re.compile(r"^[a-zA-Z_:][a-zA-Z0-9_:]*$")
_LABEL_NAME = re.compile(r"^[a-zA-Z_][a-zA-Z0-9_]*$")
DURATION_BUCKETS_S: Final = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_METHODS: Final = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


@dataclass(frozen=True)
class Sample:
    """One exposition line: full sample name (``x_total``, ``x_bucket``...), labels and value."""

    name: str
    labels: Mapping[str, str]
    value: float


@dataclass(frozen=True)
class MetricFamily:
    """A metric with its HELP and TYPE lines and its samples."""

    name: str
    kind: Literal["counter", "gauge", "histogram"]
    help: str
    samples: Sequence[Sample] = field(default_factory=tuple)


Collector = Callable[[], Iterable[MetricFamily]]
"""Supplies metric families at scrape time (the service adds live sessions, acknowledged frames...)."""


def _escape_label(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _format_value(value: float) -> str:
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    if math.isnan(value):
        return "NaN"
    return str(int(value)) if float(value).is_integer() and abs(value) < 2**53 else repr(float(value))


def render_exposition(families: Iterable[MetricFamily]) -> str:
    """Prometheus text exposition format 0.0.4: ``# HELP``, ``# TYPE`` then ``name{label="v"} value``."""
    lines: list[str] = []
    for fam in families:
        if not _METRIC_NAME.match(fam.name):
            raise ValueError(f"invalid Prometheus metric name {fam.name!r}")
        help_text = fam.help.replace("\\", "\\\\").replace("\n", "\\n")
        lines += [f"# HELP {fam.name} {help_text}", f"# TYPE {fam.name} {fam.kind}"]
        for s in fam.samples:
            if not _METRIC_NAME.match(s.name):
                raise ValueError(f"invalid Prometheus sample name {s.name!r}")
            bad = [k for k in s.labels if not _LABEL_NAME.match(k)]
            if bad:
                raise ValueError(f"invalid Prometheus label name {bad[0]!r} on {s.name}")
            labels = ",".join(f'{k}="{_escape_label(v)}"' for k, v in s.labels.items())
            lines.append(
                f"{s.name}{{{labels}}} {_format_value(s.value)}"
                if labels
                else f"{s.name} {_format_value(s.value)}"
            )
    return "\n".join(lines) + "\n"


class RequestMetrics:
    """HTTP request counters, a duration histogram per route and the in-flight gauge, plus collectors."""

    def __init__(self, collectors: Sequence[Collector] = ()) -> None:
        self._lock = threading.Lock()
        self._requests: dict[tuple[str, str, str], int] = {}
        self._durations: dict[tuple[str, str], list[float]] = {}  # bucket counts..., sum, count
        self._in_flight = 0
        self._started = time.time()
        self.collectors = list(collectors)

    def begin(self) -> None:
        with self._lock:
            self._in_flight += 1

    def end(self, method: str, route: str, status: int, seconds: float) -> None:
        """Count one finished request (``route`` is the path template, never the raw path)."""
        method = method if method in _METHODS else "other"
        with self._lock:
            self._in_flight -= 1
            key = (method, route, str(status))
            self._requests[key] = self._requests.get(key, 0) + 1
            h = self._durations.setdefault((method, route), [0.0] * (len(DURATION_BUCKETS_S) + 2))
            for i, le in enumerate(DURATION_BUCKETS_S):
                if seconds <= le:
                    h[i] += 1
            h[-2] += seconds
            h[-1] += 1

    def families(self) -> list[MetricFamily]:
        with self._lock:
            requests = [
                Sample("slam_http_requests_total", {"method": m, "route": r, "status": s}, n)
                for (m, r, s), n in sorted(self._requests.items())
            ]
            durations: list[Sample] = []
            for (m, r), h in sorted(self._durations.items()):
                for le, n in zip(DURATION_BUCKETS_S, h[: len(DURATION_BUCKETS_S)], strict=True):
                    durations.append(
                        Sample(
                            "slam_http_request_duration_seconds_bucket",
                            {"method": m, "route": r, "le": repr(le)},
                            n,
                        )
                    )
                base = {"method": m, "route": r}
                durations += [
                    Sample("slam_http_request_duration_seconds_bucket", {**base, "le": "+Inf"}, h[-1]),
                    Sample("slam_http_request_duration_seconds_sum", base, h[-2]),
                    Sample("slam_http_request_duration_seconds_count", base, h[-1]),
                ]
            in_flight = self._in_flight
        out = [
            MetricFamily(
                "slam_build_info",
                "gauge",
                "slam-service version",
                [Sample("slam_build_info", {"version": VERSION}, 1)],
            ),
            MetricFamily(
                "process_start_time_seconds",
                "gauge",
                "Start time of the process since the Unix epoch in seconds",
                [Sample("process_start_time_seconds", {}, self._started)],
            ),
            MetricFamily(
                "slam_http_requests_total",
                "counter",
                "HTTP requests by method, route template and status",
                requests,
            ),
            MetricFamily(
                "slam_http_request_duration_seconds",
                "histogram",
                "HTTP request duration by method and route",
                durations,
            ),
            MetricFamily(
                "slam_http_requests_in_flight",
                "gauge",
                "HTTP requests being served",
                [Sample("slam_http_requests_in_flight", {}, in_flight)],
            ),
        ]
        for collect in self.collectors:
            out.extend(collect())
        return out

    def render(self) -> str:
        return render_exposition(self.families())


def route_template(scope: Scope) -> str:
    """The matched route's full path template (``/v1/sessions/{id}``), ``unmatched`` without a route.

    FastAPI 0.168 leaves the route of an included router in ``scope["route"]`` with its path relative to
    the router, so the prefix is recovered from the request path: the route's template filled with the
    request's path parameters is a suffix of it."""
    route = scope.get("route")
    template = getattr(route, "path_format", None)
    if not isinstance(template, str):
        return "unmatched"
    params = scope.get("path_params", {})
    convertors = getattr(route, "param_convertors", {})
    try:
        concrete = template.format(
            **{k: convertors[k].to_string(v) if k in convertors else str(v) for k, v in params.items()}
        )
    except (KeyError, IndexError, ValueError, AssertionError):
        return template
    path = scope.get("path", "")
    return path[: len(path) - len(concrete)] + template if path.endswith(concrete) else template


class MetricsMiddleware:
    """Outermost ASGI layer: counts every HTTP request by route template and final status."""

    def __init__(self, app: ASGIApp, metrics: RequestMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500  # unless a response starts
        start = time.perf_counter()

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        self.metrics.begin()
        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            self.metrics.end(scope["method"], route_template(scope), status, time.perf_counter() - start)


class PrometheusResponse(PlainTextResponse):
    media_type = "text/plain; version=0.0.4"


# --------------------------------------------------------------------------------------- the app
class SlamServiceApp(FastAPI):
    """FastAPI with two outer layers (metrics, problem 413 / clean 500) and problem+json in its OpenAPI."""

    request_metrics: RequestMetrics

    def build_middleware_stack(self) -> ASGIApp:
        return MetricsMiddleware(
            ProblemBodyMiddleware(super().build_middleware_stack()), self.request_metrics
        )

    def openapi(self) -> dict[str, Any]:
        if self.openapi_schema is None:
            check_operation_ids(problem_media_types(super().openapi()))
        assert self.openapi_schema is not None
        return self.openapi_schema


def data_dir_check(settings: Settings) -> ReadinessCheck:
    """Ready when the data directory exists and is writable."""

    def check() -> None:
        d = settings.data_dir
        if not d.is_dir():
            raise RuntimeError(f"data directory {d} does not exist")
        if not os.access(d, os.W_OK | os.X_OK):
            raise RuntimeError(f"data directory {d} is not writable")

    return check


def _ops_router(checks: Mapping[str, ReadinessCheck], metrics: RequestMetrics) -> APIRouter:
    router = APIRouter(tags=["health"])

    # Every probe also answers HEAD (load balancers, `curl -I`): the GET's status and headers, no body.
    # HEAD twins stay out of the OpenAPI document (one operation per path and method there).
    @router.head("/healthz", include_in_schema=False)
    @router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
    async def healthz() -> Health:
        return Health(version=VERSION)

    @router.head("/readyz", include_in_schema=False)
    @router.get(
        "/readyz",
        response_model=Readiness,
        summary="Readiness: every dependency is usable",
        responses={503: {"model": NotReadyProblem, "description": "a check failed; `checks` says which"}},
    )
    async def readyz(request: Request) -> Response:
        results = []
        for name, check in checks.items():
            try:
                await asyncio.to_thread(check)
                results.append(Check(name=name, ok=True))
            except Exception as e:
                results.append(Check(name=name, ok=False, detail=str(e) or type(e).__name__))
        failed = [c.name for c in results if not c.ok]
        if not failed:
            return JSONResponse(Readiness(checks=results).model_dump(mode="json"))
        body = problem_body(
            503,
            f"not ready: {', '.join(f'{c.name} ({c.detail})' for c in results if not c.ok)}",
            instance=request.url.path,
            type_uri=TYPE_BASE + "not-ready",
            extensions={"checks": [c.model_dump(mode="json") for c in results]},
        )
        return JSONResponse(body, status_code=503, media_type=PROBLEM_JSON)

    @router.get(
        "/metrics",
        response_class=PrometheusResponse,
        summary="Prometheus metrics (text exposition format 0.0.4)",
        responses={200: {"content": {"text/plain; version=0.0.4": {"schema": {"type": "string"}}}}},
    )
    async def prometheus_metrics() -> PrometheusResponse:
        return PrometheusResponse(metrics.render())

    return router


def operation_id(route: APIRoute) -> str:
    """A route's OpenAPI ``operationId``: its endpoint's name (``create_session``, ``put_frame``,
    ``get_trajectory``), so that generated clients have short function names."""
    return route.name


def check_operation_ids(document: dict[str, Any]) -> None:
    """Every operation of an OpenAPI document has its own ``operationId`` (a generated client's function)."""
    seen: dict[str, str] = {}
    for path, item in document.get("paths", {}).items():
        for method, operation in item.items():
            name, where = operation.get("operationId"), f"{method.upper()} {path}"
            if name in seen:
                raise RuntimeError(f"operation id {name!r} of {where} is taken by {seen[name]}")
            seen[name] = where


def create_app(
    settings: Settings,
    *,
    routers: Sequence[APIRouter] = (),
    readiness_checks: Mapping[str, ReadinessCheck] | None = None,
    collectors: Sequence[Collector] = (),
    status_for: Mapping[type[Exception], int] | None = None,
) -> FastAPI:
    """The service's app. ``routers`` are mounted under /v1 with problem responses documented;
    ``readiness_checks`` are added to the data-directory check; ``collectors`` add metric families;
    ``status_for`` maps other layers' typed errors to statuses (see ``problems.install_problem_handlers``)."""
    app = SlamServiceApp(
        title="slam-service",
        version=VERSION,
        description=DESCRIPTION,
        openapi_url="/openapi.json",
        docs_url="/docs",
        redoc_url=None,
        max_body_size=settings.max_body_bytes,
        generate_unique_id_function=operation_id,
    )
    app.request_metrics = RequestMetrics(collectors)
    app.state.settings = settings
    install_problem_handlers(app, status_for)
    checks = {"data_dir": data_dir_check(settings), **(readiness_checks or {})}
    app.include_router(_ops_router(checks, app.request_metrics))
    for router in routers:
        app.include_router(router, prefix="/v1", responses=problem_responses(*V1_PROBLEMS))
    return app
