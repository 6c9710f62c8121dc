"""A synchronous Python client of the slam-service HTTP API.

``SlamClient(url, api_key=...)`` covers the API: sessions, frames (multipart PUT), IMU / odometry / GPS
batches, pose, trajectory, map, events (Server-Sent Events, resumed with ``Last-Event-ID``), ground truth,
metrics, uploads and their operations (``wait_operation`` with a progress callback) and health. Results
are the models of :mod:`api.schemas`, validated as they arrive; besides them the client imports only
``io.timestamps`` (timestamps as the API reads them; DESIGN.md, "Layers"). Every error answer raises
:class:`ClientError` carrying the RFC 9457 problem body (``status``, ``detail``, ``errors``).

Requests answered 429 or 503 with ``Retry-After`` are retried (``max_retries`` times, waiting as told, at
most ``max_retry_wait_s``) when they are safe to repeat: GET, PUT, DELETE, and a POST with an
``Idempotency-Key``.

    with SlamClient("http://127.0.0.1:8000") as c:
        op = c.upload("seq.zip", sensor="rgbd")
        op = c.wait_operation(op.id, progress=lambda op: print(op.metadata.frames_done))
        text = c.trajectory_text(op.response.session_id, format="tum")

One module on purpose, though over 500 lines: one client class whose methods mirror the API, with the
Server-Sent Events reader it needs.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Final, Literal, TypeVar

import httpx
from pydantic import BaseModel, TypeAdapter, ValidationError

from api.schemas import (
    Event,
    FrameAck,
    GpsBatch,
    GpsSample,
    GroundTruthAck,
    Health,
    ImuBatch,
    ImuSample,
    MapInfo,
    MapList,
    MapResponse,
    MetricsResponse,
    OdometryBatch,
    OdometrySample,
    Operation,
    Pose,
    Problem,
    Readiness,
    SampleBatchAck,
    Session,
    SessionCreate,
    SessionEvent,
    SessionList,
    TrajectoryResponse,
)
from slam_service.io.timestamps import format_seconds

M = TypeVar("M", bound=BaseModel)
Progress = Callable[[Operation], None]
"""Called with the operation each time it is polled (``metadata.stage``, ``frames_done``, ``frames_total``,
``fps``)."""

_EVENT: Final[TypeAdapter[Event]] = TypeAdapter(Event)
_SAFE_METHODS: Final = frozenset({"GET", "HEAD", "PUT", "DELETE"})
_RETRY_STATUSES: Final = frozenset({429, 503})
_CHUNK: Final = 1 << 20


class ClientError(Exception):
    """An error answer (4xx / 5xx) or an answer that does not fit the API's schema.

    ``status`` is the HTTP status (0 when the answer was not an HTTP error but malformed); ``problem`` the
    parsed problem body when the service sent one; ``body`` the raw text."""

    def __init__(self, status: int, message: str, problem: Problem | None = None, body: str = "") -> None:
        super().__init__(message)
        self.status = status
        self.problem = problem
        self.body = body

    @property
    def detail(self) -> str:
        return self.problem.detail if self.problem is not None else str(self)

    @property
    def errors(self) -> list[dict[str, Any]]:
        """The invalid fields of a 422 (``[{"loc": [...], "msg": ...}]``)."""
        if self.problem is None or self.problem.errors is None:
            return []
        return [e.model_dump() for e in self.problem.errors]


@dataclass(frozen=True)
class RawEvent:
    """A Server-Sent Event whose type :data:`api.schemas.Event` does not know (a newer service)."""

    id: int | None
    type: str
    data: str


def format_timestamp(t_ns: int) -> str:
    """Int nanoseconds -> the decimal seconds string the API reads exactly (``api.schemas.parse_timestamp``)."""
    if t_ns < 0:
        raise ValueError(f"timestamp must be >= 0 ns, got {t_ns}")
    return format_seconds(t_ns)


def _problem(response: httpx.Response) -> Problem | None:
    try:
        return Problem.model_validate(response.json())
    except (ValueError, ValidationError):
        return None


def _error(response: httpx.Response) -> ClientError:
    problem = _problem(response)
    what = f"{response.request.method} {response.request.url.path}"
    detail = problem.detail if problem is not None else response.text[:500]
    return ClientError(
        response.status_code, f"{what}: {response.status_code} {detail}", problem, response.text
    )


class SlamClient:
    """The API over one ``httpx.Client`` (module docstring). ``http`` replaces the client built here (e.g. a
    FastAPI ``TestClient``); ``timeout`` is per request [s] (uploads and event streams wait longer)."""

    def __init__(
        self,
        base_url: str = "http://127.0.0.1:8000",
        *,
        api_key: str | None = None,
        timeout: float = 60.0,
        max_retries: int = 3,
        max_retry_wait_s: float = 30.0,
        http: httpx.Client | None = None,
    ) -> None:
        headers = {"X-API-Key": api_key} if api_key else {}
        self.timeout = timeout
        self.max_retries = max_retries
        self.max_retry_wait_s = max_retry_wait_s
        self._own = http is None
        self.http = http or httpx.Client(base_url=base_url, timeout=timeout)
        self.http.headers.update(headers)

    def close(self) -> None:
        if self._own:
            self.http.close()

    def __enter__(self) -> SlamClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- transport -------------------------------------------------------------------------------------

    def request(self, method: str, path: str, **kw: Any) -> httpx.Response:
        """One request; an error answer raises :class:`ClientError`; 429 / 503 are retried when safe."""
        rewind: Sequence[BinaryIO] = kw.pop("rewind", ())
        headers = kw.get("headers") or {}
        retry = method in _SAFE_METHODS or "Idempotency-Key" in headers
        attempt = 0
        while True:
            response = self.http.request(method, path, **kw)
            if response.status_code < 400:
                return response
            wait = response.headers.get("Retry-After")
            if retry and response.status_code in _RETRY_STATUSES and wait and attempt < self.max_retries:
                try:
                    seconds = min(float(wait), self.max_retry_wait_s)
                except ValueError:
                    raise _error(response) from None
                attempt += 1
                for stream in rewind:  # file parts of a retried upload are sent again from their start
                    stream.seek(0)
                time.sleep(seconds)
                continue
            raise _error(response)

    def _json(self, method: str, path: str, model: type[M], **kw: Any) -> M:
        response = self.request(method, path, **kw)
        try:
            return model.model_validate_json(response.content)
        except ValidationError as e:
            raise ClientError(
                0, f"{method} {path}: the answer is not a {model.__name__}: {e}", body=response.text
            ) from None

    # --- health ----------------------------------------------------------------------------------------

    def healthz(self) -> Health:
        return self._json("GET", "/healthz", Health)

    def readyz(self) -> Readiness:
        """Readiness; a failed check raises :class:`ClientError` (503, its problem lists the checks)."""
        return self._json("GET", "/readyz", Readiness)

    def metrics_text(self) -> str:
        """The Prometheus exposition of ``/metrics``."""
        return self.request("GET", "/metrics").text

    # --- sessions --------------------------------------------------------------------------------------

    def create_session(self, setup: SessionCreate | Mapping[str, Any]) -> Session:
        body = setup.model_dump(mode="json") if isinstance(setup, SessionCreate) else dict(setup)
        return self._json("POST", "/v1/sessions", Session, json=body)

    def list_sessions(self, *, state: str | None = None, limit: int = 100) -> list[Session]:
        params: dict[str, Any] = {"limit": limit}
        if state is not None:
            params["state"] = state
        return self._json("GET", "/v1/sessions", SessionList, params=params).sessions

    def get_session(self, session_id: str) -> Session:
        return self._json("GET", f"/v1/sessions/{session_id}", Session)

    def delete_session(self, session_id: str) -> None:
        self.request("DELETE", f"/v1/sessions/{session_id}")

    # --- frames and samples ----------------------------------------------------------------------------

    def put_frame(
        self,
        session_id: str,
        seq: int,
        image: bytes,
        *,
        t: float | str | None = None,
        t_ns: int | None = None,
        right: bytes | None = None,
        depth: bytes | None = None,
    ) -> FrameAck:
        """Store frame ``seq`` (encoded PNG / JPEG parts); the timestamp as ``t`` seconds (a float, or a
        decimal string kept exactly) or ``t_ns`` (exact)."""
        if (t is None) == (t_ns is None):
            raise ValueError("give exactly one of t (seconds) and t_ns")
        if t_ns is not None:
            stamp = format_timestamp(t_ns)
        else:
            stamp = t if isinstance(t, str) else repr(float(t or 0.0))
        files = {"image": ("image", image, "application/octet-stream")}
        if right is not None:
            files["right"] = ("right", right, "application/octet-stream")
        if depth is not None:
            files["depth"] = ("depth", depth, "image/png")
        return self._json(
            "PUT", f"/v1/sessions/{session_id}/frames/{seq}", FrameAck, files=files, data={"timestamp": stamp}
        )

    def post_imu(
        self, session_id: str, samples: ImuBatch | Sequence[ImuSample | Mapping[str, Any]]
    ) -> SampleBatchAck:
        """A batch of IMU samples (``t`` [s], ``gyro`` [rad/s], ``accel`` [m/s^2] in the IMU frame)."""
        return self._samples(session_id, "imu", samples)

    def post_imu_csv(self, session_id: str, csv: str) -> SampleBatchAck:
        """IMU samples as EuRoC CSV (``timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z``): exact nanoseconds."""
        return self._json(
            "POST",
            f"/v1/sessions/{session_id}/imu",
            SampleBatchAck,
            content=csv.encode(),
            headers={"Content-Type": "text/csv"},
        )

    def post_odometry(
        self, session_id: str, samples: OdometryBatch | Sequence[OdometrySample | Mapping[str, Any]]
    ) -> SampleBatchAck:
        return self._samples(session_id, "odometry", samples)

    def post_gps(
        self, session_id: str, samples: GpsBatch | Sequence[GpsSample | Mapping[str, Any]]
    ) -> SampleBatchAck:
        return self._samples(session_id, "gps", samples)

    def _samples(self, session_id: str, stream: str, samples: Any) -> SampleBatchAck:
        body: Any
        if isinstance(samples, BaseModel):
            body = samples.model_dump(mode="json")
        else:
            body = [s.model_dump(mode="json") if isinstance(s, BaseModel) else dict(s) for s in samples]
        return self._json("POST", f"/v1/sessions/{session_id}/{stream}", SampleBatchAck, json=body)

    # --- results ---------------------------------------------------------------------------------------

    def pose(self, session_id: str) -> Pose:
        return self._json("GET", f"/v1/sessions/{session_id}/pose", Pose)

    def trajectory(
        self,
        session_id: str,
        *,
        keyframes: bool = False,
        covariance: bool = False,
        stage: Literal["online", "final"] | None = None,
    ) -> TrajectoryResponse:
        """The trajectory as JSON; ``covariance`` adds each keyframe pose's 6x6 marginal covariance from the
        backend's window (None for frames that are no keyframe). ``stage``: online (as tracked) or final
        (after :meth:`finish`; a 409 :class:`ClientError` before); None: the server's default, final once
        the session is finished, else online."""
        params = {"format": "json", "keyframes": str(keyframes).lower()}
        if covariance:
            params["covariance"] = "true"
        if stage is not None:
            params["stage"] = stage
        return self._json("GET", f"/v1/sessions/{session_id}/trajectory", TrajectoryResponse, params=params)

    def trajectory_text(
        self,
        session_id: str,
        *,
        format: Literal["tum", "kitti", "euroc"] = "tum",
        keyframes: bool = False,
        stage: Literal["online", "final"] | None = None,
    ) -> str:
        """The trajectory as TUM / KITTI / EuRoC text, as ``slam-service run`` writes it (the final stage:
        as ``run --final-ba`` writes it)."""
        params = {"format": format, "keyframes": str(keyframes).lower()}
        if stage is not None:
            params["stage"] = stage
        return self.request("GET", f"/v1/sessions/{session_id}/trajectory", params=params).text

    def map(
        self,
        session_id: str,
        *,
        limit: int | None = None,
        bbox: tuple[float, float, float, float, float, float] | None = None,
    ) -> MapResponse:
        """Landmarks as JSON; ``bbox`` = (xmin, ymin, zmin, xmax, ymax, zmax) in W [m]."""
        params: dict[str, Any] = {"format": "json"}
        if limit is not None:
            params["limit"] = limit
        if bbox is not None:
            params["bbox"] = ",".join(repr(float(v)) for v in bbox)
        return self._json("GET", f"/v1/sessions/{session_id}/map", MapResponse, params=params)

    def map_bytes(self, session_id: str, *, format: Literal["ply", "colmap"] = "ply") -> bytes:
        """The map as binary PLY, or a zip of the COLMAP text model."""
        return self.request("GET", f"/v1/sessions/{session_id}/map", params={"format": format}).content

    # --- maps (GET /v1/maps) ---------------------------------------------------------------------------

    def list_maps(self, *, limit: int = 100) -> list[MapInfo]:
        """The maps of the caller's finished stereo and RGB-D sessions (a map's id is its session's)."""
        return self._json("GET", "/v1/maps", MapList, params={"limit": limit}).maps

    def get_map(self, map_id: str) -> MapInfo:
        return self._json("GET", f"/v1/maps/{map_id}", MapInfo)

    def map_file(self, map_id: str) -> bytes:
        """The map file's bytes (``io/map_file.py``; ``slam-service map info`` reads it)."""
        return self.request("GET", f"/v1/maps/{map_id}/file").content

    def download(
        self, path: str, dest: str | os.PathLike[str], *, params: Mapping[str, Any] | None = None
    ) -> Path:
        """Stream ``GET path`` into the file ``dest`` (written to a temporary name, then renamed)."""
        out = Path(dest)
        tmp = out.with_name(f".{out.name}.part")
        with self.http.stream("GET", path, params=params, timeout=self.timeout) as response:
            if response.status_code >= 400:
                response.read()
                raise _error(response)
            with open(tmp, "wb") as f:
                for chunk in response.iter_bytes(_CHUNK):
                    f.write(chunk)
        os.replace(tmp, out)
        return out

    def events(
        self,
        session_id: str,
        *,
        last_event_id: int | None = None,
        reconnect: bool = True,
        max_reconnects: int = 10,
        read_timeout_s: float | None = None,
    ) -> Iterator[Event | RawEvent]:
        """The session's events as they happen (Server-Sent Events), typed by :data:`api.schemas.Event`.

        The iterator ends after a ``session`` event (the session was closed, failed or deleted: the server
        ends the stream then). A stream that drops or ends without one (the service restarting) is resumed
        with ``Last-Event-ID`` after the server's ``retry:`` delay, at most ``max_reconnects`` times in a
        row without an event in between (then the transport error is raised, or the iterator ends);
        ``reconnect=False`` never resumes. ``read_timeout_s`` bounds the silence between two messages (the
        server sends a keep-alive comment every 15 s); None waits forever."""
        cursor = last_event_id
        retry_s = 2.0
        failures = 0
        while True:
            headers = {"Accept": "text/event-stream"}
            if cursor is not None:
                headers["Last-Event-ID"] = str(cursor)
            timeout = httpx.Timeout(self.timeout, read=read_timeout_s)
            try:
                with self.http.stream(
                    "GET", f"/v1/sessions/{session_id}/events", headers=headers, timeout=timeout
                ) as response:
                    if response.status_code >= 400:
                        response.read()
                        raise _error(response)
                    for message in _sse_messages(response.iter_lines()):
                        if message.retry_ms is not None:
                            retry_s = message.retry_ms / 1000.0
                        if message.data is None:
                            continue
                        failures = 0
                        event = _parse_event(message)
                        if message.id is not None:
                            cursor = message.id
                        yield event
                        if isinstance(event, SessionEvent):
                            return  # the last event of the session's stream
            except (httpx.TransportError, httpx.StreamError):
                failures += 1
                if not reconnect or failures > max_reconnects:
                    raise
            else:  # ended without a session event: the service stopped
                failures += 1
                if not reconnect or failures > max_reconnects:
                    return
            time.sleep(retry_s)

    def put_ground_truth(self, session_id: str, tum: str | bytes | os.PathLike[str]) -> GroundTruthAck:
        """Store the ground truth: TUM text (``t tx ty tz qx qy qz qw``) of the left camera, or a file."""
        if isinstance(tum, os.PathLike):
            data = Path(tum).read_bytes()
        else:
            data = tum.encode() if isinstance(tum, str) else tum
        return self._json(
            "PUT",
            f"/v1/sessions/{session_id}/ground-truth",
            GroundTruthAck,
            content=data,
            headers={"Content-Type": "text/plain"},
        )

    def metrics(
        self,
        session_id: str,
        *,
        align: Literal["auto", "se3", "sim3", "none"] = "auto",
        rpe_delta: float = 1.0,
        rpe_unit: Literal["f", "m"] = "f",
    ) -> MetricsResponse:
        """ATE / RPE / drift of the session's trajectory against its ground truth."""
        return self._json(
            "GET",
            f"/v1/sessions/{session_id}/metrics",
            MetricsResponse,
            params={"align": align, "rpe_delta": rpe_delta, "rpe_unit": rpe_unit},
        )

    # --- uploads and operations ------------------------------------------------------------------------

    def upload(
        self,
        archive: str | os.PathLike[str],
        sensor: str,
        *,
        format: str = "auto",
        camera: str | os.PathLike[str] | None = None,
        idempotency_key: str | None = None,
        timeout_s: float | None = None,
        odometry: bool = False,
        gps: bool = False,
    ) -> Operation:
        """``POST /v1/uploads`` of an archive file (streamed from disk, never read whole); returns the new
        operation (or, with an ``idempotency_key`` used before for the same request, that operation).
        Without a key, one is made, so that a retried request cannot start the work twice. ``odometry`` and
        ``gps`` fuse the sequence's wheel odometry and GPS fixes."""
        key = idempotency_key or uuid.uuid4().hex
        path = Path(archive)
        with contextlib.ExitStack() as stack:
            f = stack.enter_context(open(path, "rb"))
            handles: list[BinaryIO] = [f]
            files: dict[str, Any] = {"archive": (path.name, f, "application/octet-stream")}
            if camera is not None:
                cam = stack.enter_context(open(camera, "rb"))
                handles.append(cam)
                files["camera"] = ("camera.yaml", cam, "application/yaml")
            return self._json(
                "POST",
                "/v1/uploads",
                Operation,
                files=files,
                data={"sensor": sensor, "format": format}
                | {k: "true" for k, on in (("odometry", odometry), ("gps", gps)) if on},
                headers={"Idempotency-Key": key},
                timeout=httpx.Timeout(self.timeout, write=timeout_s, read=timeout_s),
                rewind=handles,
            )

    def finish(
        self,
        session_id: str,
        *,
        wait: bool = True,
        progress: Progress | None = None,
        poll_s: float = 0.2,
        timeout_s: float | None = None,
    ) -> Operation:
        """``POST /v1/sessions/{id}:finish``: close the session and run its final bundle adjustment; with
        ``wait`` (the default) poll the operation until it is done (:meth:`wait_operation`) and return it
        done, else return it as the server answered. Safe to repeat: the session's operation is answered
        again."""
        op = self._json("POST", f"/v1/sessions/{session_id}:finish", Operation)
        if not wait or op.done:
            return op
        return self.wait_operation(op.id, progress=progress, poll_s=poll_s, timeout_s=timeout_s)

    def get_operation(self, operation_id: str) -> Operation:
        return self._json("GET", f"/v1/operations/{_op_id(operation_id)}", Operation)

    def cancel_operation(self, operation_id: str) -> Operation:
        """Ask the operation to stop (it stops between two frames; a finished one is unchanged)."""
        return self._json("POST", f"/v1/operations/{_op_id(operation_id)}:cancel", Operation)

    def wait_operation(
        self,
        operation_id: str,
        *,
        progress: Progress | None = None,
        poll_s: float = 0.2,
        timeout_s: float | None = None,
    ) -> Operation:
        """Poll the operation until it is done (``progress`` sees each poll); returns it done, whether it
        succeeded, failed or was cancelled. ``timeout_s`` raises :class:`TimeoutError` when passed."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            op = self.get_operation(operation_id)
            if progress is not None:
                progress(op)
            if op.done:
                return op
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(
                    f"operation {op.id} not done after {timeout_s:g} s (stage {op.metadata.stage}, "
                    f"{op.metadata.frames_done}/{op.metadata.frames_total} frames)"
                )
            time.sleep(poll_s)


def _op_id(name: str) -> str:
    """``operations/ID`` or ``ID`` -> ``ID``."""
    return name.removeprefix("operations/")


# ------------------------------------------------------------------------------------ Server-Sent Events
@dataclass
class _Message:
    id: int | None = None
    event: str = "message"
    data: str | None = None
    retry_ms: int | None = None


def _sse_messages(lines: Iterator[str]) -> Iterator[_Message]:
    """Messages of a ``text/event-stream`` (WHATWG HTML, "Server-sent events", 9.2.6): fields ``id``,
    ``event``, ``data`` (joined by newlines), ``retry``; ``:`` comments; a blank line dispatches."""
    msg = _Message()
    data: list[str] = []
    for raw in lines:
        line = raw.rstrip("\r\n")
        if not line:
            if data or msg.retry_ms is not None:
                msg.data = "\n".join(data) if data else None
                yield msg
            msg, data = _Message(), []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if name == "data":
            data.append(value)
        elif name == "event":
            msg.event = value
        elif name == "id":
            try:
                msg.id = int(value)
            except ValueError:
                msg.id = None
        elif name == "retry" and value.isdigit():
            msg.retry_ms = int(value)


def _parse_event(message: _Message) -> Event | RawEvent:
    assert message.data is not None
    try:
        doc = json.loads(message.data)
    except json.JSONDecodeError as e:
        raise ClientError(0, f"event {message.id}: data is not JSON: {e}", body=message.data) from None
    if isinstance(doc, dict):
        doc.setdefault("type", message.event)
        if message.id is not None:
            doc.setdefault("id", message.id)
        if doc.get("type") in ("pose", "keyframe", "tracking", "frame_error", "finished", "session"):
            try:
                return _EVENT.validate_python(doc)
            except ValidationError as e:
                raise ClientError(
                    0, f"event {message.id}: not an api.schemas event: {e}", body=message.data
                ) from None
    return RawEvent(message.id, message.event, message.data)
