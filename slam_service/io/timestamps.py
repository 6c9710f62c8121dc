"""Timestamps in text files: decimal seconds <-> int nanoseconds, exactly (DESIGN.md Conventions).

Seconds are parsed as decimals, never through a float, so 1403715524.907143168 s is exactly
1403715524907143168 ns; digits past the ninth decimal round half-even. Written seconds have 9 decimals.
"""

from __future__ import annotations

import decimal

import numpy as np

NS_PER_S = 1_000_000_000
_INT64_MAX = int(np.iinfo(np.int64).max)
_DECIMAL = decimal.Context(prec=60, traps=[decimal.InvalidOperation, decimal.Overflow])
_NS_DECIMAL = decimal.Decimal(NS_PER_S)


class TimestampError(ValueError):
    """A timestamp that is not a finite number in the int64 nanosecond range (``where: what``)."""


def seconds_to_ns(token: str, where: str) -> int:
    """Decimal seconds -> int ns exactly; ``where`` (e.g. ``file:line``) prefixes the error message."""
    try:
        d = _DECIMAL.create_decimal(token)
        if not d.is_finite():
            raise TimestampError(f"{where}: timestamp {token!r} is not finite")
        ns = int(_DECIMAL.multiply(d, _NS_DECIMAL).to_integral_value(decimal.ROUND_HALF_EVEN))
    except decimal.DecimalException:
        raise TimestampError(f"{where}: timestamp {token!r} is not a number") from None
    if abs(ns) > _INT64_MAX:
        raise TimestampError(f"{where}: timestamp {token!r} s is outside the int64 ns range")
    return ns


def integer_ns(token: str, where: str) -> int:
    """An integer nanosecond timestamp (EuRoC csv). '1.5e18' is refused: a float-formatted timestamp
    has lost its nanoseconds."""
    try:
        ns = int(token)
    except ValueError:
        raise TimestampError(
            f"{where}: timestamp {token!r} is not an integer number of nanoseconds"
        ) from None
    if abs(ns) > _INT64_MAX:
        raise TimestampError(f"{where}: timestamp {token!r} ns is outside the int64 range")
    return ns


def format_seconds(ns: int) -> str:
    """int ns -> seconds with exactly 9 decimals (exact, no float)."""
    sign = "-" if ns < 0 else ""
    a = abs(int(ns))
    return f"{sign}{a // NS_PER_S}.{a % NS_PER_S:09d}"


def data_lines(text: str, comment: str = "#") -> list[tuple[int, str]]:
    """(1-based line number, stripped text) of the lines that are neither blank nor comments."""
    if text.startswith("\ufeff"):
        text = text[1:]
    out = []
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if s and not s.startswith(comment):
            out.append((i, s))
    return out
