"""RFC 9457 problem bodies for every error (every error is a JSON problem
body whose message says what was wrong; a bad request never breaks the server).

Bodies are ``{"type", "title", "status", "detail", "instance", "errors": [{"loc", "msg"}]}`` served as
``application/problem+json``. ``type`` is ``about:blank`` when the status says it all (RFC 9457, 4.2.1),
else a ``tag:`` URI of :data:`TYPE_BASE`. Handlers cover FastAPI's request validation (422 naming the
fields), HTTP exceptions (404 unknown route, 405 with ``Allow``, the body limiter's 413), :class:`ApiError`
(raised by routes: 409, 429 with ``Retry-After``...), other modules' typed errors mapped to a status by
:func:`install_problem_handlers`, and a catch-all 500 that logs the traceback under an incident id and
returns only that id.

Starlette's body limiter answers a request whose ``Content-Length`` is over the limit with a plain-text
413 from outside the exception handlers (and also when the route never reads the body);
:class:`ProblemBodyMiddleware`, the outermost layer, rewrites that answer into a problem body.
"""

from __future__ import annotations

import http
import logging
import math
import uuid
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.body_limit import MAX_BODY_SIZE_SCOPE_KEY
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.schemas import NotReadyProblem, Problem, SchemaError

PROBLEM_JSON: Final = "application/problem+json"
TYPE_BASE: Final = "tag:slam-service,2026:problems/"
INCIDENT_SCOPE_KEY: Final = "slam_service.incident"
logger = logging.getLogger("api.problems")

# RFC 9110 names where Python's http module still has the RFC 7231 ones.
_TITLES: Final = {413: "Content Too Large", 422: "Unprocessable Content"}
_SHOWN_ERRORS: Final = 3


def status_title(status: int) -> str:
    """The RFC 9110 reason phrase of a status code (the title of an about:blank problem)."""
    return _TITLES.get(status) or _phrase(status) or f"HTTP {status}"


def _phrase(status: int) -> str:
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return ""


class ApiError(Exception):
    """An error a route reports to the client: status, a detail that says what was wrong, and extras.

    ``type_slug`` names a problem type under :data:`TYPE_BASE` (None: about:blank); ``errors`` are
    ``{"loc": [...], "msg": ...}`` items; ``extensions`` are extra members of the body.
    """

    def __init__(
        self,
        status: int,
        detail: str,
        *,
        type_slug: str | None = None,
        title: str | None = None,
        errors: Sequence[Mapping[str, Any]] | None = None,
        headers: Mapping[str, str] | None = None,
        extensions: Mapping[str, Any] | None = None,
    ) -> None:
        if not 400 <= status <= 599:
            raise ValueError(f"ApiError status must be 4xx or 5xx, got {status}")
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.type = "about:blank" if type_slug is None else TYPE_BASE + type_slug
        self.title = title or status_title(status)
        self.errors = None if errors is None else [dict(e) for e in errors]
        self.headers = dict(headers or {})
        self.extensions = dict(extensions or {})

    @classmethod
    def bad_request(cls, detail: str) -> ApiError:
        return cls(400, detail)

    @classmethod
    def unauthorized(cls, detail: str) -> ApiError:
        """401 with the challenge RFC 9110 requires: the key goes in the X-API-Key header."""
        return cls(401, detail, headers={"WWW-Authenticate": 'ApiKey header="X-API-Key"'})

    @classmethod
    def forbidden(cls, detail: str) -> ApiError:
        return cls(403, detail)

    @classmethod
    def not_found(cls, detail: str) -> ApiError:
        return cls(404, detail)

    @classmethod
    def conflict(cls, detail: str) -> ApiError:
        return cls(409, detail)

    @classmethod
    def content_too_large(cls, limit_bytes: int, what: str = "the request body") -> ApiError:
        return cls(
            413,
            f"{what} is larger than the limit of {limit_bytes} bytes",
            type_slug="content-too-large",
            extensions={"limit_bytes": limit_bytes},
        )

    @classmethod
    def unsupported_media_type(cls, got: str | None, allowed: Sequence[str]) -> ApiError:
        return cls(
            415, f"Content-Type {got or '(none)'} is not accepted here; send one of {', '.join(allowed)}"
        )

    @classmethod
    def unprocessable(cls, detail: str, errors: Sequence[Mapping[str, Any]] | None = None) -> ApiError:
        return cls(422, detail, type_slug="validation-error", errors=errors or [])

    @classmethod
    def too_many_requests(cls, retry_after_s: float, detail: str) -> ApiError:
        """429 with ``Retry-After`` in whole seconds, rounded up (RFC 9110 delay-seconds), at least 1."""
        seconds = max(1, math.ceil(retry_after_s))
        return cls(
            429,
            detail,
            type_slug="rate-limited",
            headers={"Retry-After": str(seconds)},
            extensions={"retry_after_s": seconds},
        )

    @classmethod
    def unavailable(cls, detail: str, retry_after_s: float | None = None) -> ApiError:
        headers = {} if retry_after_s is None else {"Retry-After": str(max(1, math.ceil(retry_after_s)))}
        return cls(503, detail, headers=headers)

    @classmethod
    def from_validation_error(cls, exc: ValidationError, prefix: Sequence[str | int] = ("body",)) -> ApiError:
        """422 from a pydantic error raised while validating part of a request (e.g. a form or a config)."""
        items = error_items(exc.errors(include_url=False, include_input=False), prefix)
        return cls.unprocessable(summarise(items), items)

    @classmethod
    def from_schema_error(cls, exc: SchemaError) -> ApiError:
        """422 from a :class:`api.schemas.SchemaError` (CSV bodies, multipart timestamps)."""
        loc = list(exc.loc) if exc.loc else ["body"]
        return cls.unprocessable(str(exc), [{"loc": loc, "msg": str(exc)}])


