"""What every API model shares: limits, the strict request and lenient response bases, the time
conversions of the wire, vector and matrix field types, and :class:`SchemaError` (DESIGN.md, "Conventions").

Metres, radians, seconds; ``T_a_b`` maps coordinates in b to a and travels as 4 rows of 4 numbers;
quaternions are Hamilton ``(w, x, y, z)``; the camera frame is x right, y down, z forward; pixel (0, 0) is
the centre of the top-left pixel. Timestamps are float seconds on the wire and ``int`` nanoseconds inside:
:func:`seconds_to_ns` converts through the float's shortest decimal form, so a timestamp written with up
to 17 significant digits arrives exactly (microseconds at Unix-epoch magnitudes; send IMU as EuRoC CSV
for exact nanoseconds). The decimal arithmetic is :mod:`slam_service.io.timestamps`'s, so the API and the
sequence files agree to the nanosecond.

Request bodies are strict (no string-to-number coercion, unknown keys are errors, NaN / Infinity are
rejected); validators raise :class:`SchemaError`, which FastAPI reports as a 422 problem naming the field.
"""

from __future__ import annotations

import math
import re
from datetime import UTC, datetime, timedelta
from typing import Annotated, Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from slam_service.io.imu_csv import norm_error
from slam_service.io.timestamps import TimestampError, format_seconds
from slam_service.io.timestamps import seconds_to_ns as decimal_seconds_to_ns

# ------------------------------------------------------------------------------------------ limits
MAX_TIMESTAMP_S: Final = 9.2e9  # int64 nanoseconds end at 9.22e9 s (year 2262)
MAX_GYRO_RAD_S: Final = 35.0  # |gyro| bound: ~2000 deg/s, the largest common MEMS range
MAX_ACCEL_M_S2: Final = 160.0  # |accel| bound: 16 g, the largest common MEMS range
MAX_SPEED_M_S: Final = 100.0  # |v| bound of wheel odometry
MAX_YAW_RATE_RAD_S: Final = MAX_GYRO_RAD_S  # |omega| bound of wheel odometry
MAX_GPS_POSITION_M: Final = 1.0e7  # |p_w| bound (ECEF coordinates are ~6.4e6 m)
MAX_GPS_SIGMA_M: Final = 1.0e4
MAX_BATCH_SAMPLES: Final = 100_000
# A batch body's bytes: 100,000 samples of ~500 bytes, room for pretty-printed JSON with 17-digit numbers.
MAX_BATCH_BYTES: Final = 48 * 1024 * 1024
MAX_EXTRINSIC_TRANSLATION_M: Final = 100.0
RIGID_TOL: Final = 1e-6  # max |R^T R - I| of a rotation (geometry.rotations.ROTATION_TOL)
MAX_IMAGE_SIDE: Final = 65_535
ID_PATTERN: Final = r"^[A-Za-z0-9_-]{1,64}$"

TrajectoryFormat = Literal["json", "tum", "kitti", "euroc"]
MapFormat = Literal["json", "ply", "colmap"]
SequenceFormat = Literal["auto", "tum", "euroc", "kitti"]
SessionState = Literal["open", "closed", "failed"]
OperationState = Literal["pending", "running", "succeeded", "failed", "cancelled"]
OperationStage = Literal["queued", "unpacking", "tracking", "optimizing", "exporting", "finished"]
ResultStage = Literal["online", "final"]
TrackingState = Literal["initializing", "ok", "weak", "lost", "inertial"]
SampleStream = Literal["imu", "odometry", "gps"]

_NUMBER = re.compile(r"^[+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_EPOCH: Final = datetime(1970, 1, 1, tzinfo=UTC)


class SchemaError(ValueError):
    """A value the API does not accept; ``loc`` is where (as in a 422 problem), the message says why."""

    def __init__(self, message: str, loc: tuple[str | int, ...] = ()) -> None:
        super().__init__(message)
        self.loc = loc


# ----------------------------------------------------------------------------------- time helpers
def seconds_to_ns(t: float) -> int:
    """Float seconds -> int ns through the shortest decimal repr of the float (exact for <= 17 digits)."""
    if not math.isfinite(t):
        raise SchemaError(f"timestamp {t!r} is not finite")
    try:
        return decimal_seconds_to_ns(repr(float(t)), "timestamp")
    except TimestampError as e:
        raise SchemaError(str(e)) from None


def ns_to_seconds(t_ns: int) -> float:
    """Int ns -> float seconds: the nearest float to the exact decimal text (the API also returns ``t_ns``
    where exactness matters)."""
    return float(format_seconds(t_ns))


def parse_timestamp(text: str, field: str = "timestamp") -> int:
    """A decimal seconds string (a multipart ``timestamp``) -> int ns exactly, half-even past 9 decimals."""
    token = text.strip()
    if not _NUMBER.match(token):
        raise SchemaError(f"{field} {text!r} is not a non-negative decimal number of seconds", (field,))
    try:
        return decimal_seconds_to_ns(token, field)
    except TimestampError:  # the pattern admits numbers only: what fails is the magnitude
        raise SchemaError(
            f"{field} {text!r} s is past the int64 nanosecond range (9.2e9 s)", (field,)
        ) from None


def utc_from_ns(t_ns: int) -> datetime:
    """Unix time in ns (the store's ``*_ns`` columns) -> an aware UTC datetime (microseconds)."""
    return _EPOCH + timedelta(microseconds=t_ns // 1000)


# ------------------------------------------------------------------------------------ base models
class RequestModel(BaseModel):
    # Strict: "1.5" is not a number, true is not 1; unknown keys are typos; NaN / Infinity are refused.
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class ResponseModel(BaseModel):
    # Not strict, so that clients validate parsed JSON (datetimes arrive as strings).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


Seconds = Annotated[
    float,
    Field(ge=0.0, lt=MAX_TIMESTAMP_S, description="timestamp [s], float seconds (9 decimals are kept)"),
]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Row4 = Annotated[list[float], Field(min_length=4, max_length=4)]
Matrix4 = Annotated[list[Row4], Field(min_length=4, max_length=4)]
Row6 = Annotated[list[float], Field(min_length=6, max_length=6)]
Matrix6 = Annotated[list[Row6], Field(min_length=6, max_length=6)]
Row3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Id = Annotated[str, Field(pattern=ID_PATTERN, description="identifier: 1-64 of [A-Za-z0-9_-]")]


def check_rigid(T: list[list[float]], what: str = "transform") -> list[list[float]]:
    """A 4x4 rigid transform: rotation block orthonormal within RIGID_TOL, det +1, last row 0 0 0 1."""
    M = np.asarray(T, dtype=np.float64)
    if not np.array_equal(M[3], [0.0, 0.0, 0.0, 1.0]):
        raise SchemaError(f"{what}: the last row must be [0, 0, 0, 1], got {M[3].tolist()}")
    R = M[:3, :3]
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > RIGID_TOL:
        raise SchemaError(
            f"{what}: the rotation block is not orthonormal (max |R^T R - I| = {err:.3g} > {RIGID_TOL})"
        )
    if np.linalg.det(R) < 0:
        raise SchemaError(f"{what}: the rotation block is a reflection (det < 0)")
    return T


def check_norm(v: list[float], limit: float, what: str, unit: str) -> list[float]:
    """``v`` when ``|v| < limit``, else :class:`SchemaError` (the message of the CSV reader's check)."""
    why = norm_error(v, limit, what, unit)
    if why is not None:
        raise SchemaError(why)
    return v
