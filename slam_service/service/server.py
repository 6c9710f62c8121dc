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
"""

from __future__ import annotations

import os
import signal
import socket
import threading
from collections.abc import Callable
from types import FrameType, TracebackType
from typing import Any, Final, Protocol

import uvicorn

PIXEL_LIMIT_ENV: Final = "OPENCV_IO_MAX_IMAGE_PIXELS"
GRACEFUL_SHUTDOWN_S: Final = 10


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
) -> _Server:
    """A uvicorn server for the ASGI ``app`` on the bound ``sock`` (run it with ``server.run([sock])``)."""
    host, port = sock.getsockname()[:2]
    config = uvicorn.Config(
        app,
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
        self, app: Any, host: str = "127.0.0.1", port: int = 0, *, log_level: str = "warning"
    ) -> None:
        self._sock = bind_socket(host, port)
        self._ready = threading.Event()
        self.server = make_server(app, self._sock, log_level=log_level, on_ready=lambda _: self._ready.set())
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
