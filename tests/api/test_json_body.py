"""api.json_body: repeated keys refused at any depth (json.loads is the oracle of everything else), arrays
decoded element by element up to a count (the decoder's call count is the measure), byte limits from
Content-Length and from a chunked body, and StrictJsonRoute's 422 through FastAPI."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from api import json_body
from api.json_body import StrictJsonRoute, decode_json, decode_json_array, read_body
from api.problems import ApiError, install_problem_handlers

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=20,
)


@settings(max_examples=100, deadline=None)
@given(JSON_VALUES)
def test_documents_without_repeated_keys_decode_as_json_loads(doc: Any) -> None:
    text = json.dumps(doc).encode()
    assert decode_json(text) == json.loads(text)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('{"a": 1, "a": 2}', "a"),
        ('{"a": {"b": 1, "c": 2, "b": 3}}', "b"),
        ('[1, [{"x": 1}, {"y": 2, "y": 2}]]', "y"),
        ('{"\\u0061": 1, "a": 2}', "a"),  # the same key, escaped
    ],
)
def test_a_repeated_key_is_a_422_naming_it(text: str, key: str) -> None:
    with pytest.raises(ApiError) as info:
        decode_json(text.encode())
    assert info.value.status == 422
    assert f"duplicate key {key!r}" in info.value.detail
    assert info.value.errors == [{"loc": ["body"], "msg": info.value.detail.removeprefix("body: ")}]


def test_invalid_json_and_non_utf8_are_422() -> None:
    with pytest.raises(ApiError, match="JSON decode error at character 5"):
        decode_json(b'{"a":}')
    with pytest.raises(ApiError, match="not UTF-8 text"):
        decode_json(b'{"a": "\xff"}')


@pytest.mark.parametrize("sign", ["", "-"])
def test_an_integer_past_the_digit_limit_is_a_422_in_every_reader(sign: str) -> None:
    """Python's int() refuses > 4300 digits with a ValueError from inside json (a 500 before)."""
    longest = sign + "7" * json_body.MAX_INT_DIGITS
    assert decode_json(f'{{"a": {longest}}}'.encode()) == {"a": int(longest)}
    too_long = sign + "7" * (json_body.MAX_INT_DIGITS + 1)
    needle = f"a JSON integer of {json_body.MAX_INT_DIGITS + 1} digits"
    with pytest.raises(ApiError, match=needle) as info:
        decode_json(f'{{"a": {too_long}}}'.encode())
    assert info.value.status == 422 and info.value.errors[0]["loc"] == ["body"]
    with pytest.raises(ApiError, match=needle) as info:
        decode_json_array(f"[1, 2, {too_long}]".encode(), 10)
    assert info.value.errors[0]["loc"] == ["body", 2]


@settings(max_examples=100, deadline=None)
@given(st.lists(JSON_VALUES, max_size=8), st.sampled_from(["", " ", "\n\t "]))
def test_arrays_decode_element_by_element_as_json_loads(items: list[Any], ws: str) -> None:
    text = ws + json.dumps(items, indent=1 if ws else None) + ws
    assert decode_json_array(text.encode(), 8) == json.loads(text)


def test_the_element_past_the_limit_is_refused_without_decoding_the_rest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    decoded = 0
    original = json_body.decode_element

    def counting(text: str, pos: int) -> tuple[Any, int]:
        nonlocal decoded
        decoded += 1
        return original(text, pos)

    monkeypatch.setattr(json_body, "decode_element", counting)
    body = json.dumps([{"t": i} for i in range(10_000)]).encode()
    with pytest.raises(ApiError) as info:
        decode_json_array(body, 100, "gps samples")
    assert info.value.status == 422
    assert "more than 100 gps samples in one batch; the limit is 100" in info.value.detail
    assert info.value.errors is not None and info.value.errors[0]["loc"] == ["body", 100]
    assert decoded == 100
    decoded = 0
    assert len(decode_json_array(body, 10_000)) == 10_000 and decoded == 10_000


@pytest.mark.parametrize(
    ("text", "needle", "loc"),
    [
        ('{"t": 1}', "must be a JSON array", ["body"]),
        ("[1 2]", "expected ',' or ']'", ["body"]),
        ("[1,]", "JSON decode error at character 3", ["body", 1]),
        ("[1] x", "extra data after the array", ["body"]),
        ('[{"a": 1}, {"a": 1, "a": 2}]', "duplicate key 'a'", ["body", 1]),
        ("", "must be a JSON array", ["body"]),
    ],
)
def test_array_errors_name_the_element(text: str, needle: str, loc: list[Any]) -> None:
    with pytest.raises(ApiError) as info:
        decode_json_array(text.encode(), 10)
    assert needle in info.value.detail
    assert info.value.errors is not None and info.value.errors[0]["loc"] == loc


def test_an_empty_array_decodes() -> None:
    assert decode_json_array(b" [ ] ", 10) == []


# ---------------------------------------------------------------------------------- through FastAPI
class Body(BaseModel):
    a: int
    b: dict[str, int] = {}


@pytest.fixture
def client() -> Iterator[TestClient]:
    app = FastAPI()
    install_problem_handlers(app)
    app.router.route_class = StrictJsonRoute

    @app.post("/model")
    async def model(body: Body) -> dict[str, Any]:
        return body.model_dump()

    @app.post("/bounded")
    async def bounded(request: Request) -> dict[str, int]:
        return {"bytes": len(await read_body(request, 100, "the test body"))}

    with TestClient(app) as c:
        yield c


def test_strict_json_route_refuses_repeated_keys_and_keeps_fastapi_errors(client: TestClient) -> None:
    assert client.post("/model", json={"a": 1, "b": {"x": 2}}).json() == {"a": 1, "b": {"x": 2}}
    r = client.post(
        "/model", content=b'{"a": 1, "b": {"x": 2, "x": 3}}', headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert "duplicate key 'x'" in r.json()["detail"]
    r = client.post("/model", content=b'{"a": ', headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["errors"][0]["msg"].startswith("JSON decode error at character")
    r = client.post(
        "/model", content=b'{"a": ' + b"1" * 5000 + b"}", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422 and "a JSON integer of 5000 digits" in r.json()["detail"]
    r = client.post("/model", json={"a": "x"})
    assert r.status_code == 422 and r.json()["errors"][0]["loc"] == ["body", "a"]


def test_read_body_refuses_over_the_limit_by_length_or_by_chunks(client: TestClient) -> None:
    assert client.post("/bounded", content=b"x" * 100).json() == {"bytes": 100}
    r = client.post("/bounded", content=b"x" * 101)
    assert r.status_code == 413 and r.json()["limit_bytes"] == 100
    assert r.json()["detail"] == "the test body is larger than the limit of 100 bytes"
    r = client.post("/bounded", content=iter([b"x" * 60, b"x" * 60]))  # chunked: no Content-Length
    assert r.status_code == 413 and r.json()["limit_bytes"] == 100
