"""api.problems: RFC 9457 bodies, the error constructors, pydantic error translation, the ASGI layer that
rewrites the body limiter's plain 413, and the OpenAPI media-type rewrite."""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest
from pydantic import BaseModel, Field, ValidationError
from starlette.middleware.body_limit import MAX_BODY_SIZE_SCOPE_KEY
from starlette.types import Message, Receive, Scope, Send

from api.problems import (
    INCIDENT_SCOPE_KEY,
    PROBLEM_JSON,
    TYPE_BASE,
    ApiError,
    ProblemBodyMiddleware,
    error_items,
    problem_body,
    problem_media_types,
    problem_responses,
    status_title,
    summarise,
)
from api.schemas import Problem, SchemaError


def test_body_has_the_rfc_9457_members_and_extensions_cannot_replace_them() -> None:
    body = problem_body(
        409,
        "frame 3 was stored with other bytes",
        instance="/v1/sessions/a/frames/3",
        extensions={"status": 200, "seq": 3},
    )
    assert list(body)[:5] == ["type", "title", "status", "detail", "instance"]
    assert body["type"] == "about:blank" and body["title"] == "Conflict" and body["status"] == 409
    assert body["seq"] == 3
    Problem.model_validate(body)


def test_titles_are_rfc_9110_reason_phrases() -> None:
    assert status_title(404) == "Not Found"
    assert status_title(413) == "Content Too Large"  # RFC 9110 15.5.14 (Python still says "Request Entity")
    assert status_title(422) == "Unprocessable Content"
    assert status_title(429) == "Too Many Requests"
    assert status_title(599) == "HTTP 599"


@pytest.mark.parametrize(("after", "header"), [(0.0, "1"), (0.2, "1"), (1.0, "1"), (2.3, "3"), (60.0, "60")])
def test_retry_after_is_whole_seconds_rounded_up(after: float, header: str) -> None:
    e = ApiError.too_many_requests(after, "key k1 is over 100 requests/s")
    assert e.status == 429 and e.headers == {"Retry-After": header}
    assert e.extensions["retry_after_s"] == int(header)
    assert e.type == TYPE_BASE + "rate-limited"


def test_constructors() -> None:
    assert ApiError.unauthorized("no key").headers["WWW-Authenticate"].startswith("ApiKey")
    big = ApiError.content_too_large(1024)
    assert (
        big.status == 413 and "limit of 1024 bytes" in big.detail and big.extensions == {"limit_bytes": 1024}
    )
    assert (
        "send one of text/csv"
        in ApiError.unsupported_media_type("image/png", ["text/csv", "application/json"]).detail
    )
    assert ApiError.unavailable("draining", 2.5).headers == {"Retry-After": "3"}
    assert ApiError.not_found("x").type == "about:blank"
    with pytest.raises(ValueError, match="4xx or 5xx"):
        ApiError(302, "moved")


class _Form(BaseModel):
    n: int = Field(ge=1)
    name: str


def test_validation_errors_become_items_with_a_prefix() -> None:
    with pytest.raises(ValidationError) as info:
        _Form.model_validate({"n": 0})
    e = ApiError.from_validation_error(info.value, prefix=("body", "config"))
    assert e.status == 422 and e.type == TYPE_BASE + "validation-error"
    assert e.errors is not None
    assert [i["loc"] for i in e.errors] == [["body", "config", "n"], ["body", "config", "name"]]
    assert e.detail.startswith("2 invalid fields: body.config.n: Input should be greater than or equal to 1")


def test_schema_errors_keep_their_location() -> None:
    e = ApiError.from_schema_error(SchemaError("line 4: bad", ("body", "line 4")))
    assert e.errors == [{"loc": ["body", "line 4"], "msg": "line 4: bad"}]
    assert ApiError.from_schema_error(SchemaError("no samples")).errors == [
        {"loc": ["body"], "msg": "no samples"}
    ]


def test_error_items_strip_pydantic_prefixes_and_explain_json_errors() -> None:
    items = error_items(
        [
            {
                "type": "value_error",
                "loc": ("body", "cameras", 0),
                "msg": "Value error, takes 2 cameras",
                "input": "secret",
            },
            {
                "type": "json_invalid",
                "loc": ("body", 17),
                "msg": "JSON decode error",
                "ctx": {"error": "Expecting value"},
            },
        ]
    )
    assert items == [
        {"loc": ["body", "cameras", 0], "msg": "takes 2 cameras"},
        {"loc": ["body", 17], "msg": "JSON decode error at character 17: Expecting value"},
    ]
    assert "secret" not in json.dumps(items)  # inputs are never echoed


