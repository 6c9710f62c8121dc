"""API keys, ``/healthz`` and ``/readyz``."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import Field

from api.schemas.common import (
    Id,
    RequestModel,
    ResponseModel,
)


# ------------------------------------------------------------------------------------- keys, health
class ApiKeyCreate(RequestModel):
    """Request for a new API key."""

    name: str = Field(min_length=1, max_length=100, description="who or what the key is for")


class ApiKeyCreated(ResponseModel):
    """A new API key: ``key`` is shown this once (only its hash is stored); send it as ``X-API-Key``."""

    id: Id
    name: str = Field(description="who or what the key is for")
    key: str = Field(min_length=16, description="the secret; store it now, it cannot be shown again")
    created_at: datetime = Field(description="creation time (UTC)")


class ApiKey(ResponseModel):
    """An API key without its secret."""

    id: Id
    name: str = Field(description="who or what the key is for")
    created_at: datetime = Field(description="creation time (UTC)")
    revoked_at: datetime | None = Field(None, description="revocation time (UTC); a revoked key is refused")


class Health(ResponseModel):
    """``GET /healthz``: the process answers."""

    status: Literal["ok"] = Field("ok", description="always ok when the process answers")
    version: str = Field(description="slam-service version")


class Check(ResponseModel):
    """One readiness check."""

    name: str = Field(description="what was checked (data_dir, store, workers...)")
    ok: bool = Field(description="true when usable")
    detail: str | None = Field(None, description="why the check failed")


class Readiness(ResponseModel):
    """``GET /readyz`` when every check passes."""

    status: Literal["ready"] = Field("ready", description="always ready with status 200")
    checks: list[Check] = Field(description="every check, all passed")
