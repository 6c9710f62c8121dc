"""The service as end-to-end tests run it: the app with the upload and result routers and a session
manager with real worker processes, served by uvicorn on a loopback port (``ThreadedServer``); and an
upload of a sequence folder through the client, waited for."""

from __future__ import annotations

import tarfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from api.routers import SERVICE_ROUTERS
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.client import SlamClient
from slam_service.service.server import ThreadedServer
from slam_service.service.sessions import SessionManager


@contextmanager
def live_service(
    root: Path, *, max_live: int = 2, imu_wait_s: float | None = None
) -> Iterator[ThreadedServer]:
    """The served app with its data under ``root``; ``imu_wait_s`` for the settings and the manager."""
    wait: dict[str, Any] = {} if imu_wait_s is None else {"imu_wait_s": imu_wait_s}

    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(state.frames, max_live=max_live, **wait)
        m.start()
        return m

    app = build_service_app(Settings(data_dir=root, **wait), routers=SERVICE_ROUTERS, hooks_factory=manager)
    with ThreadedServer(app) as s:
        yield s


def manager_of(server: ThreadedServer) -> SessionManager:
    m = server.server.config.app.state.service.hooks
    assert isinstance(m, SessionManager)
    return m


def upload_folder(server: ThreadedServer, folder: Path, sensor: str, tmp: Path, **options: bool) -> str:
    """Upload ``folder`` as a .tar.gz with ``sensor`` (and ``odometry`` / ``gps``), wait for the operation
    to succeed; the session it made."""
    archive = tmp / f"{folder.name}.tar.gz"
    with tarfile.open(archive, "w:gz") as t:
        t.add(folder, folder.name)
    with SlamClient(server.url, timeout=120.0) as client:
        op = client.upload(archive, sensor, **options)
        done = client.wait_operation(op.id, poll_s=0.2, timeout_s=900)
    assert done.metadata.state == "succeeded" and done.response is not None, done
    return done.response.session_id
