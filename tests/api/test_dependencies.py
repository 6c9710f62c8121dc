"""api.dependencies: a module-level router mounted in two apps reaches each app's own state, and the
caller is authenticated once per request even when a route lists the dependency and takes it too."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends
from fastapi.testclient import TestClient

from api.dependencies import Caller, State, current_principal
from api.service_app import build_service_app
from api.settings import Settings

probe_router = APIRouter()


@probe_router.get("/probe", dependencies=[Depends(current_principal)])
def probe(state: State, caller: Caller) -> dict[str, Any]:
    return {"root": str(state.settings.data_dir), "owner": caller.owner_key_id}


def test_each_app_has_its_state_and_the_caller_spends_one_token(tmp_path: Path) -> None:
    apps = [
        build_service_app(
            Settings(data_dir=tmp_path / d, rate_limit_burst=2, rate_limit_per_s=1e-6),
            routers=(probe_router,),
        )
        for d in "ab"
    ]
    with TestClient(apps[0]) as a, TestClient(apps[1]) as b:
        assert a.get("/v1/probe").json() == {"root": str(tmp_path / "a"), "owner": None}
        assert a.get("/v1/probe").status_code == 200  # burst 2: two requests, one token each
        assert a.get("/v1/probe").status_code == 429
        assert b.get("/v1/probe").json()["root"] == str(tmp_path / "b")  # b's limiter is its own
        key = b.app.state.service.keyring.create("probe")  # type: ignore[attr-defined]
        assert b.get("/v1/probe").status_code == 401
        got = b.get("/v1/probe", headers={"X-API-Key": key.plaintext}).json()
        assert got["owner"] == key.record.id
