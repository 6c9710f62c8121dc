"""IMU samples as CSV text in EuRoC column order (``imu0/data.csv``; DESIGN.md, "Conventions"):
``timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]`` a line.

The timestamps are integer nanoseconds, read exactly (no float on the way). Lines starting with ``#``
(EuRoC's header) and blank lines are skipped; the timestamps increase strictly. The caller sets the bounds
it accepts (the HTTP API: sane MEMS magnitudes and a batch size); an error names the 1-based line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

_INT64_MAX: Final = 2**63 - 1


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


def parse_imu_csv(text: str, bounds: ImuCsvBounds = ImuCsvBounds()) -> ImuCsv:
    """EuRoC-ordered IMU CSV text -> :class:`ImuCsv`; :class:`ImuCsvError` names the first bad line."""
    t_list: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    for no, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != 7:
            raise ImuCsvError(f"line {no}: expected 7 comma-separated columns, got {len(fields)}", no)
        if not fields[0].isdigit():
            raise ImuCsvError(f"line {no}: timestamp {fields[0]!r} is not a non-negative integer of ns", no)
        t = int(fields[0])
        if t > _INT64_MAX:
            raise ImuCsvError(f"line {no}: timestamp {t} ns is outside the int64 range", no)
        try:
            v = [float(f) for f in fields[1:]]
        except ValueError:
            raise ImuCsvError(f"line {no}: a gyro / accel value is not a number: {fields[1:]}", no) from None
        if not all(math.isfinite(x) for x in v):
            raise ImuCsvError(f"line {no}: values must be finite, got {v}", no)
        why = norm_error(v[:3], bounds.max_gyro_rad_s, "gyro", "rad/s") or norm_error(
            v[3:], bounds.max_accel_m_s2, "accel", "m/s^2"
        )
        if why is not None:
            raise ImuCsvError(f"line {no}: {why}", no)
        if t_list and t <= t_list[-1]:
            raise ImuCsvError(
                f"line {no}: timestamp {t} ns is not after {t_list[-1]} ns (line {lines[-1]}); "
                "timestamps increase strictly within a batch",
                no,
            )
        t_list.append(t)
        rows.append(v)
        lines.append(no)
    if not rows:
        raise ImuCsvError("the CSV text has no samples")
    if bounds.max_samples is not None and len(rows) > bounds.max_samples:
        raise ImuCsvError(f"{len(rows)} samples in one batch; the limit is {bounds.max_samples}")
    return ImuCsv(np.array(t_list, dtype=np.int64), np.array(rows, dtype=np.float64))
