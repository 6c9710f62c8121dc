"""The sample logs ``imu_samples``, ``odometry_samples`` and ``gps_samples``: timed measurements of a
session's other sensors, beside its frames.

Sample logs are rows, not append-only files: a batch is appended in one transaction (acknowledged
all-or-nothing), a worker replays a time range with one indexed query, monotonicity per stream is checked
against ``MAX(t_ns)`` and no torn tail needs repairing after a crash. Samples are keyed by
``(session_id, t_ns)``: timestamps strictly increase per stream, and re-sending rows already stored with
the same values is a no-op (a retried batch), while a different value at a stored timestamp is a conflict.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.service.store.database import Aggregate
from slam_service.service.store.errors import INT64_MAX, ConflictError, StoreError, check_int
from slam_service.service.store.schema import SAMPLE_COLUMNS
from slam_service.service.store.sessions import require_open

SampleStream = Literal["imu", "odometry", "gps"]


@dataclass(frozen=True)
class Samples:
    """A time range of one sample stream: ``t_ns`` (N,) int64 and ``values`` (N, K) float64."""

    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]


@dataclass(frozen=True)
class AppendResult:
    appended: int
    duplicates: int


class SampleLogs(Aggregate):
    """The sample logs in ``db``, one per stream (``SAMPLE_COLUMNS`` names each stream's values)."""

    def append_samples(
        self, session_id: str, stream: SampleStream, t_ns: ArrayLike, values: ArrayLike
    ) -> AppendResult:
        """Append a batch of one stream atomically (module docstring)."""
        if stream not in SAMPLE_COLUMNS:
            raise StoreError(f"sample stream must be one of {', '.join(SAMPLE_COLUMNS)}, got {stream!r}")
        cols = SAMPLE_COLUMNS[stream]
        t = np.asarray(t_ns)
        v = np.asarray(values, dtype=np.float64)
        if t.ndim != 1 or not (np.issubdtype(t.dtype, np.integer) or t.size == 0):
            raise StoreError(
                f"{stream} t_ns must be a 1-D integer array, got shape {t.shape} dtype {t.dtype}"
            )
        t = t.astype(np.int64)
        if t.size == 0 and v.size == 0:
            v = v.reshape(0, len(cols))
        if v.shape != (t.size, len(cols)):
            raise StoreError(
                f"{stream} values must have shape ({t.size}, {len(cols)}) ({', '.join(cols)}), got {v.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
        if bad.size:
            c = cols[int(np.flatnonzero(~np.isfinite(v[bad[0]]))[0])]
            raise StoreError(f"{stream} sample {int(bad[0])} ({c}) is not finite: {v[bad[0]].tolist()}")
        if t.size and int(t.min()) < 0:
            raise StoreError(f"{stream} t_ns must be >= 0, got {int(t.min())} at sample {int(np.argmin(t))}")
        back = np.flatnonzero(np.diff(t) <= 0)
        if back.size:
            i = int(back[0]) + 1
            raise StoreError(f"{stream} t_ns must increase strictly: sample {i} has {t[i]} after {t[i - 1]}")
        table = f"{stream}_samples"
        with self.db.write() as conn:
            require_open(conn, session_id, f"{stream} samples")
            if t.size == 0:
                return AppendResult(0, 0)
            last = conn.execute(
                f"SELECT MAX(t_ns) FROM {table} WHERE session_id = ?", (session_id,)
            ).fetchone()[0]
            n_old = 0 if last is None else int(np.searchsorted(t, last, side="right"))
            if n_old:
                stored = {
                    r[0]: tuple(r[1:])
                    for r in conn.execute(
                        f"SELECT t_ns, {', '.join(cols)} FROM {table} WHERE session_id = ? AND t_ns BETWEEN ? AND ?",
                        (session_id, int(t[0]), int(t[n_old - 1])),
                    )
                }
                for i in range(n_old):
                    row = stored.get(int(t[i]))
                    if row != tuple(v[i].tolist()):
                        raise ConflictError(
                            f"{stream} sample {i} of session {session_id!r} at t_ns {int(t[i])} is not after the "
                            f"last stored sample ({last})"
                            + ("" if row is None else f" and differs from the stored one {list(row)}")
                        )
            conn.executemany(
                f"INSERT INTO {table} VALUES (?, ?, {', '.join('?' * len(cols))})",
                (
                    (session_id, int(ti), *vi)
                    for ti, vi in zip(t[n_old:].tolist(), v[n_old:].tolist(), strict=True)
                ),
            )
        return AppendResult(t.size - n_old, n_old)

    def read_samples(
        self, session_id: str, stream: SampleStream, *, start_ns: int | None = None, end_ns: int | None = None
    ) -> Samples:
        """Samples with ``start_ns <= t_ns <= end_ns`` (either bound optional) in time order."""
        if stream not in SAMPLE_COLUMNS:
            raise StoreError(f"sample stream must be one of {', '.join(SAMPLE_COLUMNS)}, got {stream!r}")
        cols = SAMPLE_COLUMNS[stream]
        lo = -1 if start_ns is None else check_int(start_ns, "start_ns", -1)
        hi = INT64_MAX if end_ns is None else check_int(end_ns, "end_ns", -1)
        rows = self.db.rows(
            f"SELECT t_ns, {', '.join(cols)} FROM {stream}_samples WHERE session_id = ? AND t_ns BETWEEN ? AND ? "
            "ORDER BY t_ns",
            (session_id, lo, hi),
        )
        t = np.array([r[0] for r in rows], dtype=np.int64)
        v = np.array([tuple(r[1:]) for r in rows], dtype=np.float64).reshape(len(rows), len(cols))
        return Samples(t, v)

    def last_sample_ns(self, session_id: str, stream: SampleStream) -> int | None:
        if stream not in SAMPLE_COLUMNS:
            raise StoreError(f"sample stream must be one of {', '.join(SAMPLE_COLUMNS)}, got {stream!r}")
        return self.db.rows(f"SELECT MAX(t_ns) FROM {stream}_samples WHERE session_id = ?", (session_id,))[0][
            0
        ]
