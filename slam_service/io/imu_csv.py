"""IMU samples as CSV text in EuRoC column order (``imu0/data.csv``; DESIGN.md, "Conventions"):
``timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]`` a line.

The timestamps are integer nanoseconds, read exactly (no float on the way). Lines starting with ``#``
(EuRoC's header) and blank lines are skipped; the timestamps increase strictly. The caller sets the bounds
it accepts (the HTTP API: sane MEMS magnitudes and a batch size); an error names the 1-based line.
"""

from __future__ import annotations

import io
import math
import re
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

_INT64_MAX: Final = 2**63 - 1
MAX_TIMESTAMP_DIGITS: Final = 20  # int64 nanoseconds have at most 19 digits; one leading zero is fine
_TIMESTAMP: Final = re.compile(rf"[0-9]{{1,{MAX_TIMESTAMP_DIGITS}}}")
_SHOWN_CHARS: Final = 32


class ImuCsvError(ValueError):
    """IMU CSV text that cannot be read; ``line`` is the 1-based line at fault (None: the whole text)."""

    def __init__(self, message: str, line: int | None = None) -> None:
        super().__init__(message)
        self.line = line


@dataclass(frozen=True)
class ImuCsvBounds:
    """What a caller accepts: ``|gyro| < max_gyro_rad_s``, ``|accel| < max_accel_m_s2``, at most
    ``max_samples`` samples (None: no bound)."""

    max_gyro_rad_s: float = math.inf
    max_accel_m_s2: float = math.inf
    max_samples: int | None = None


@dataclass(frozen=True)
class ImuCsv:
    """The samples: ``t_ns`` (N,) int64 and ``values`` (N, 6) float64 as ``gx gy gz ax ay az``."""

    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]


def norm_error(v: list[float], limit: float, what: str, unit: str) -> str | None:
    """Why ``|v|`` is not below ``limit`` (the message the API also gives for JSON samples), or None."""
    n = math.sqrt(sum(x * x for x in v))
    if n < limit:
        return None
    return f"|{what}| = {n:.6g} {unit} is not below the limit of {limit:g} {unit}"


def ascii_ns(field: str) -> int:
    """A timestamp field -> int ns: 1 to 20 ASCII digits (``isdigit`` also admits other scripts' digits,
    and ``int`` of thousands of digits is slow or refused), within int64; ValueError says why not (the
    readers of sample files, ``io/sample_csv.py``, share this grammar)."""
    if not _TIMESTAMP.fullmatch(field):
        shown = field if len(field) <= _SHOWN_CHARS else field[:_SHOWN_CHARS] + "..."
        raise ValueError(
            f"timestamp {shown!r} is not a non-negative integer of ns (1 to "
            f"{MAX_TIMESTAMP_DIGITS} ASCII digits 0-9; got {len(field)} characters)"
        )
    t = int(field)
    if t > _INT64_MAX:
        raise ValueError(f"timestamp {t} ns is outside the int64 range")
    return t


def ascii_floats(fields: list[str]) -> list[float] | None:
    """Value fields -> floats, or None when one is not an ASCII decimal (``float`` also reads other
    scripts' digits and ``1_0``); 'nan' and 'inf' are read: the caller checks finiteness."""
    if not all(f.isascii() and "_" not in f for f in fields):
        return None
    try:
        return [float(f) for f in fields]
    except ValueError:
        return None


def shown_fields(fields: list[str]) -> list[str]:
    """Fields as an error message shows them (each cut to a few dozen characters)."""
    return [f if len(f) <= _SHOWN_CHARS else f[:_SHOWN_CHARS] + "..." for f in fields]


def _timestamp(field: str, no: int) -> int:
    """A timestamp field -> int ns (:func:`ascii_ns`), as an error on line ``no``."""
    try:
        return ascii_ns(field)
    except ValueError as e:
        raise ImuCsvError(f"line {no}: {e}", no) from None


def _sample(no: int, s: str, bounds: ImuCsvBounds) -> tuple[int, list[float]]:
    """One data line -> (t_ns, [gx gy gz ax ay az]); :class:`ImuCsvError` names what is wrong."""
    fields = [f.strip() for f in s.split(",")]
    if len(fields) != 7:
        raise ImuCsvError(f"line {no}: expected 7 comma-separated columns, got {len(fields)}", no)
    t = _timestamp(fields[0], no)
    v = ascii_floats(fields[1:])
    if v is None:
        raise ImuCsvError(
            f"line {no}: a gyro / accel value is not a number (ASCII decimal): {shown_fields(fields[1:])}",
            no,
        )
    if not all(math.isfinite(x) for x in v):
        raise ImuCsvError(f"line {no}: values must be finite, got {v}", no)
    why = norm_error(v[:3], bounds.max_gyro_rad_s, "gyro", "rad/s") or norm_error(
        v[3:], bounds.max_accel_m_s2, "accel", "m/s^2"
    )
    if why is not None:
        raise ImuCsvError(f"line {no}: {why}", no)
    return t, v


def parse_imu_csv(text: str, bounds: ImuCsvBounds = ImuCsvBounds()) -> ImuCsv:
    """EuRoC-ordered IMU CSV text -> :class:`ImuCsv`; :class:`ImuCsvError` names the first bad line.

    Lines are read one at a time and the sample past ``bounds.max_samples`` is refused before anything
    after it is parsed."""
    t_list: list[int] = []
    rows: list[list[float]] = []
    last_line = 0
    # Universal newlines, as str.splitlines for \n, \r\n and \r, without a list of every line.
    for no, raw in enumerate(io.StringIO(text, newline=None), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        if bounds.max_samples is not None and len(rows) == bounds.max_samples:
            raise ImuCsvError(
                f"line {no}: more than {bounds.max_samples} samples in one batch; the limit is "
                f"{bounds.max_samples}",
                no,
            )
        t, v = _sample(no, s, bounds)
        if t_list and t <= t_list[-1]:
            raise ImuCsvError(
                f"line {no}: timestamp {t} ns is not after {t_list[-1]} ns (line {last_line}); "
                "timestamps increase strictly within a batch",
                no,
            )
        t_list.append(t)
        rows.append(v)
        last_line = no
    if not rows:
        raise ImuCsvError("the CSV text has no samples")
    return ImuCsv(np.array(t_list, dtype=np.int64), np.array(rows, dtype=np.float64))
