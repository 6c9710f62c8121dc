"""io/timestamps.py: decimal seconds <-> int nanoseconds without a float (DESIGN.md Conventions).

Oracle: Python's Decimal arithmetic and integer division, independently of the module's decimal
context."""

from __future__ import annotations

from decimal import ROUND_HALF_EVEN, Decimal

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.io.timestamps import (
    NS_PER_S,
    TimestampError,
    data_lines,
    format_seconds,
    integer_ns,
    seconds_to_ns,
)

INT64_MAX = 2**63 - 1


@settings(max_examples=300, deadline=None)
@given(ns=st.integers(-INT64_MAX, INT64_MAX))
def test_format_then_parse_is_exact_over_the_int64_range(ns: int) -> None:
    text = format_seconds(ns)
    whole, frac = text.lstrip("-").split(".")
    assert len(frac) == 9 and (text.startswith("-") == (ns < 0))
    assert int(whole) * NS_PER_S + int(frac) == abs(ns)
    assert seconds_to_ns(text, "t") == ns


@settings(max_examples=300, deadline=None)
@given(whole=st.integers(0, 9_000_000_000), digits=st.text("0123456789", min_size=1, max_size=15))
def test_more_than_nine_decimals_round_half_even(whole: int, digits: str) -> None:
    token = f"{whole}.{digits}"
    expected = int((Decimal(token) * NS_PER_S).quantize(Decimal(1), rounding=ROUND_HALF_EVEN))
    assert seconds_to_ns(token, "t") == expected


@pytest.mark.parametrize(
    ("token", "ns"),
    [
        ("1403715524.907143168", 1403715524907143168),  # 19 digits: a float would lose the last ones
        ("1.403715278862139940e+09", 1403715278862139940),
        ("0.0000000005", 0),
        ("0.0000000015", 2),
        ("-1.25", -1_250_000_000),
        ("7", 7_000_000_000),
    ],
)
def test_known_timestamps(token: str, ns: int) -> None:
    assert seconds_to_ns(token, "t") == ns


@pytest.mark.parametrize(
    ("token", "message"),
    [
        ("abc", r"f.txt:3: timestamp 'abc' is not a number"),
        ("nan", r"f.txt:3: timestamp 'nan' is not finite"),
        ("inf", r"f.txt:3: timestamp 'inf' is not finite"),
        ("1e10", r"outside the int64 ns range"),
    ],
)
def test_bad_seconds_name_where_they_are(token: str, message: str) -> None:
    with pytest.raises(TimestampError, match=message):
        seconds_to_ns(token, "f.txt:3")


def test_integer_nanoseconds() -> None:
    assert integer_ns("1403715524907143168", "c") == 1403715524907143168
    with pytest.raises(
        TimestampError, match=r"c:2: timestamp '1.5e18' is not an integer number of nanoseconds"
    ):
        integer_ns("1.5e18", "c:2")  # a float-formatted timestamp has lost its nanoseconds
    with pytest.raises(TimestampError, match="outside the int64 range"):
        integer_ns(str(INT64_MAX + 1), "c:2")


def test_format_seconds_small_and_negative() -> None:
    assert format_seconds(0) == "0.000000000"
    assert format_seconds(5) == "0.000000005"
    assert format_seconds(-1) == "-0.000000001"
    assert format_seconds(1_000_000_000) == "1.000000000"


def test_data_lines_skip_blanks_comments_and_a_bom() -> None:
    text = "\ufeff# header\n\n 1.0 a \n#x\n2.0 b\r\n"
    assert data_lines(text) == [(3, "1.0 a"), (5, "2.0 b")]
    assert data_lines("% c\n1\n", comment="%") == [(2, "1")]
