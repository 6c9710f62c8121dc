"""``POST /v1/sessions/{id}/imu``, ``/odometry``, ``/gps``: sample batches (JSON, or EuRoC CSV for IMU through
:mod:`slam_service.io.imu_csv`) as columns, and their acknowledgement."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Final

import numpy as np
from numpy.typing import NDArray
from pydantic import Field, RootModel, field_validator, model_validator

from api.schemas.common import (
    MAX_ACCEL_M_S2,
    MAX_BATCH_SAMPLES,
    MAX_GPS_POSITION_M,
    MAX_GPS_SIGMA_M,
    MAX_GYRO_RAD_S,
    MAX_SPEED_M_S,
    MAX_YAW_RATE_RAD_S,
    Id,
    RequestModel,
    ResponseModel,
    SampleStream,
    SchemaError,
    Seconds,
    Vec3,
    check_norm,
    seconds_to_ns,
)
from slam_service.io.imu_csv import ImuCsvBounds, ImuCsvError, parse_imu_csv

#: Columns of a stream's values, in the order of :meth:`SampleColumns.values` (and of the store's logs).
SAMPLE_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "imu": ("gx", "gy", "gz", "ax", "ay", "az"),
    "odometry": ("v", "omega"),
    "gps": ("x", "y", "z", "sigma"),
}


# ------------------------------------------------------------------------------------ sample batches
@dataclass(frozen=True)
class SampleColumns:
    """One batch as columns: ``t_ns`` (N,) int64 and ``values`` (N, K) float64 in SAMPLE_COLUMNS order."""

    stream: SampleStream
    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]


class ImuSample(RequestModel):
    """Gyroscope and accelerometer in the IMU (= body) frame B (``messages.ImuSample``)."""

    t: Seconds
    gyro: Vec3 = Field(description=f"angular rate [rad/s]; |gyro| < {MAX_GYRO_RAD_S:g}")
    accel: Vec3 = Field(description=f"specific force [m/s^2]; |accel| < {MAX_ACCEL_M_S2:g}")

    @field_validator("gyro")
    @classmethod
    def _gyro(cls, v: list[float]) -> list[float]:
        return check_norm(v, MAX_GYRO_RAD_S, "gyro", "rad/s")

    @field_validator("accel")
    @classmethod
    def _accel(cls, v: list[float]) -> list[float]:
        return check_norm(v, MAX_ACCEL_M_S2, "accel", "m/s^2")


class OdometrySample(RequestModel):
    """Wheel odometry of the body: forward speed and yaw rate (``messages.OdometrySample``)."""

    t: Seconds
    v: float = Field(
        gt=-MAX_SPEED_M_S, lt=MAX_SPEED_M_S, description=f"forward speed [m/s]; |v| < {MAX_SPEED_M_S:g}"
    )
    omega: float = Field(
        gt=-MAX_YAW_RATE_RAD_S,
        lt=MAX_YAW_RATE_RAD_S,
        description=f"yaw rate [rad/s]; |omega| < {MAX_YAW_RATE_RAD_S:g}",
    )


class GpsSample(RequestModel):
    """A position fix of the body in W with its standard deviation (``messages.GpsSample``)."""

    t: Seconds
    p_w: Vec3 = Field(description=f"position in W [m]; |p_w| < {MAX_GPS_POSITION_M:g}")
    sigma: float = Field(
        gt=0.0, le=MAX_GPS_SIGMA_M, description="standard deviation of each coordinate [m], > 0"
    )

    @field_validator("p_w")
    @classmethod
    def _position(cls, v: list[float]) -> list[float]:
        return check_norm(v, MAX_GPS_POSITION_M, "p_w", "m")


def _check_increasing(t_ns: list[int], t: list[float]) -> None:
    for i in range(1, len(t_ns)):
        if t_ns[i] <= t_ns[i - 1]:
            raise SchemaError(
                f"samples[{i}].t = {t[i]!r} s is not after samples[{i - 1}].t = {t[i - 1]!r} s "
                "(timestamps increase strictly within a batch)"
            )


_BATCH = Field(min_length=1, max_length=MAX_BATCH_SAMPLES)


class ImuBatch(RootModel[Annotated[list[ImuSample], _BATCH]]):
    """Body of ``POST .../imu`` (JSON): samples with strictly increasing timestamps."""

    @model_validator(mode="after")
    def _monotonic(self) -> ImuBatch:
        _check_increasing([seconds_to_ns(s.t) for s in self.root], [s.t for s in self.root])
        return self

    def columns(self) -> SampleColumns:
        """The batch as (t_ns, [gx gy gz ax ay az]) columns."""
        t = np.array([seconds_to_ns(s.t) for s in self.root], dtype=np.int64)
        return SampleColumns("imu", t, np.array([[*s.gyro, *s.accel] for s in self.root], dtype=np.float64))


class OdometryBatch(RootModel[Annotated[list[OdometrySample], _BATCH]]):
    """Body of ``POST .../odometry``: samples with strictly increasing timestamps."""

    @model_validator(mode="after")
    def _monotonic(self) -> OdometryBatch:
        _check_increasing([seconds_to_ns(s.t) for s in self.root], [s.t for s in self.root])
        return self

    def columns(self) -> SampleColumns:
        """The batch as (t_ns, [v omega]) columns."""
        t = np.array([seconds_to_ns(s.t) for s in self.root], dtype=np.int64)
        return SampleColumns("odometry", t, np.array([[s.v, s.omega] for s in self.root], dtype=np.float64))


class GpsBatch(RootModel[Annotated[list[GpsSample], _BATCH]]):
    """Body of ``POST .../gps``: fixes with strictly increasing timestamps."""

    @model_validator(mode="after")
    def _monotonic(self) -> GpsBatch:
        _check_increasing([seconds_to_ns(s.t) for s in self.root], [s.t for s in self.root])
        return self

    def columns(self) -> SampleColumns:
        """The batch as (t_ns, [x y z sigma]) columns."""
        t = np.array([seconds_to_ns(s.t) for s in self.root], dtype=np.int64)
        return SampleColumns("gps", t, np.array([[*s.p_w, s.sigma] for s in self.root], dtype=np.float64))


IMU_CSV_BOUNDS: Final = ImuCsvBounds(MAX_GYRO_RAD_S, MAX_ACCEL_M_S2, MAX_BATCH_SAMPLES)
"""The limits of a JSON IMU batch, for its CSV form."""


def imu_csv_columns(text: str) -> SampleColumns:
    """An IMU CSV body (``io.imu_csv``, EuRoC column order) as columns, within the JSON body's limits;
    :class:`SchemaError` at ``("body", "line N")``, or ``("body",)`` for the whole body."""
    try:
        csv = parse_imu_csv(text, IMU_CSV_BOUNDS)
    except ImuCsvError as e:
        loc: tuple[str | int, ...] = ("body",) if e.line is None else ("body", f"line {e.line}")
        raise SchemaError(str(e), loc) from None
    return SampleColumns("imu", csv.t_ns, csv.values)


class SampleBatchAck(ResponseModel):
    """202 of a sample batch: committed all-or-nothing; samples already stored with equal values are no-ops.
    ``used`` / ``note`` say whether the session's pipeline reads the stream."""

    session_id: Id
    stream: SampleStream = Field(description="imu | odometry | gps")
    appended: int = Field(ge=0, description="new samples stored")
    duplicates: int = Field(ge=0, description="samples already stored with the same values (a retried batch)")
    t_first: float = Field(description="timestamp of the batch's first sample [s]")
    t_last: float = Field(description="timestamp of the batch's last sample [s]")
    used: bool = Field(
        description="true when the session's pipeline uses this stream; false: the samples are stored "
        "but do not change the trajectory"
    )
    note: str | None = Field(
        None, description="why the stream is not used, when `used` is false (e.g. a mono session's IMU)"
    )
    warnings: list[str] = Field(
        default_factory=list,
        description="what the batch leaves uncovered but does not make invalid: an IMU gap longer than the "
        "server's imu_wait_s (the frames in it are tracked without IMU: their pose events say imu_covered "
        "false)",
    )
