"""Property-based fuzzing of the whole HTTP API from its own OpenAPI schema (schemathesis): whatever
the schema allows a client to send, the service answers without a 5xx, through a real uvicorn."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck
from hypothesis import settings as hsettings

from api.service_app import build_service_app
from api.settings import Settings
from slam_service.service.server import ThreadedServer


@pytest.fixture(scope="module")
def server_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    data: Path = tmp_path_factory.mktemp("schemathesis")
    app = build_service_app(Settings(data_dir=data))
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
