"""Sample files of a sequence: IMU, wheel odometry and GPS as CSV in EuRoC column order.

One parser for the three files, in the EuRoC/ASL layout and beside a TUM layout's rgb.txt (what
``slam-service simulate`` writes; ``sim/sensor_files.py``)::

    IMU        imu0/data.csv      imu.csv        timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]
    odometry   odometry0/data.csv odometry.csv   timestamp [ns], v_x [m/s], omega_z [rad/s]
    GPS        gps0/data.csv      gps.csv        timestamp [ns], p_x, p_y, p_z [m], sigma [m]

The grammar is the API's IMU CSV (``io/imu_csv.py``): timestamps are 1 to 20 ASCII digits read exactly
as int ns, values ASCII decimals that must be finite, ``#`` lines (the header) and blank lines skipped.
The stamps of a file increase strictly: a repeated or earlier stamp, a wrong column count, a value that is
not a number or not finite, and a file without samples are a :class:`SampleCsvError` naming the file
(archive member) and 1-based line. A gap longer than ``gap_factor`` times the file's median period does
not stop the run: it is a warning naming file, line and gap (``Sequence.warnings``, as the readers'
other warnings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

from slam_service.io.imu_csv import ascii_floats, ascii_ns, shown_fields
from slam_service.io.sequence import DEFAULT_GAP_FACTOR, SequenceError, check_increasing
from slam_service.io.sequence_source import SequenceSource
from slam_service.io.timestamps import data_lines

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAX_GAP_WARNINGS: Final = 5  # per file; the rest are counted in one more warning


class SampleCsvError(SequenceError):
    """A sample file with a malformed line, stamps out of order, or no samples (``file:line: ...``)."""


@dataclass(frozen=True)
class SampleCsvFormat:
    """The columns of one kind of sample file after the timestamp; ``nonnegative`` of them must be >= 0."""

    kind: str
    columns: tuple[str, ...]
    nonnegative: tuple[str, ...] = ()


IMU_CSV: Final = SampleCsvFormat("IMU", ("w_x", "w_y", "w_z", "a_x", "a_y", "a_z"))
ODOMETRY_CSV: Final = SampleCsvFormat("odometry", ("v_x", "omega_z"))
GPS_CSV: Final = SampleCsvFormat("GPS", ("p_x", "p_y", "p_z", "sigma"), nonnegative=("sigma",))


@dataclass(frozen=True, eq=False)
class SampleTable:
    """A read sample file: ``t_ns`` (N,), ``values`` (N, len(columns)), the 1-based ``lines`` of the
    samples and the ``warnings`` (gaps)."""

    t_ns: IntArray
    values: FloatArray
    lines: IntArray
    warnings: tuple[str, ...] = ()


def _row(fields: list[str], fmt: SampleCsvFormat, where: str) -> tuple[int, list[float]]:
    n = 1 + len(fmt.columns)
    if len(fields) != n:
        raise SampleCsvError(
            f"{where}: expected {n} fields (timestamp [ns], {', '.join(fmt.columns)}), got {len(fields)}"
        )
    try:
        t = ascii_ns(fields[0])
    except ValueError as e:
        raise SampleCsvError(f"{where}: {e}") from None
    v = ascii_floats(fields[1:])
    if v is None:
        raise SampleCsvError(f"{where}: a field is not a number (ASCII decimal): {shown_fields(fields[1:])}")
    for col, x in zip(fmt.columns, v, strict=True):
        if not math.isfinite(x):
            raise SampleCsvError(f"{where}: a field is not finite: {col} = {x!r}")
        if col in fmt.nonnegative and x < 0.0:
            raise SampleCsvError(f"{where}: {col} must be >= 0, got {x!r}")
    return t, v


def find_gaps(t_ns: IntArray, lines: IntArray, name: str, gap_factor: float) -> list[str]:
    """Warnings for the steps longer than ``gap_factor`` times the median step (the first
    ``MAX_GAP_WARNINGS``, then a count of the rest)."""
    if t_ns.size < 3 or not math.isfinite(gap_factor):
        return []
    dt = np.diff(t_ns)
    median = float(np.median(dt))
    big = np.flatnonzero(dt > gap_factor * median)
    out = [
        f"{name}:{int(lines[k + 1])}: a gap of {int(dt[k]) * 1e-9:.6g} s after line {int(lines[k])} "
        f"({dt[k] / median:.3g} x the median period of {median * 1e-9:.6g} s; more than {gap_factor:g} x "
        "is reported)"
        for k in big[:MAX_GAP_WARNINGS].tolist()
    ]
    if big.size > MAX_GAP_WARNINGS:
        out.append(
            f"{name}: {big.size - MAX_GAP_WARNINGS} more gaps longer than {gap_factor:g} x the median "
            f"period of {median * 1e-9:.6g} s (the last at line {int(lines[big[-1] + 1])})"
        )
    return out


def parse_sample_csv(
    text: str, name: str, fmt: SampleCsvFormat, gap_factor: float = DEFAULT_GAP_FACTOR
) -> SampleTable:
    """A sample file's text -> :class:`SampleTable` (module docstring); ``name`` prefixes every message."""
    if not gap_factor > 1.0:
        raise ValueError(f"gap_factor must be > 1 (a multiple of the median period), got {gap_factor}")
    t_ns: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    for line, s in data_lines(text):
        t, v = _row([f.strip() for f in s.split(",")], fmt, f"{name}:{line}")
        t_ns.append(t)
        rows.append(v)
        lines.append(line)
    if not t_ns:
        raise SampleCsvError(f"{name}: no {fmt.kind} samples (the file has no data line)")
    try:
        check_increasing(t_ns, lines, name)
    except SequenceError as e:
        raise SampleCsvError(str(e)) from None
    stamps = np.array(t_ns, dtype=np.int64)
    at = np.array(lines, dtype=np.int64)
    values = np.array(rows, dtype=np.float64).reshape(len(rows), len(fmt.columns))
    return SampleTable(stamps, values, at, tuple(find_gaps(stamps, at, name, gap_factor)))


