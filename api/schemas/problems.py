"""RFC 9457 problem bodies (``application/problem+json``), as every error answer carries them."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from api.schemas.common import ResponseModel
from api.schemas.health import Check


# ------------------------------------------------------------------------------------------ problems
class ProblemItem(ResponseModel):
    """One invalid field."""

    loc: list[str | int] = Field(
        description="where: 'body' / 'query' / 'path' / 'header', then keys and indices"
    )
    msg: str = Field(description="what is wrong")


class Problem(BaseModel):
    """An RFC 9457 problem body (``application/problem+json``); extension members may follow."""

    model_config = ConfigDict(extra="allow")
    type: str = Field("about:blank", description="URI of the problem type; about:blank = just the status")
    title: str = Field(description="short summary of the problem type")
    status: int = Field(ge=400, le=599, description="HTTP status code")
    detail: str = Field(description="what was wrong with this request")
    instance: str | None = Field(None, description="the request path")
    errors: list[ProblemItem] | None = Field(None, description="the invalid fields, for 422")


class NotReadyProblem(Problem):
    """``GET /readyz`` when a check fails (503)."""

    checks: list[Check] = Field(description="every check; at least one failed")
