"""Run the HTTP service under uvicorn (``slam-service serve``).

This module sits in the service layer, below ``api`` (DESIGN.md, "Layers"), so it does not import the app:
the caller builds it (``api.service_app.build_service_app(settings)``) and hands it over with the settings,
which are read through :class:`ListenSettings` (``api.settings.Settings`` fits it). Nothing here imports
gtsam: the API process never does (DESIGN.md, "Process model").

The listening socket is bound here, before uvicorn starts, so that port 0 ("any free port") yields a real
address to report (``on_ready``) and a bind failure is one clear :class:`ServerError`. uvicorn handles
SIGINT / SIGTERM in the main thread: in-flight requests finish, then the app's lifespan closes the store.
When the shutdown begins the server sets the app's ``app.state.stopping`` (a ``threading.Event``, if it
has one: ``api.service_app`` does), so that long responses -- event streams -- end cleanly at once
instead of being cut at the graceful-shutdown timeout.
:class:`ThreadedServer` runs the same server in a background thread (end-to-end tests, benchmarks, demo).

Connection limits (:class:`ServerLimits`; the defaults are the documented ones) keep slow or idle clients
from holding the server: a request's line and headers must arrive within ``header_timeout_s`` of the
connection opening or of the previous response (uvicorn has no such timeout: :class:`_H11Protocol` adds
it; a client that sent part of a request gets ``408`` then the connection closes, one that sent nothing is
closed), an idle keep-alive connection closes after ``keep_alive_s``, a request line and headers still
incomplete after ``max_header_bytes`` (h11's bound on what it buffers) or not HTTP/1.1 get ``400``, and
beyond ``max_concurrency`` open connections or running requests (uvicorn's ``limit_concurrency``) a request
gets ``503`` with ``Retry-After: 1`` before the app sees it. These answers are ``application/problem+json``
(``about:blank``, a ``detail`` saying which limit), as the app's own errors are. A request body is not timed
here: the routes bound what they read.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from http import HTTPStatus
from types import FrameType, TracebackType
from typing import Any, Final, Protocol

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

PIXEL_LIMIT_ENV: Final = "OPENCV_IO_MAX_IMAGE_PIXELS"
GRACEFUL_SHUTDOWN_S: Final = 10

logger = logging.getLogger("slam_service.server")


@dataclass(frozen=True)
class ServerLimits:
    """How long and how much a client may take (module docstring); the defaults are the documented values."""

    header_timeout_s: float = 10.0  # request line + headers, from connect or from the previous response
    keep_alive_s: float = 5.0  # an idle keep-alive connection (uvicorn's timeout_keep_alive)
    max_concurrency: int = 200  # open connections or running requests (uvicorn's limit_concurrency)
    max_header_bytes: int = 16 * 1024  # an incomplete request head (h11_max_incomplete_event_size)

    def __post_init__(self) -> None:
        if not (self.header_timeout_s > 0 and self.keep_alive_s > 0):
            raise ValueError(f"timeouts must be positive: {self}")
        if self.max_concurrency < 1 or self.max_header_bytes < 1024:
            raise ValueError(f"max_concurrency must be >= 1 and max_header_bytes >= 1024: {self}")


class ServerError(RuntimeError):
    """The server cannot bind its address or did not start (the message says which)."""


class ListenSettings(Protocol):
    """The settings the server reads (``api.settings.Settings`` has them)."""

    @property
    def host(self) -> str: ...

    @property
    def port(self) -> int: ...

    @property
    def max_image_pixels(self) -> int: ...


def bind_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port`` (port 0: any free port), IPv4 or IPv6 by the address."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as e:
        raise ServerError(f"cannot resolve the listen address {host!r}: {e.strerror}") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
    except OSError as e:
        sock.close()
        raise ServerError(f"cannot listen on {_format(host, port)}: {e.strerror or e}") from None
    sock.set_inheritable(True)
    return sock


def _format(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def socket_url(sock: socket.socket) -> str:
    """``http://host:port`` of a bound socket."""
    host, port = sock.getsockname()[:2]
    return f"http://{_format(host, port)}"


class _Config(uvicorn.Config):
    """uvicorn's configuration with the header timeout :class:`_H11Protocol` reads."""

    def __init__(self, app: Any, *, header_timeout_s: float, **kwargs: Any) -> None:
        super().__init__(app, **kwargs)
        self.header_timeout_s = header_timeout_s


