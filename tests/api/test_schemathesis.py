"""Property-based fuzzing of the whole HTTP API from its own OpenAPI schema (schemathesis): whatever
the schema allows a client to send, the service answers without a 5xx, through a real uvicorn."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck
from hypothesis import settings as hsettings

from api.routers import SERVICE_ROUTERS
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.server import ThreadedServer
from slam_service.service.session_errors import CapacityError
from slam_service.service.sessions import SessionManager


@pytest.fixture(scope="module")
def server_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    data: Path = tmp_path_factory.mktemp("schemathesis")
    settings = Settings(data_dir=data, max_live_sessions=8)

    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(state.frames, max_live=settings.max_live_sessions, idle_timeout_s=5.0)
        m.start()
        return m

    # the app exactly as `slam-service serve` builds it: every router, a session manager with workers
    app = build_service_app(
        settings, routers=SERVICE_ROUTERS, hooks_factory=manager, status_for={CapacityError: 503}
    )
    with ThreadedServer(app) as server:
        yield server.url


# the checked-in schema (tests/api/test_openapi_drift.py keeps it equal to the app's)
schema = schemathesis.openapi.from_path(Path(__file__).resolve().parents[2] / "api" / "openapi.json")


@schema.parametrize()
@hsettings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case: schemathesis.Case, server_url: str) -> None:
    response = case.call(base_url=server_url, timeout=30)
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path}: {response.status_code} {response.text[:300]}"
    )
