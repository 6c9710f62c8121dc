"""The one JSON reader of request bodies (DESIGN.md, "Conventions").

Python's ``json`` keeps the last of two equal keys and FastAPI reads bodies with it, so
``{"fu": 500, "fu": 5}`` would silently mean ``fu = 5``. Every JSON body the API parses goes through
:func:`decode_json`, which refuses a repeated key with a 422 naming it (and an integer longer than :data:`MAX_INT_DIGITS`
digits, which Python's ``int`` would refuse with an error of its own): FastAPI-parsed bodies through
:class:`StrictJsonRoute` (the ``route_class`` of a router), bodies a route reads itself by calling
:func:`decode_json` / :func:`decode_json_array`.

Sample batches are bounded before they are parsed whole: :func:`read_body` refuses a body over a byte
limit from its ``Content-Length`` (or as soon as a chunked body passes it), and
:func:`decode_json_array` decodes a top-level array element by element and stops at the first element
past its count limit, so an oversized batch costs at most the limit's worth of parsing.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Coroutine
from typing import Any, Final

from fastapi import Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute

from api.problems import ApiError

_WHITESPACE: Final = " \t\n\r"  # RFC 8259 insignificant whitespace


class JsonBodyError(json.JSONDecodeError):
    """A body that is JSON text but not acceptable JSON (a repeated key); ``problem`` is its 422."""

    def __init__(self, problem: ApiError, doc: str, pos: int) -> None:
        super().__init__(problem.detail, doc, pos)
        self.problem = problem


class _DuplicateKey(ValueError):
    def __init__(self, key: str, keys: list[str]) -> None:
        super().__init__(key)
        self.key = key
        self.keys = keys


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``object_pairs_hook``: the object as a dict, or :class:`_DuplicateKey` for its first repeated key."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key, [k for k, _ in pairs])
        out[key] = value
    return out


MAX_INT_DIGITS: Final = 4300
"""Digits a JSON integer may have (Python's ``int`` refuses longer decimal strings by default: a
``ValueError`` from deep inside ``json``, not a decode error)."""


class _NumberTooLong(ValueError):
    def __init__(self, digits: int) -> None:
        super().__init__(digits)
        self.digits = digits


def _bounded_int(text: str) -> int:
    """``parse_int``: the integer, or :class:`_NumberTooLong` past :data:`MAX_INT_DIGITS` digits."""
    digits = len(text) - text.startswith("-")
    if digits > MAX_INT_DIGITS:
        raise _NumberTooLong(digits)
    return int(text)


_DECODER: Final = json.JSONDecoder(object_pairs_hook=_unique_pairs, parse_int=_bounded_int)


def _duplicate_problem(e: _DuplicateKey, loc: list[str | int]) -> ApiError:
    keys = ", ".join(dict.fromkeys(e.keys))
    msg = (
        f"duplicate key {e.key!r} in a JSON object (keys: {keys}); each key may appear once, "
        "a repeated one would silently replace the first"
    )
    return ApiError.unprocessable(f"{'.'.join(map(str, loc))}: {msg}", [{"loc": loc, "msg": msg}])


def _long_number_problem(e: _NumberTooLong, loc: list[str | int]) -> ApiError:
    msg = f"a JSON integer of {e.digits} digits; integers may have at most {MAX_INT_DIGITS} digits"
    return ApiError.unprocessable(f"{'.'.join(map(str, loc))}: {msg}", [{"loc": loc, "msg": msg}])


def _text(body: bytes) -> str:
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError as e:
        msg = f"the JSON body is not UTF-8 text (byte {e.start})"
        raise ApiError.unprocessable(msg, [{"loc": ["body"], "msg": msg}]) from None


def _invalid(e: json.JSONDecodeError, loc: list[str | int]) -> ApiError:
    msg = f"JSON decode error at character {e.pos} (line {e.lineno} column {e.colno}): {e.msg}"
    return ApiError.unprocessable(f"{'.'.join(map(str, loc))}: {msg}", [{"loc": loc, "msg": msg}])


def decode_json(body: bytes) -> Any:
    """A JSON body as Python values; 422 (:class:`ApiError`) for invalid JSON or a repeated key."""
    text = _text(body)
    try:
        return _DECODER.decode(text)
    except _DuplicateKey as e:
        raise _duplicate_problem(e, ["body"]) from None
    except _NumberTooLong as e:
        raise _long_number_problem(e, ["body"]) from None
    except json.JSONDecodeError as e:
        raise _invalid(e, ["body"]) from None


def _skip_ws(text: str, pos: int) -> int:
    n = len(text)
    while pos < n and text[pos] in _WHITESPACE:
        pos += 1
    return pos


def decode_element(text: str, pos: int) -> tuple[Any, int]:
    """One JSON value of ``text`` starting at ``pos`` and the position after it (the C scanner's)."""
    return _DECODER.raw_decode(text, pos)


def decode_json_array(body: bytes, max_items: int, what: str = "samples") -> list[Any]:
    """A JSON body that must be an array of at most ``max_items`` elements, decoded one element at a
    time: the element past the limit is refused (422) without parsing the rest of the body."""
    text = _text(body)
    pos = _skip_ws(text, 0)
    if not text.startswith("[", pos):
        msg = f"the body must be a JSON array of {what}"
        raise ApiError.unprocessable(msg, [{"loc": ["body"], "msg": msg}])
    items: list[Any] = []
    pos = _skip_ws(text, pos + 1)
    if text.startswith("]", pos):
        pos += 1
    else:
        while True:
            if len(items) == max_items:
                msg = f"more than {max_items} {what} in one batch; the limit is {max_items}"
                raise ApiError.unprocessable(msg, [{"loc": ["body", max_items], "msg": msg}])
            try:
                value, pos = decode_element(text, pos)
            except _DuplicateKey as e:
                raise _duplicate_problem(e, ["body", len(items)]) from None
            except _NumberTooLong as e:
                raise _long_number_problem(e, ["body", len(items)]) from None
            except json.JSONDecodeError as e:
                raise _invalid(e, ["body", len(items)]) from None
            items.append(value)
            pos = _skip_ws(text, pos)
            if text.startswith(",", pos):
                pos = _skip_ws(text, pos + 1)
            elif text.startswith("]", pos):
                pos += 1
                break
            else:
                err = json.JSONDecodeError("expected ',' or ']' after an array element", text, pos)
                raise _invalid(err, ["body"])
    if _skip_ws(text, pos) != len(text):
        err = json.JSONDecodeError("extra data after the array", text, _skip_ws(text, pos))
        raise _invalid(err, ["body"])
    return items


async def read_body(request: Request, limit_bytes: int, what: str = "the request body") -> bytes:
    """The body, refused with 413 when over ``limit_bytes``: from ``Content-Length`` before reading any
    of it, else as soon as the chunks received pass the limit."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isascii() and declared.isdigit() and int(declared) > limit_bytes:
        raise _too_large(limit_bytes, what)
    chunks: list[bytes] = []
    size = 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit_bytes:
            raise _too_large(limit_bytes, what)
        chunks.append(chunk)
    return b"".join(chunks)


def _too_large(limit_bytes: int, what: str) -> ApiError:
    e = ApiError.content_too_large(limit_bytes, what)
    e.headers["Connection"] = "close"  # the rest of the body is not read
    return e


class StrictJsonRequest(Request):
    """A request whose :meth:`json` refuses repeated keys (FastAPI parses JSON bodies with it); other
    invalid JSON raises ``json.JSONDecodeError`` as Starlette's does, for FastAPI's own 422."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = json.loads(body, object_pairs_hook=_unique_pairs, parse_int=_bounded_int)
            except _DuplicateKey as e:
                # FastAPI turns a JSONDecodeError into its 422; StrictJsonRoute puts this problem back.
                raise JsonBodyError(_duplicate_problem(e, ["body"]), "", 0) from None
            except _NumberTooLong as e:
                raise JsonBodyError(_long_number_problem(e, ["body"]), "", 0) from None
        return self._json


class StrictJsonRoute(APIRoute):
    """An ``APIRoute`` whose JSON body is read by :func:`decode_json` (its 422 problems unchanged)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict_handler(request: Request) -> Response:
            try:
                return await handler(StrictJsonRequest(request.scope, request.receive))
            except RequestValidationError as e:
                if isinstance(e.__cause__, JsonBodyError):
                    raise e.__cause__.problem from None
                raise

        return strict_handler