def test_summary_lists_the_first_three() -> None:
    items = [{"loc": ["body", f"f{i}"], "msg": "bad"} for i in range(5)]
    s = summarise(items)
    assert s.startswith("5 invalid fields: body.f0: bad; body.f1: bad; body.f2: bad")
    assert s.endswith("(and 2 more)")
    assert summarise([]) == "the request is invalid"


# -------------------------------------------------------------------------------- ASGI middleware
def run_asgi(app: Any, scope_extra: dict[str, Any] | None = None) -> tuple[list[Message], Scope]:
    scope: Scope = {"type": "http", "method": "POST", "path": "/v1/x", "headers": [], **(scope_extra or {})}
    sent: list[Message] = []

    async def receive() -> Message:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: Message) -> None:
        sent.append(message)

    asyncio.run(ProblemBodyMiddleware(app)(scope, receive, send))
    return sent, scope


def plain(status: int, body: bytes, content_type: bytes = b"text/plain; charset=utf-8") -> Any:
    async def app(scope: Scope, receive: Receive, send: Send) -> None:
        await send(
            {"type": "http.response.start", "status": status, "headers": [(b"content-type", content_type)]}
        )
        await send({"type": "http.response.body", "body": body[:5], "more_body": True})
        await send({"type": "http.response.body", "body": body[5:], "more_body": False})

    return app


def response_of(sent: list[Message]) -> tuple[int, dict[bytes, bytes], bytes]:
    start = [m for m in sent if m["type"] == "http.response.start"]
    assert len(start) == 1
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return start[0]["status"], dict(start[0]["headers"]), body


def test_plain_413_is_rewritten_into_a_problem_naming_the_limit() -> None:
    sent, _ = run_asgi(plain(413, b"Content Too Large"), {MAX_BODY_SIZE_SCOPE_KEY: 2048})
    status, headers, body = response_of(sent)
    assert status == 413 and headers[b"content-type"] == PROBLEM_JSON.encode()
    problem = json.loads(body)
    assert problem["detail"] == "the request body is larger than the limit of 2048 bytes"
    assert problem["instance"] == "/v1/x" and problem["limit_bytes"] == 2048
    assert int(headers[b"content-length"]) == len(body)


def test_other_responses_pass_through_untouched() -> None:
    for app, code, expected in [
        (plain(200, b"hello world"), 200, b"hello world"),
        (plain(413, b'{"already": "json"}', b"application/problem+json"), 413, b'{"already": "json"}'),
    ]:
        status, _, body = response_of(run_asgi(app)[0])
        assert (status, body) == (code, expected)


def test_a_logged_500_ends_the_request_cleanly_and_anything_else_propagates() -> None:
    def failing(mark: bool, complete: bool) -> Any:
        async def app(scope: Scope, receive: Receive, send: Send) -> None:
            await send({"type": "http.response.start", "status": 500, "headers": []})
            await send({"type": "http.response.body", "body": b"{}", "more_body": not complete})
            if mark:
                scope[INCIDENT_SCOPE_KEY] = "abc"
            raise RuntimeError("boom")

        return app

    sent, _ = run_asgi(failing(mark=True, complete=True))
    assert response_of(sent)[0] == 500
    for mark, complete in [(False, True), (True, False)]:
        with pytest.raises(RuntimeError, match="boom"):
            run_asgi(failing(mark, complete))


# ------------------------------------------------------------------------------------------ OpenAPI
def test_problem_schemas_move_to_application_problem_json() -> None:
    ref = {"schema": {"$ref": "#/components/schemas/Problem"}}
    doc: dict[str, Any] = {
        "paths": {
            "/x": {
                "get": {
                    "responses": {
                        "200": {
                            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Pose"}}}
                        },
                        "404": {"content": {"application/json": dict(ref)}},
                        "503": {
                            "content": {
                                "application/json": {
                                    "schema": {"$ref": "#/components/schemas/NotReadyProblem"}
                                }
                            }
                        },
                        "409": {
                            "content": {
                                "application/json": {"schema": {"$ref": "#/components/schemas/Other"}}
                            }
                        },
                    }
                }
            }
        }
    }
    r = problem_media_types(doc)["paths"]["/x"]["get"]["responses"]
    assert list(r["200"]["content"]) == ["application/json"]
    assert list(r["404"]["content"]) == [PROBLEM_JSON]
    assert list(r["503"]["content"]) == [PROBLEM_JSON]
    assert list(r["409"]["content"]) == ["application/json"]


def test_problem_responses_document_each_status() -> None:
    r = problem_responses(404, 422)
    assert set(r) == {404, 422} and r[404]["model"] is Problem
    assert "errors" in r[422]["description"]