# ------------------------------------------------------------------------------------------- bodies
def problem_body(
    status: int,
    detail: str,
    *,
    instance: str | None,
    type_uri: str = "about:blank",
    title: str | None = None,
    errors: Sequence[Mapping[str, Any]] | None = None,
    extensions: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON object of a problem; extension members never replace the standard ones."""
    body: dict[str, Any] = {
        "type": type_uri,
        "title": title or status_title(status),
        "status": status,
        "detail": detail,
        "instance": instance,
    }
    if errors is not None:
        body["errors"] = [{"loc": list(e["loc"]), "msg": str(e["msg"])} for e in errors]
    for key, value in (extensions or {}).items():
        body.setdefault(key, value)
    return body


def problem_response(
    request: Request | None,
    status: int,
    detail: str,
    *,
    headers: Mapping[str, str] | None = None,
    **kw: Any,
) -> Response:
    """A problem+json response (no body for statuses that forbid one, e.g. 304)."""
    if status < 200 or status in (204, 205, 304):
        return Response(status_code=status, headers=dict(headers or {}))
    instance = None if request is None else request.url.path
    return JSONResponse(
        problem_body(status, detail, instance=instance, **kw),
        status_code=status,
        headers=dict(headers or {}),
        media_type=PROBLEM_JSON,
    )


def error_items(
    errors: Iterable[Mapping[str, Any]], prefix: Sequence[str | int] = ()
) -> list[dict[str, Any]]:
    """pydantic / FastAPI error dicts -> ``{"loc", "msg"}`` items (no input echoed back)."""
    items = []
    for e in errors:
        msg = str(e.get("msg", ""))
        if e.get("type") == "json_invalid":
            reason = (e.get("ctx") or {}).get("error")
            pos = e.get("loc", ())[-1:] or ["?"]
            msg = f"JSON decode error at character {pos[0]}" + (f": {reason}" if reason else "")
        msg = msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")
        items.append({"loc": [*prefix, *e.get("loc", ())], "msg": msg})
    return items


def summarise(items: Sequence[Mapping[str, Any]]) -> str:
    """'2 invalid fields: body.a.0: msg; body.b: msg' (the first few)."""
    if not items:
        return "the request is invalid"
    shown = "; ".join(
        f"{'.'.join(map(str, i['loc'])) or '(request)'}: {i['msg']}" for i in items[:_SHOWN_ERRORS]
    )
    more = f" (and {len(items) - _SHOWN_ERRORS} more)" if len(items) > _SHOWN_ERRORS else ""
    noun = "invalid field" if len(items) == 1 else "invalid fields"
    return f"{len(items)} {noun}: {shown}{more}"


# ----------------------------------------------------------------------------------------- handlers
async def validation_error_handler(request: Request, exc: Exception) -> Response:
    """FastAPI's RequestValidationError -> 422 listing every invalid field by location."""
    assert isinstance(exc, RequestValidationError)
    items = error_items(exc.errors())
    return problem_response(
        request,
        422,
        summarise(items),
        type_uri=TYPE_BASE + "validation-error",
        title="Invalid request",
        errors=items,
    )


async def http_exception_handler(request: Request, exc: Exception) -> Response:
    """Starlette / FastAPI HTTPException -> problem; the router's bare 404 / 405 / 413 get a useful detail."""
    assert isinstance(exc, StarletteHTTPException)
    status = exc.status_code
    headers = dict(exc.headers or {})
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    generic = detail in ("", status_title(status), _phrase(status))
    if generic and status == 404:
        detail = f"no resource at {request.method} {request.url.path}"
    elif generic and status == 405:
        allowed = headers.get("Allow") or headers.get("allow") or ""
        detail = f"{request.method} is not allowed on {request.url.path}" + (
            f"; allowed: {allowed}" if allowed else ""
        )
    elif generic and status == 413:
        return _too_large_response(request.scope)  # the body limiter's, for a chunked body
    return problem_response(request, status, detail, headers=headers)


async def api_error_handler(request: Request, exc: Exception) -> Response:
    """:class:`ApiError` -> its problem."""
    assert isinstance(exc, ApiError)
    return problem_response(
        request,
        exc.status,
        exc.detail,
        headers=exc.headers,
        type_uri=exc.type,
        title=exc.title,
        errors=exc.errors,
        extensions=exc.extensions,
    )


async def unhandled_error_handler(request: Request, exc: Exception) -> Response:
    """Anything else -> 500: the traceback goes to the log under an incident id, the client gets the id."""
    incident = uuid.uuid4().hex[:16]
    logger.error(
        "unhandled %s on %s %s (incident %s)",
        type(exc).__name__,
        request.method,
        request.url.path,
        incident,
        exc_info=exc,
    )
    request.scope[INCIDENT_SCOPE_KEY] = incident
    return problem_response(
        request,
        500,
        f"the server failed to handle this request; the error was logged as incident {incident}",
        type_uri=TYPE_BASE + "internal-error",
        extensions={"incident": incident},
    )


def _status_handler(status: int) -> Any:
    async def handler(request: Request, exc: Exception) -> Response:
        return problem_response(request, status, str(exc) or status_title(status))

    return handler


def install_problem_handlers(app: FastAPI, status_for: Mapping[type[Exception], int] | None = None) -> None:
    """Register every problem handler on ``app``; ``status_for`` maps other modules' errors to a status
    (their message becomes the detail), e.g. ``{store.NotFoundError: 404, store.ConflictError: 409}``."""
    app.add_exception_handler(RequestValidationError, validation_error_handler)
    app.add_exception_handler(StarletteHTTPException, http_exception_handler)
    app.add_exception_handler(ApiError, api_error_handler)
    for exc_type, status in (status_for or {}).items():
        if not 400 <= status <= 599:
            raise ValueError(f"status for {exc_type.__name__} must be 4xx or 5xx, got {status}")
        app.add_exception_handler(exc_type, _status_handler(status))
    app.add_exception_handler(Exception, unhandled_error_handler)


# -------------------------------------------------------------------------------------- middleware
def _too_large_response(scope: Scope) -> Response:
    limit = scope.get(MAX_BODY_SIZE_SCOPE_KEY)
    detail = (
        f"the request body is larger than the limit of {limit} bytes"
        if isinstance(limit, int)
        else "the request body is larger than the limit"
    )
    extensions = {"limit_bytes": limit} if isinstance(limit, int) else {}
    body = problem_body(
        413,
        detail,
        instance=scope.get("path"),
        type_uri=TYPE_BASE + "content-too-large",
        extensions=extensions,
    )
    return JSONResponse(body, status_code=413, media_type=PROBLEM_JSON, headers={"Connection": "close"})


class ProblemBodyMiddleware:
    """Outermost ASGI layer: turns the body limiter's plain-text 413 into a problem body, and ends a
    request cleanly once its 500 problem was sent and logged (so the server does not log it twice)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        replacing = False
        complete = False

        async def send_wrapper(message: Message) -> None:
            nonlocal replacing, complete
            if message["type"] == "http.response.start" and message["status"] == 413:
                content_type = dict(message.get("headers", [])).get(b"content-type", b"")
                replacing = content_type.startswith(b"text/plain")
            if replacing:
                if message["type"] == "http.response.body" and not message.get("more_body", False):
                    await _too_large_response(scope)(scope, receive, send)
                    complete = True
                return
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                complete = True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except Exception:
            if complete and INCIDENT_SCOPE_KEY in scope:
                return  # logged with its incident id by unhandled_error_handler; the 500 was sent
            raise


# --------------------------------------------------------------------------------------- OpenAPI
_PROBLEM_MODELS: Final = (Problem.__name__, NotReadyProblem.__name__)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem bodies for ``statuses`` (see
    :func:`problem_media_types`, which moves them to application/problem+json)."""
    out: dict[int | str, dict[str, Any]] = {}
    for s in statuses:
        desc = "Invalid request: `errors` lists the fields" if s == 422 else status_title(s)
        out[s] = {"model": Problem, "description": desc}
    return out


def problem_content(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """Problem responses documented as application/problem+json explicitly, for routes whose success is not
    JSON: FastAPI would list a ``model`` response under the route's media type (text/event-stream...)."""
    ref = {"$ref": f"#/components/schemas/{Problem.__name__}"}
    return {
        s: {"description": status_title(s), "content": {PROBLEM_JSON: {"schema": ref}}}
        for s in sorted(set(statuses))
    }


def problem_media_types(schema: dict[str, Any]) -> dict[str, Any]:
    """In an OpenAPI document, serve the problem schemas of 4xx/5xx responses as application/problem+json."""
    for path in schema.get("paths", {}).values():
        for operation in path.values():
            for status, response in operation.get("responses", {}).items():
                content = response.get("content", {})
                if str(status)[:1] not in ("4", "5") or "application/json" not in content:
                    continue
                ref = content["application/json"].get("schema", {}).get("$ref", "")
                if ref.rsplit("/", 1)[-1] in _PROBLEM_MODELS:
                    content[PROBLEM_JSON] = content.pop("application/json")
    return schema