def _problem_json(status: int, detail: str) -> bytes:
    """An ``about:blank`` problem document (RFC 9457), as ``api.problems`` writes one, for the answers the
    server gives before the app sees a request."""
    title = HTTPStatus(status).phrase
    return json.dumps({"type": "about:blank", "title": title, "status": status, "detail": detail}).encode()


class _H11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a deadline for each request's line and headers: it runs while the
    connection waits for a request (from connect, and again after each response) and stops once h11 has
    parsed the request; partial data does not restart it (a byte at a time must not hold the connection)."""

    _header_timer: asyncio.TimerHandle | None = None
    _waiting_after: object = None  # the request cycle that was current when the wait began
    _got_bytes = False
    _bytes_waiting = 0  # bytes received since the wait for a request began

    def __init__(self, config: uvicorn.Config, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        # uvicorn's own check answers a text/plain 503: the same check, made by _admit, answers a problem
        limit, self.limit_concurrency = self.limit_concurrency, None
        if limit is not None:
            self.app = self._admit(self.app, limit)

    def _admit(self, app: Any, limit: int) -> Any:
        """``app`` behind uvicorn's ``limit_concurrency`` check, with a problem+json 503 beyond it."""

        async def admitted(scope: Any, receive: Any, send: Any) -> None:
            # uvicorn counts before it adds the request's task; this task is in self.tasks already
            if scope["type"] != "http" or (len(self.connections) < limit and len(self.tasks) <= limit):
                await app(scope, receive, send)
                return
            logger.warning("exceeded the concurrency limit (%d); answering 503", limit)
            body = _problem_json(
                503,
                f"the server is at its limit of {limit} open connections or requests at once; retry later",
            )
            await send(
                {
                    "type": "http.response.start",
                    "status": 503,
                    "headers": [
                        (b"content-type", b"application/problem+json"),
                        (b"content-length", str(len(body)).encode()),
                        (b"retry-after", b"1"),
                        (b"connection", b"close"),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": body, "more_body": False})

        return admitted

    def send_400_response(self, msg: str) -> None:
        """uvicorn's 400 for what h11 cannot parse, as a problem saying what was wrong."""
        limit = self.config.h11_max_incomplete_event_size
        if self._header_timer is not None and limit is not None and self._bytes_waiting > limit:
            detail = f"the request line and headers are larger than {limit} bytes"
        else:
            detail = f"the request is not valid HTTP/1.1 ({msg.rstrip('.')})"
        body = _problem_json(400, detail)
        headers = [
            (b"content-type", b"application/problem+json"),
            (b"content-length", str(len(body)).encode()),
            (b"connection", b"close"),
        ]
        for event in (
            h11.Response(status_code=400, headers=headers, reason=b"Bad Request"),
            h11.Data(data=body),
            h11.EndOfMessage(),
        ):
            self.transport.write(self.conn.send(event) or b"")
        self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._wait_for_request()

    def connection_lost(self, exc: Exception | None) -> None:
        self._stop_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        self._got_bytes = self._got_bytes or bool(data)
        self._bytes_waiting += len(data)
        super().data_received(data)

    def handle_events(self) -> None:
        super().handle_events()
        if self._header_timer is not None and self.cycle is not self._waiting_after:
            self._stop_timer()  # h11 parsed a whole request line and headers: the app has it now

    def on_response_complete(self) -> None:
        super().on_response_complete()  # may start a pipelined request (a new, unfinished cycle)
        if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
            self._wait_for_request()

    def _wait_for_request(self) -> None:
        self._stop_timer()
        self._waiting_after, self._got_bytes, self._bytes_waiting = self.cycle, False, 0
        timeout = float(getattr(self.config, "header_timeout_s", ServerLimits.header_timeout_s))
        self._header_timer = self.loop.call_later(timeout, self._headers_too_slow, timeout)

    def _stop_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_too_slow(self, timeout: float) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        if self._got_bytes:
            # h11 cannot answer a request it has not parsed: the 408 is written as raw bytes, then closed
            detail = f"the request line and headers did not arrive within {timeout:g} s"
            logger.info("closing a connection from %s: %s", self.client, detail)
            body = _problem_json(408, detail)
            self.transport.write(
                b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/problem+json\r\n"
                b"connection: close\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body)
            )
        self.timeout_keep_alive_handler()  # uvicorn's own close: h11 told, then the transport closed


class _Server(uvicorn.Server):
    """uvicorn's server, telling ``on_ready`` its URL once the app's start-up succeeded."""

    def __init__(self, config: uvicorn.Config, url: str, on_ready: Callable[[str], None] | None) -> None:
        super().__init__(config)
        self.url = url
        self._on_ready = on_ready

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.started and self._on_ready is not None:
            self._on_ready(self.url)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        """Tell the app that shutdown begins (module docstring) before uvicorn waits for open responses."""
        stopping = getattr(getattr(self.config.app, "state", None), "stopping", None)
        if isinstance(stopping, threading.Event):
            stopping.set()
        await super().shutdown(sockets)


def make_server(
    app: Any,
    sock: socket.socket,
    *,
    log_level: str = "info",
    access_log: bool = False,
    on_ready: Callable[[str], None] | None = None,
    limits: ServerLimits = ServerLimits(),
) -> _Server:
    """A uvicorn server for the ASGI ``app`` on the bound ``sock`` (run it with ``server.run([sock])``),
    with the connection ``limits`` (module docstring)."""
    host, port = sock.getsockname()[:2]
    config = _Config(
        app,
        header_timeout_s=limits.header_timeout_s,
        http=_H11Protocol,
        timeout_keep_alive=limits.keep_alive_s,
        limit_concurrency=limits.max_concurrency,
        h11_max_incomplete_event_size=limits.max_header_bytes,
        host=host,
        port=port,
        lifespan="on",  # a failed start-up (store, recovery) stops the server instead of serving errors
        ws="none",
        log_level=log_level,
        access_log=access_log,
        server_header=False,
        timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
    )
    return _Server(config, socket_url(sock), on_ready)


def serve(
    settings: ListenSettings,
    app: Any,
    *,
    log_level: str = "info",
    on_ready: Callable[[str], None] | None = None,
) -> None:
    """Serve ``app`` on ``settings.host:port`` until SIGINT / SIGTERM (blocks).

    Sets ``OPENCV_IO_MAX_IMAGE_PIXELS`` to the pixel limit for the worker processes spawned from here
    (OpenCV reads it once at import; DESIGN.md, "Measured"). ``on_ready(url)`` runs once the app started."""
    os.environ[PIXEL_LIMIT_ENV] = str(settings.max_image_pixels)
    sock = bind_socket(settings.host, settings.port)
    server = make_server(app, sock, log_level=log_level, on_ready=on_ready)
    # Once shut down, uvicorn re-raises the signal that stopped it to the handler it found: for SIGTERM
    # that is this no-op, so a stop request returns from serve() (exit status 0); SIGINT keeps Python's
    # KeyboardInterrupt.
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _stopped) if in_main else None
    try:
        server.run(sockets=[sock])
    except SystemExit as e:  # uvicorn exits this way when the app's start-up fails (logged above)
        if not server.started:
            raise ServerError(
                f"the service did not start on {server.url}: its start-up failed (see the log)"
            ) from e
        raise
    finally:
        sock.close()
        if in_main:
            signal.signal(signal.SIGTERM, previous)


def _stopped(signum: int, frame: FrameType | None) -> None:
    """SIGTERM after uvicorn's graceful shutdown: nothing is left to do."""


class ThreadedServer:
    """The server of :func:`make_server` in a daemon thread: ``with ThreadedServer(app) as s: s.url``."""

    def __init__(
        self,
        app: Any,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        log_level: str = "warning",
        limits: ServerLimits = ServerLimits(),
    ) -> None:
        self._sock = bind_socket(host, port)
        self._ready = threading.Event()
        self.server = make_server(
            app, self._sock, log_level=log_level, on_ready=lambda _: self._ready.set(), limits=limits
        )
        self.url = self.server.url
        self._thread = threading.Thread(target=self._run, name=f"uvicorn {self.url}", daemon=True)
        self._error: BaseException | None = None

    def _run(self) -> None:
        try:
            self.server.run(sockets=[self._sock])
        except BaseException as e:  # SystemExit from a failed start-up included
            self._error = e
        finally:
            self._ready.set()

    def start(self, timeout_s: float = 30.0) -> ThreadedServer:
        """Start and wait until the app's start-up finished."""
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise ServerError(f"the server on {self.url} did not start within {timeout_s:g} s")
        if not self.server.started:
            self._sock.close()
            raise ServerError(f"the server on {self.url} did not start: {self._error!r}")
        return self

    def stop(self, timeout_s: float = 30.0) -> None:
        """Ask the server to exit (graceful: the lifespan shutdown runs) and wait for the thread."""
        self.server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        self._sock.close()

    def __enter__(self) -> ThreadedServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
