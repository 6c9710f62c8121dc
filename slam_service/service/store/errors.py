"""What the store raises, and the integer check every store call makes on its arguments."""

from __future__ import annotations

from typing import Any, Final

import numpy as np

from slam_service.io.timestamps import format_seconds

INT64_MAX: Final = 2**63 - 1


class StoreError(Exception):
    """The store cannot do what was asked; the message names the record, field or file."""


class NotFoundError(StoreError):
    """A session, frame, operation, key or snapshot does not exist (or is not visible to this owner)."""


class ConflictError(StoreError):
    """The request contradicts what is stored (a frame seq taken by other bytes, a finished operation...)."""


class FrameOrderConflict(ConflictError):
    """A new frame whose seq is below the session's latest stored seq, put with ``in_order`` (live frames
    are processed in seq order, so it could never be processed live)."""

    def __init__(self, session_id: str, seq: int, latest_seq: int) -> None:
        super().__init__(
            f"frame seq {seq} of session {session_id!r} arrives after seq {latest_seq}: live frames must "
            "arrive in increasing seq order (frames are processed in seq order); nothing was stored"
        )
        self.session_id = session_id
        self.seq = seq
        self.latest_seq = latest_seq


class FrameTimeConflict(ConflictError):
    """A new frame whose timestamp is not after that of the session's latest stored seq, put with
    ``in_order``: a live frame's timestamp must increase with seq, or the trajectory's times would repeat
    or go backwards. Nothing was stored."""

    def __init__(self, session_id: str, seq: int, t_ns: int, previous_seq: int, previous_t_ns: int) -> None:
        super().__init__(
            f"frame seq {seq} of session {session_id!r} has timestamp {format_seconds(t_ns)} s, not after "
            f"seq {previous_seq}'s {format_seconds(previous_t_ns)} s: a live frame's timestamp must increase "
            "with seq; nothing was stored"
        )
        self.session_id = session_id
        self.seq = seq
        self.t_ns = t_ns
        self.previous_seq = previous_seq
        self.previous_t_ns = previous_t_ns


def check_int(value: Any, what: str, lo: int = 0, hi: int = INT64_MAX) -> int:
    """``value`` as an int in ``[lo, hi]`` (bools and floats refused), else :class:`StoreError` naming ``what``."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not lo <= int(value) <= hi:
        raise StoreError(f"{what} must be an integer in [{lo}, {hi}], got {value!r}")
    return int(value)
