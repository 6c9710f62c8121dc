"""Helpers the aggregates share: the owner filter of a query, and JSON object columns."""

from __future__ import annotations

import dataclasses
import enum
import json
import sqlite3
from typing import Any, Final, Literal, TypeVar

from slam_service.service.store.errors import StoreError


class _Any(enum.Enum):
    ANY = "any"


ANY_OWNER: Final = _Any.ANY
"""Owner filter that matches every owner: for workers and administration, never for a request."""

OwnerFilter = str | None | Literal[_Any.ANY]
"""An API key id (sessions of that key), ``None`` (sessions created in open mode) or :data:`ANY_OWNER`."""


def owner_clause(owner: OwnerFilter, column: str = "owner_key_id") -> tuple[str, tuple[Any, ...]]:
    """The ``AND ...`` condition (and its parameters) that keeps the rows ``owner`` may see."""
    if owner is ANY_OWNER:
        return "", ()
    if owner is None:
        return f" AND {column} IS NULL", ()
    return f" AND {column} = ?", (owner,)


def owner_text(owner: OwnerFilter) -> str:
    """How a not-found message names the owner filter."""
    if owner is ANY_OWNER:
        return ""
    return " for open-mode requests" if owner is None else f" for API key {owner!r}"


def json_dump(value: Any, what: str) -> str:
    """``value`` (a dict) as canonical JSON text; :class:`StoreError` naming ``what`` otherwise."""
    if not isinstance(value, dict):
        raise StoreError(f"{what} must be a JSON object (dict), got {type(value).__name__}")
    try:
        return json.dumps(value, allow_nan=False, sort_keys=True, separators=(",", ":"))
    except (TypeError, ValueError) as e:
        raise StoreError(f"{what} is not JSON-serialisable: {e}") from e


def json_load(text: str | None) -> Any:
    return None if text is None else json.loads(text)


R = TypeVar("R")


def record(cls: type[R], row: sqlite3.Row, **decoded: Any) -> R:
    """The record dataclass ``cls`` of a row whose columns are named as its fields; ``decoded`` gives the
    fields stored in another form (a JSON column, a flag)."""
    fields = dataclasses.fields(cls)  # type: ignore[arg-type]
    return cls(**{f.name: decoded[f.name] if f.name in decoded else row[f.name] for f in fields})