def read_sample_csv(
    source: SequenceSource, member: str, fmt: SampleCsvFormat, gap_factor: float = DEFAULT_GAP_FACTOR
) -> SampleTable:
    """The sample file ``member`` of a folder or archive (read within the source's limits)."""
    return parse_sample_csv(source.read_text(member), source.describe(member), fmt, gap_factor)


@dataclass(frozen=True, eq=False)
class SampleStreams:
    """The IMU, odometry and GPS samples of a sequence's sample files (empty arrays for a missing file)
    and the warnings of all three, as :class:`~slam_service.io.sequence.Sequence` takes them."""

    imu_t_ns: IntArray
    imu_gyro: FloatArray
    imu_accel: FloatArray
    odometry_t_ns: IntArray
    odometry_v: FloatArray
    odometry_omega: FloatArray
    gps_t_ns: IntArray
    gps_p_w: FloatArray
    gps_sigma: FloatArray
    warnings: tuple[str, ...]


def _table(
    source: SequenceSource, member: str | None, fmt: SampleCsvFormat, gap_factor: float
) -> SampleTable:
    if member is None or member not in source:
        empty = np.zeros((0, len(fmt.columns)))
        return SampleTable(np.zeros(0, np.int64), empty, np.zeros(0, np.int64))
    return read_sample_csv(source, member, fmt, gap_factor)


def read_sample_streams(
    source: SequenceSource,
    imu: str | None,
    odometry: str | None,
    gps: str | None,
    gap_factor: float = DEFAULT_GAP_FACTOR,
) -> SampleStreams:
    """The sample files ``imu``, ``odometry`` and ``gps`` of ``source`` that exist (None: not read)."""
    i = _table(source, imu, IMU_CSV, gap_factor)
    o = _table(source, odometry, ODOMETRY_CSV, gap_factor)
    g = _table(source, gps, GPS_CSV, gap_factor)
    return SampleStreams(
        imu_t_ns=i.t_ns,
        imu_gyro=i.values[:, :3],
        imu_accel=i.values[:, 3:],
        odometry_t_ns=o.t_ns,
        odometry_v=o.values[:, 0],
        odometry_omega=o.values[:, 1],
        gps_t_ns=g.t_ns,
        gps_p_w=g.values[:, :3],
        gps_sigma=g.values[:, 3],
        warnings=i.warnings + o.warnings + g.warnings,
    )
