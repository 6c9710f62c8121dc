"""Request and response models of the HTTP API (issue 3, "API"); every description lands in the OpenAPI docs.

Conventions (DESIGN.md, "Conventions"): metres, radians, seconds; ``T_a_b`` maps coordinates in b to a and
travels as 4 rows of 4 numbers; quaternions are Hamilton ``(w, x, y, z)``; the camera frame is x right,
y down, z forward; pixel (0, 0) is the centre of the top-left pixel. Timestamps are float seconds on the
wire and ``int`` nanoseconds inside: :func:`seconds_to_ns` converts through the float's shortest decimal
form, so a timestamp written with up to 17 significant digits arrives exactly (microseconds at Unix-epoch
magnitudes; send IMU as EuRoC CSV for exact nanoseconds).

Request bodies are strict (no string-to-number coercion, unknown keys are errors, NaN / Infinity are
rejected); validators raise :class:`SchemaError`, which FastAPI reports as a 422 problem naming the field.
"""

from __future__ import annotations

import decimal
import math
import re
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from enum import IntEnum
from typing import Annotated, Any, Final, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, RootModel, field_validator, model_validator

from slam_service.messages import SensorKind

# ------------------------------------------------------------------------------------------ limits
MAX_TIMESTAMP_S: Final = 9.2e9  # int64 nanoseconds end at 9.22e9 s (year 2262)
MAX_GYRO_RAD_S: Final = 35.0  # |gyro| bound: ~2000 deg/s, the largest common MEMS range
MAX_ACCEL_M_S2: Final = 160.0  # |accel| bound: 16 g, the largest common MEMS range
MAX_SPEED_M_S: Final = 100.0  # |v| bound of wheel odometry
MAX_YAW_RATE_RAD_S: Final = MAX_GYRO_RAD_S  # |omega| bound of wheel odometry
MAX_GPS_POSITION_M: Final = 1.0e7  # |p_w| bound (ECEF coordinates are ~6.4e6 m)
MAX_GPS_SIGMA_M: Final = 1.0e4
MAX_BATCH_SAMPLES: Final = 100_000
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
TrackingState = Literal["initializing", "ok", "weak", "lost"]
SampleStream = Literal["imu", "odometry", "gps"]

#: Multipart parts of ``PUT /v1/sessions/{id}/frames/{seq}`` by sensor (``image`` is the left camera).
FRAME_PARTS: Final[dict[str, tuple[str, ...]]] = {
    "mono": ("image",),
    "mono-inertial": ("image",),
    "stereo": ("image", "right"),
    "stereo-inertial": ("image", "right"),
    "rgbd": ("image", "depth"),
}
#: Columns of a stream's values, in the order of :meth:`SampleColumns.values` (and of the store's logs).
SAMPLE_COLUMNS: Final[dict[str, tuple[str, ...]]] = {
    "imu": ("gx", "gy", "gz", "ax", "ay", "az"),
    "odometry": ("v", "omega"),
    "gps": ("x", "y", "z", "sigma"),
}

_NS_PER_S: Final = decimal.Decimal(1_000_000_000)
_DECIMAL: Final = decimal.Context(prec=40)
_NUMBER = re.compile(r"^[+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")
_INT64_MAX: Final = 2**63 - 1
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
    d = _DECIMAL.multiply(decimal.Decimal(repr(float(t))), _NS_PER_S)
    return int(d.to_integral_value(decimal.ROUND_HALF_EVEN))


def ns_to_seconds(t_ns: int) -> float:
    """Int ns -> float seconds (nearest float; the API also returns ``t_ns`` where exactness matters)."""
    return float(decimal.Decimal(t_ns) / _NS_PER_S)


def parse_timestamp(text: str, field: str = "timestamp") -> int:
    """A decimal seconds string (a multipart ``timestamp``) -> int ns exactly, half-even past 9 decimals."""
    token = text.strip()
    if not _NUMBER.match(token):
        raise SchemaError(f"{field} {text!r} is not a non-negative decimal number of seconds", (field,))
    ns = int(_DECIMAL.multiply(decimal.Decimal(token), _NS_PER_S).to_integral_value(decimal.ROUND_HALF_EVEN))
    if ns > _INT64_MAX:
        raise SchemaError(f"{field} {text!r} s is past the int64 nanosecond range (9.2e9 s)", (field,))
    return ns


def utc_from_ns(t_ns: int) -> datetime:
    """Unix time in ns (the store's ``*_ns`` columns) -> an aware UTC datetime (microseconds)."""
    return _EPOCH + timedelta(microseconds=t_ns // 1000)


# ------------------------------------------------------------------------------------ base models
class _Request(BaseModel):
    # Strict: "1.5" is not a number, true is not 1; unknown keys are typos; NaN / Infinity are refused.
    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)


class _Response(BaseModel):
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


def _check_norm(v: list[float], limit: float, what: str, unit: str) -> list[float]:
    n = math.sqrt(sum(x * x for x in v))
    if not n < limit:
        raise SchemaError(f"|{what}| = {n:.6g} {unit} is not below the limit of {limit:g} {unit}")
    return v


# ------------------------------------------------------------------------------ session creation
class Intrinsics(_Request):
    """Pinhole intrinsics K = [[fu, skew, cu], [0, fv, cv], [0, 0, 1]] in pixels (notes 2.1)."""

    fu: float = Field(gt=0.0, le=1.0e6, description="focal length along x [px]")
    fv: float = Field(gt=0.0, le=1.0e6, description="focal length along y [px]")
    cu: float = Field(description="principal point x [px]; within [-0.5, width - 0.5]")
    cv: float = Field(description="principal point y [px]; within [-0.5, height - 0.5]")
    skew: float = Field(0.0, ge=-1.0e6, le=1.0e6, description="skew [px], usually 0")


class Distortion(_Request):
    """Lens distortion: ``radtan`` = OpenCV's (k1, k2, p1, p2[, k3]); ``equidistant`` = fisheye (k1..k4)."""

    model: Literal["none", "radtan", "equidistant"] = Field(
        "none", description="none | radtan (pinhole cameras) | equidistant (fisheye cameras)"
    )
    coefficients: list[float] = Field(
        default_factory=list,
        max_length=5,
        description="none: []; radtan: [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]; equidistant: [k1, k2, k3, k4]",
    )

    @model_validator(mode="after")
    def _count(self) -> Distortion:
        allowed = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}[self.model]
        if len(self.coefficients) not in allowed:
            names = {"none": "none", "radtan": "k1 k2 p1 p2 [k3]", "equidistant": "k1 k2 k3 k4"}[self.model]
            raise SchemaError(
                f"distortion model {self.model!r} takes {' or '.join(map(str, allowed))} coefficients "
                f"({names}; use 0 for terms you do not have), got {len(self.coefficients)}"
            )
        return self


class Camera(_Request):
    """One camera: model, image size, intrinsics, distortion and the camera-to-body transform ``T_b_c``."""

    model: Literal["pinhole", "fisheye"] = Field(
        description="pinhole (distortion none|radtan) | fisheye (equidistant)"
    )
    width: int = Field(ge=1, le=MAX_IMAGE_SIDE, description="image width [px]")
    height: int = Field(ge=1, le=MAX_IMAGE_SIDE, description="image height [px]")
    intrinsics: Intrinsics = Field(description="focal lengths, principal point and skew [px]")
    distortion: Distortion = Field(default_factory=Distortion, description="lens distortion (default none)")
    T_b_c: Matrix4 | None = Field(
        None,
        description=(
            "camera -> body rigid transform (p_b = T_b_c p_c), 4 rows of 4 numbers. B is the IMU frame for "
            "inertial sensors (required then) and otherwise the left camera: omitted on the first camera it "
            "is the identity; required on the right camera of a stereo pair"
        ),
    )

    @field_validator("T_b_c")
    @classmethod
    def _rigid(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is None:
            return v
        check_rigid(v, "T_b_c")
        t = math.sqrt(sum(v[i][3] ** 2 for i in range(3)))
        if not t <= MAX_EXTRINSIC_TRANSLATION_M:
            raise SchemaError(f"T_b_c: |translation| = {t:.6g} m is over {MAX_EXTRINSIC_TRANSLATION_M:g} m")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> Camera:
        wanted = ("equidistant",) if self.model == "fisheye" else ("none", "radtan")
        if self.distortion.model not in wanted:
            raise SchemaError(
                f"a {self.model} camera takes distortion model {' or '.join(wanted)}, got {self.distortion.model!r}"
            )
        k = self.intrinsics
        if not -0.5 <= k.cu <= self.width - 0.5:
            raise SchemaError(
                f"intrinsics.cu = {k.cu:g} px is outside the image [-0.5, {self.width - 0.5:g}]"
            )
        if not -0.5 <= k.cv <= self.height - 0.5:
            raise SchemaError(
                f"intrinsics.cv = {k.cv:g} px is outside the image [-0.5, {self.height - 0.5:g}]"
            )
        return self


class Imu(_Request):
    """Continuous-time IMU noise (EuRoC / Kalibr ``imu0/sensor.yaml``; ``io.sequence.ImuNoise``)."""

    gyro_noise_density: float = Field(gt=0.0, lt=1.0, description="gyroscope white noise [rad/s/sqrt(Hz)]")
    gyro_random_walk: float = Field(
        gt=0.0, lt=1.0, description="gyroscope bias random walk [rad/s^2/sqrt(Hz)]"
    )
    accel_noise_density: float = Field(
        gt=0.0, lt=10.0, description="accelerometer white noise [m/s^2/sqrt(Hz)]"
    )
    accel_random_walk: float = Field(
        gt=0.0, lt=10.0, description="accelerometer bias random walk [m/s^3/sqrt(Hz)]"
    )
    rate_hz: float = Field(gt=0.0, le=10_000.0, description="sample rate [Hz]")
    time_offset_s: float = Field(
        0.0, gt=-1.0, lt=1.0, description="t_imu = t_cam + time_offset_s (Kalibr's timeshift_cam_imu) [s]"
    )


class Depth(_Request):
    """How an RGB-D depth image (16-bit PNG registered to the colour camera) encodes metres."""

    scale: float = Field(
        gt=0.0, le=1.0e6, description="depth value per metre (TUM RGB-D: 5000; 7-Scenes: 1000)"
    )
    invalid: list[Annotated[int, Field(ge=0, le=65535)]] = Field(
        default_factory=lambda: [0], max_length=16, description="depth values that mean 'no measurement'"
    )


class SessionCreate(_Request):
    """Body of ``POST /v1/sessions``: the sensor setup of a live session."""

    sensor: SensorKind = Field(description="mono | stereo | rgbd | mono-inertial | stereo-inertial")
    name: str | None = Field(None, min_length=1, max_length=200, description="a label for people; not unique")
    cameras: list[Camera] = Field(
        min_length=1,
        max_length=2,
        description="one camera, or the left and the right camera of a stereo pair",
    )
    imu: Imu | None = Field(None, description="IMU noise: required exactly when the sensor is *-inertial")
    depth: Depth | None = Field(None, description="depth encoding: required exactly when the sensor is rgbd")
    config: dict[str, Any] | None = Field(
        None,
        description="pipeline configuration overrides (slam_service.config tree), validated when the session opens",
    )

    @model_validator(mode="after")
    def _setup(self) -> SessionCreate:
        stereo = self.sensor.startswith("stereo")
        inertial = self.sensor.endswith("-inertial")
        n = 2 if stereo else 1
        if len(self.cameras) != n:
            raise SchemaError(
                f"sensor {self.sensor!r} takes {n} camera{'s' if n > 1 else ''}, got {len(self.cameras)}"
            )
        if inertial and self.imu is None:
            raise SchemaError(f"sensor {self.sensor!r} needs 'imu' (noise densities and random walks)")
        if not inertial and self.imu is not None:
            raise SchemaError(
                f"'imu' is only for mono-inertial / stereo-inertial sensors, not {self.sensor!r}"
            )
        if self.sensor == "rgbd" and self.depth is None:
            raise SchemaError("sensor 'rgbd' needs 'depth' (its scale in depth values per metre)")
        if self.sensor != "rgbd" and self.depth is not None:
            raise SchemaError(f"'depth' is only for the rgbd sensor, not {self.sensor!r}")
        for i, cam in enumerate(self.cameras):
            if cam.T_b_c is None and (inertial or i > 0):
                why = (
                    "camera-to-IMU extrinsics of an inertial sensor" if inertial else "the stereo extrinsics"
                )
                raise SchemaError(f"cameras[{i}].T_b_c is required ({why})")
        if self.cameras[0].T_b_c is None:
            self.cameras[0] = self.cameras[0].model_copy(update={"T_b_c": np.eye(4).tolist()})
        if stereo:
            left, right = self.cameras
            if (left.width, left.height) != (right.width, right.height):
                raise SchemaError(
                    f"stereo cameras must have the same size, got {left.width}x{left.height} and "
                    f"{right.width}x{right.height}"
                )
            assert left.T_b_c is not None and right.T_b_c is not None
            b = math.dist([r[3] for r in left.T_b_c[:3]], [r[3] for r in right.T_b_c[:3]])
            if b < 1e-3:
                raise SchemaError(f"stereo baseline |t_left - t_right| = {b:.3g} m: the cameras coincide")
        return self


class Session(_Response):
    """A session resource (``GET /v1/sessions/{id}``)."""

    id: Id
    state: SessionState = Field(description="open (accepts data) | closed | failed")
    setup: SessionCreate = Field(description="the sensor setup as created, defaults resolved")
    frames: int = Field(ge=0, description="frames acknowledged so far")
    created_at: datetime = Field(description="creation time (UTC)")
    updated_at: datetime = Field(description="last change of the session's state (UTC)")


class SessionList(_Response):
    """``GET /v1/sessions``: the caller's sessions, oldest first."""

    sessions: list[Session] = Field(description="sessions visible to the API key")


class SessionListQuery(BaseModel):
    """Query of ``GET /v1/sessions``."""

    model_config = ConfigDict(extra="forbid")
    state: SessionState | None = Field(None, description="only sessions in this state")
    limit: int = Field(100, ge=1, le=1000, description="at most this many sessions")


# ------------------------------------------------------------------------------------------ frames
class FrameAck(_Response):
    """202 of ``PUT /v1/sessions/{id}/frames/{seq}``: the frame's bytes are fsynced and its row committed."""

    session_id: Id
    seq: int = Field(ge=0, description="frame sequence number (the path's {seq})")
    t: float = Field(description="timestamp [s]")
    t_ns: int = Field(ge=0, description="timestamp [ns], exact")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$", description="content hash of the frame's parts")
    parts: dict[Literal["image", "right", "depth"], int] = Field(
        description="stored parts and their sizes [bytes]"
    )
    duplicate: bool = Field(
        description="true when this seq was already stored with the same bytes (no effect)"
    )


# ------------------------------------------------------------------------------------ sample batches
@dataclass(frozen=True)
class SampleColumns:
    """One batch as columns: ``t_ns`` (N,) int64 and ``values`` (N, K) float64 in SAMPLE_COLUMNS order."""

    stream: SampleStream
    t_ns: NDArray[np.int64]
    values: NDArray[np.float64]


class ImuSample(_Request):
    """Gyroscope and accelerometer in the IMU (= body) frame B (``messages.ImuSample``)."""

    t: Seconds
    gyro: Vec3 = Field(description=f"angular rate [rad/s]; |gyro| < {MAX_GYRO_RAD_S:g}")
    accel: Vec3 = Field(description=f"specific force [m/s^2]; |accel| < {MAX_ACCEL_M_S2:g}")

    @field_validator("gyro")
    @classmethod
    def _gyro(cls, v: list[float]) -> list[float]:
        return _check_norm(v, MAX_GYRO_RAD_S, "gyro", "rad/s")

    @field_validator("accel")
    @classmethod
    def _accel(cls, v: list[float]) -> list[float]:
        return _check_norm(v, MAX_ACCEL_M_S2, "accel", "m/s^2")


class OdometrySample(_Request):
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


class GpsSample(_Request):
    """A position fix of the body in W with its standard deviation (``messages.GpsSample``)."""

    t: Seconds
    p_w: Vec3 = Field(description=f"position in W [m]; |p_w| < {MAX_GPS_POSITION_M:g}")
    sigma: float = Field(
        gt=0.0, le=MAX_GPS_SIGMA_M, description="standard deviation of each coordinate [m], > 0"
    )

    @field_validator("p_w")
    @classmethod
    def _position(cls, v: list[float]) -> list[float]:
        return _check_norm(v, MAX_GPS_POSITION_M, "p_w", "m")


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


def parse_imu_csv(text: str) -> SampleColumns:
    """An IMU CSV body in EuRoC column order (``timestamp [ns], w_x, w_y, w_z, a_x, a_y, a_z``).

    Lines starting with ``#`` (EuRoC's header) and blank lines are skipped; the same limits as the JSON
    body apply; errors name the 1-based line (``loc`` = ("body", "line N")).
    """
    t_list: list[int] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    for no, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        loc: tuple[str | int, ...] = ("body", f"line {no}")
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != 7:
            raise SchemaError(f"line {no}: expected 7 comma-separated columns, got {len(fields)}", loc)
        if not fields[0].isdigit():
            raise SchemaError(f"line {no}: timestamp {fields[0]!r} is not a non-negative integer of ns", loc)
        t = int(fields[0])
        if t > _INT64_MAX:
            raise SchemaError(f"line {no}: timestamp {t} ns is outside the int64 range", loc)
        try:
            v = [float(f) for f in fields[1:]]
        except ValueError:
            raise SchemaError(f"line {no}: a gyro / accel value is not a number: {fields[1:]}", loc) from None
        if not all(math.isfinite(x) for x in v):
            raise SchemaError(f"line {no}: values must be finite, got {v}", loc)
        try:
            _check_norm(v[:3], MAX_GYRO_RAD_S, "gyro", "rad/s")
            _check_norm(v[3:], MAX_ACCEL_M_S2, "accel", "m/s^2")
        except SchemaError as e:
            raise SchemaError(f"line {no}: {e}", loc) from None
        if t_list and t <= t_list[-1]:
            raise SchemaError(
                f"line {no}: timestamp {t} ns is not after {t_list[-1]} ns (line {lines[-1]}); "
                "timestamps increase strictly within a batch",
                loc,
            )
        t_list.append(t)
        rows.append(v)
        lines.append(no)
    if not rows:
        raise SchemaError("the CSV body has no samples", ("body",))
    if len(rows) > MAX_BATCH_SAMPLES:
        raise SchemaError(f"{len(rows)} samples in one batch; the limit is {MAX_BATCH_SAMPLES}", ("body",))
    return SampleColumns("imu", np.array(t_list, dtype=np.int64), np.array(rows, dtype=np.float64))


class SampleBatchAck(_Response):
    """202 of a sample batch: committed all-or-nothing; samples already stored with equal values are no-ops."""

    session_id: Id
    stream: SampleStream = Field(description="imu | odometry | gps")
    appended: int = Field(ge=0, description="new samples stored")
    duplicates: int = Field(ge=0, description="samples already stored with the same values (a retried batch)")
    t_first: float = Field(description="timestamp of the batch's first sample [s]")
    t_last: float = Field(description="timestamp of the batch's last sample [s]")


# --------------------------------------------------------------------------------- pose, trajectory
def _check_covariance(C: list[list[float]]) -> list[list[float]]:
    M = np.asarray(C, dtype=np.float64)
    scale = float(np.max(np.abs(M))) if M.size else 0.0
    if float(np.max(np.abs(M - M.T))) > 1e-9 * scale + 1e-15:
        raise SchemaError("covariance is not symmetric")
    if float(np.min(np.linalg.eigvalsh(M))) < -1e-9 * scale:
        raise SchemaError("covariance is not positive semi-definite")
    return C


class Pose(_Response):
    """``GET /v1/sessions/{id}/pose``: the latest estimate of the left camera."""

    session_id: Id
    tracking: TrackingState = Field(description="initializing (no pose yet) | ok | weak | lost")
    reason: str | None = Field(None, description="why tracking is weak or lost (e.g. 'few PnP inliers')")
    seq: int | None = Field(None, ge=0, description="frame of the estimate; null while initializing")
    t: float | None = Field(None, description="timestamp of that frame [s]")
    t_ns: int | None = Field(None, ge=0, description="timestamp of that frame [ns]")
    T_w_c: Matrix4 | None = Field(
        None, description="camera -> world pose, 4 rows of 4; null while initializing"
    )
    covariance: Matrix6 | None = Field(
        None,
        description=(
            "6x6 covariance of T_w_c in its tangent space, order (rx, ry, rz, tx, ty, tz) [rad, m], right "
            "perturbation T = T_w_c Exp(xi) (GTSAM's Pose3); null until the backend has a marginal"
        ),
    )

    @field_validator("T_w_c")
    @classmethod
    def _rigid(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else check_rigid(v, "T_w_c")

    @field_validator("covariance")
    @classmethod
    def _cov(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else _check_covariance(v)

    @model_validator(mode="after")
    def _consistent(self) -> Pose:
        have = [x is not None for x in (self.seq, self.t, self.t_ns, self.T_w_c)]
        if any(have) != all(have):
            raise SchemaError("seq, t, t_ns and T_w_c are given together or not at all")
        if all(have) == (self.tracking == "initializing"):
            raise SchemaError("a pose is given exactly when tracking is not 'initializing'")
        return self


class TrajectoryPose(_Response):
    """One pose of a trajectory: ``T_w_c`` of the left camera as position and unit quaternion."""

    t: float = Field(description="timestamp [s]")
    t_ns: int = Field(ge=0, description="timestamp [ns]")
    position: Vec3 = Field(description="p_w_c [m]")
    quaternion: Annotated[list[float], Field(min_length=4, max_length=4)] = Field(
        description="R_w_c as a unit Hamilton quaternion (w, x, y, z)"
    )
    kf_id: int | None = Field(None, ge=0, description="keyframe id when the pose is a keyframe's")

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, q: list[float]) -> list[float]:
        n = math.sqrt(sum(x * x for x in q))
        if abs(n - 1.0) > 1e-6:
            raise SchemaError(f"quaternion norm is {n:.9g}, not 1")
        return q


class TrajectoryResponse(_Response):
    """``GET .../trajectory?format=json``: camera-to-world of the left camera, as `slam-service run` writes."""

    session_id: Id
    keyframes: bool = Field(description="true: keyframe poses only (optimised); false: every tracked frame")
    poses: list[TrajectoryPose] = Field(description="poses in time order")

    @model_validator(mode="after")
    def _ordered(self) -> TrajectoryResponse:
        for i in range(1, len(self.poses)):
            if self.poses[i].t_ns <= self.poses[i - 1].t_ns:
                raise SchemaError(f"poses[{i}] is not after poses[{i - 1}]")
        return self


class TrajectoryQuery(BaseModel):
    """Query of ``GET /v1/sessions/{id}/trajectory``."""

    model_config = ConfigDict(extra="forbid")
    format: TrajectoryFormat = Field(
        "json",
        description="json | tum (text/plain, 't x y z qx qy qz qw') | kitti (12 numbers a line) | euroc (csv)",
    )
    keyframes: bool = Field(False, description="keyframe poses only")


# ---------------------------------------------------------------------------------------------- map
class MapPoint(_Response):
    """A landmark: id, position in W and colour."""

    id: int = Field(ge=0, description="landmark id (stable across updates)")
    xyz: Vec3 = Field(description="position in W [m]")
    rgb: Annotated[list[Annotated[int, Field(ge=0, le=255)]], Field(min_length=3, max_length=3)] | None = (
        Field(None, description="colour sampled from the first observing keyframe, null when unknown")
    )


class MapResponse(_Response):
    """``GET .../map?format=json``: landmarks inside the bounding box, the first ``limit`` by id."""

    session_id: Id
    total: int = Field(ge=0, description="landmarks inside the bounding box")
    truncated: bool = Field(
        description="true when total > limit and only the first `limit` (by id) are listed"
    )
    points: list[MapPoint] = Field(description="landmarks in increasing id")

    @model_validator(mode="after")
    def _counts(self) -> MapResponse:
        if len(self.points) > self.total or self.truncated != (len(self.points) < self.total):
            raise SchemaError(
                f"{len(self.points)} points listed of total {self.total}, truncated={self.truncated}"
            )
        return self


class MapQuery(BaseModel):
    """Query of ``GET /v1/sessions/{id}/map``; ``limit`` and ``bbox`` apply to format=json only."""

    model_config = ConfigDict(extra="forbid")
    format: MapFormat = Field(
        "json", description="json | ply (binary PLY) | colmap (zip of a COLMAP text model)"
    )
    limit: int | None = Field(
        None, ge=1, le=1_000_000, description="at most this many points (json; default 100000)"
    )
    bbox: str | None = Field(
        None,
        description="xmin,ymin,zmin,xmax,ymax,zmax [m] in W (OGC API bbox order); points inside it only (json)",
    )

    @field_validator("bbox")
    @classmethod
    def _bbox(cls, v: str | None) -> str | None:
        if v is not None:
            parse_bbox(v)
        return v

    @model_validator(mode="after")
    def _json_only(self) -> MapQuery:
        if self.format != "json" and (self.limit is not None or self.bbox is not None):
            raise SchemaError("limit and bbox apply to format=json only")
        return self

    @property
    def effective_limit(self) -> int:
        return 100_000 if self.limit is None else self.limit

    @property
    def box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        """((xmin, ymin, zmin), (xmax, ymax, zmax)) or None."""
        return None if self.bbox is None else parse_bbox(self.bbox)


def parse_bbox(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``xmin,ymin,zmin,xmax,ymax,zmax`` -> (lo, hi); every min below its max, all finite."""
    parts = text.split(",")
    if len(parts) != 6:
        raise SchemaError(
            f"bbox takes 6 comma-separated numbers xmin,ymin,zmin,xmax,ymax,zmax, got {len(parts)}"
        )
    try:
        v = [float(p) for p in parts]
    except ValueError:
        raise SchemaError(f"bbox {text!r}: not numbers") from None
    if not all(math.isfinite(x) for x in v):
        raise SchemaError(f"bbox {text!r}: values must be finite")
    for axis, lo, hi in zip("xyz", v[:3], v[3:], strict=True):
        if not lo < hi:
            raise SchemaError(f"bbox: {axis}min = {lo:g} is not below {axis}max = {hi:g}")
    return (v[0], v[1], v[2]), (v[3], v[4], v[5])


# ------------------------------------------------------------------------------------------- events
class _Event(_Response):
    id: int = Field(ge=1, description="event id (also the SSE `id:` line); resume with Last-Event-ID")


class PoseEvent(_Event):
    """A tracked frame's pose."""

    type: Literal["pose"] = Field("pose", description="event type (also the SSE `event:` line)")
    seq: int = Field(ge=0, description="frame sequence number")
    t: float = Field(description="timestamp [s]")
    tracking: Literal["ok", "weak", "lost"] = Field(description="tracking state of this frame")
    T_w_c: Matrix4 = Field(description="camera -> world, 4 rows of 4")


class KeyframeEvent(_Event):
    """A new keyframe, or the optimised pose of an existing one."""

    type: Literal["keyframe"] = Field("keyframe", description="event type (also the SSE `event:` line)")
    kf_id: int = Field(ge=0, description="keyframe id")
    seq: int = Field(ge=0, description="frame the keyframe was made from")
    t: float = Field(description="timestamp [s]")
    T_w_c: Matrix4 = Field(description="camera -> world after the latest optimisation")
    landmarks: int = Field(ge=0, description="landmarks the keyframe observed when it was made")


class TrackingEvent(_Event):
    """A change of tracking state."""

    type: Literal["tracking"] = Field("tracking", description="event type (also the SSE `event:` line)")
    state: TrackingState = Field(description="the new tracking state")
    reason: str | None = Field(None, description="why (for weak / lost)")
    seq: int | None = Field(None, ge=0, description="frame at which the state changed")


class SessionEvent(_Event):
    """A change of the session's state; the stream ends after closed / failed."""

    type: Literal["session"] = Field("session", description="event type (also the SSE `event:` line)")
    state: SessionState = Field(description="the new session state")
    detail: str | None = Field(None, description="why a session failed")


Event = Annotated[PoseEvent | KeyframeEvent | TrackingEvent | SessionEvent, Field(discriminator="type")]


# ------------------------------------------------------------------------------ ground truth, metrics
class GroundTruthAck(_Response):
    """``PUT .../ground-truth``: the TUM file was read and stored."""

    session_id: Id
    poses: int = Field(ge=1, description="poses read")
    t_first: float = Field(description="first timestamp [s]")
    t_last: float = Field(description="last timestamp [s]")


class ErrorStats(_Response):
    """Statistics of an error array (``eval.metrics.Statistic``)."""

    rmse: float = Field(ge=0.0, description="root mean square")
    mean: float = Field(ge=0.0, description="mean")
    median: float = Field(ge=0.0, description="median")
    std: float = Field(ge=0.0, description="population standard deviation")
    min: float = Field(ge=0.0, description="smallest error")
    max: float = Field(ge=0.0, description="largest error")
    sse: float = Field(ge=0.0, description="sum of squares")


class RpeResult(_Response):
    """Relative pose error over pairs ``delta`` apart."""

    delta: float = Field(gt=0.0, description="pair distance, in frames (f) or metres of path (m)")
    unit: Literal["f", "m"] = Field(description="f (frames) | m (metres of path)")
    pairs: int = Field(ge=0, description="pose pairs measured")
    trans: ErrorStats = Field(description="translation error [m]")
    rot_deg: ErrorStats = Field(description="rotation angle error [deg]")


class DriftResult(_Response):
    """KITTI devkit segment drift."""

    lengths_m: list[float] = Field(description="segment lengths [m]")
    trans_pct: list[float] = Field(description="mean translation drift per length [% of the length]")
    rot_deg_per_m: list[float] = Field(description="mean rotation drift per length [deg/m]")
    segments: list[int] = Field(description="segments measured per length")
    mean_trans_pct: float = Field(description="translation drift over all segments [%]")
    mean_rot_deg_per_m: float = Field(description="rotation drift over all segments [deg/m]")
    n_segments: int = Field(ge=0, description="segments measured in all")


class MetricsResponse(_Response):
    """``GET .../metrics``: the estimate against the ground truth (``eval.report.EvaluationReport``)."""

    session_id: Id
    ate: ErrorStats = Field(description="absolute trajectory error of the translation [m], after alignment")
    rpe: RpeResult = Field(description="relative pose error, after alignment")
    drift: DriftResult | None = Field(None, description="null when no KITTI segment fits the path")
    matched: int = Field(ge=0, description="estimate poses associated with a ground-truth pose")
    reference_poses: int = Field(ge=0, description="poses in the ground truth")
    estimate_poses: int = Field(ge=0, description="poses in the estimate")
    association: Literal["time", "index"] = Field(description="how poses were paired: nearest time or index")
    max_dt_s: float = Field(ge=0.0, description="largest timestamp difference accepted in association [s]")
    alignment: Literal["se3", "sim3", "none"] = Field(description="se3, or sim3 for monocular estimates")
    scale: float = Field(gt=0.0, description="scale of the alignment (1 unless sim3)")
    rotation: Annotated[list[Row3], Field(min_length=3, max_length=3)] = Field(
        description="alignment rotation"
    )
    translation: Vec3 = Field(description="alignment translation [m]")


class MetricsQuery(BaseModel):
    """Query of ``GET /v1/sessions/{id}/metrics``."""

    model_config = ConfigDict(extra="forbid")
    align: Literal["auto", "se3", "sim3", "none"] = Field("auto", description="auto: sim3 for mono, else se3")
    rpe_delta: float = Field(1.0, gt=0.0, le=1.0e6, description="RPE pair distance")
    rpe_unit: Literal["f", "m"] = Field("f", description="f (frames) | m (metres of path)")


# --------------------------------------------------------------------------------------- operations
class RpcCode(IntEnum):
    """google.rpc.Code values used in ``Operation.error.code`` (AIP-193)."""

    CANCELLED = 1
    UNKNOWN = 2
    INVALID_ARGUMENT = 3
    DEADLINE_EXCEEDED = 4
    NOT_FOUND = 5
    ALREADY_EXISTS = 6
    PERMISSION_DENIED = 7
    RESOURCE_EXHAUSTED = 8
    FAILED_PRECONDITION = 9
    ABORTED = 10
    OUT_OF_RANGE = 11
    UNIMPLEMENTED = 12
    INTERNAL = 13
    UNAVAILABLE = 14
    DATA_LOSS = 15
    UNAUTHENTICATED = 16


class UploadOptions(_Request):
    """Form fields of ``POST /v1/uploads`` besides the files ``archive`` and optional ``camera`` (camera.yaml)."""

    sensor: SensorKind = Field(description="which streams of the sequence to use")
    format: SequenceFormat = Field(
        "auto", description="auto (detected from the layout) | tum | euroc | kitti"
    )


IdempotencyKey = Annotated[str, Field(pattern=r"^[\x21-\x7e]{1,255}$", description="1-255 printable ASCII")]


class OperationMetadata(_Response):
    """Progress of a long-running operation."""

    kind: Literal["upload"] = Field("upload", description="what the operation does")
    state: OperationState = Field(description="pending | running | succeeded | failed | cancelled")
    stage: OperationStage = Field(
        description="queued | unpacking | tracking | optimizing | exporting | finished"
    )
    frames_total: int | None = Field(None, ge=0, description="frames in the sequence, once known")
    frames_done: int = Field(0, ge=0, description="frames processed")
    fps: float | None = Field(None, ge=0.0, description="recent processing rate [frames/s]")
    session_id: Id | None = Field(
        None, description="the session being built, once created (its events are live)"
    )
    sensor: SensorKind = Field(description="the sensor setup the sequence is run with")
    format: Literal["tum", "euroc", "kitti"] | None = Field(
        None, description="sequence format, once detected"
    )
    cancel_requested: bool = Field(False, description="POST :cancel was received; the operation stops soon")
    create_time: datetime = Field(description="when the operation was created (UTC)")
    update_time: datetime = Field(description="when the metadata last changed (UTC)")

    @model_validator(mode="after")
    def _progress(self) -> OperationMetadata:
        if self.frames_total is not None and self.frames_done > self.frames_total:
            raise SchemaError(f"frames_done {self.frames_done} exceeds frames_total {self.frames_total}")
        return self


class OperationResult(_Response):
    """What a successful upload produced."""

    session_id: Id = Field(description="the session holding the trajectory, map, events and metrics")


class OperationError(_Response):
    """Why an operation failed or was cancelled (google.rpc.Status)."""

    code: int = Field(
        ge=1, le=16, description="google.rpc.Code: 1 cancelled, 3 invalid argument, 13 internal, ..."
    )
    message: str = Field(description="what went wrong, for people")


class Operation(_Response):
    """A long-running operation (AIP-151): poll ``GET /v1/operations/{id}`` until ``done``."""

    name: str = Field(pattern=r"^operations/[A-Za-z0-9_-]{1,64}$", description="operations/{id}")
    done: bool = Field(description="false while running; then exactly one of response and error is set")
    metadata: OperationMetadata = Field(description="progress")
    response: OperationResult | None = Field(None, description="the result, once succeeded")
    error: OperationError | None = Field(
        None, description="why it failed or that it was cancelled, once done"
    )

    @model_validator(mode="after")
    def _outcome(self) -> Operation:
        if self.done != (self.metadata.state in ("succeeded", "failed", "cancelled")):
            raise SchemaError(f"done={self.done} contradicts state {self.metadata.state!r}")
        if (self.response is not None) != (self.metadata.state == "succeeded"):
            raise SchemaError("response is set exactly when the operation succeeded")
        if (self.error is not None) != (self.metadata.state in ("failed", "cancelled")):
            raise SchemaError("error is set exactly when the operation failed or was cancelled")
        return self

    @property
    def id(self) -> str:
        return self.name.removeprefix("operations/")


# ------------------------------------------------------------------------------------- keys, health
class ApiKeyCreate(_Request):
    """Request for a new API key."""

    name: str = Field(min_length=1, max_length=100, description="who or what the key is for")


class ApiKeyCreated(_Response):
    """A new API key: ``key`` is shown this once (only its hash is stored); send it as ``X-API-Key``."""

    id: Id
    name: str = Field(description="who or what the key is for")
    key: str = Field(min_length=16, description="the secret; store it now, it cannot be shown again")
    created_at: datetime = Field(description="creation time (UTC)")


class ApiKey(_Response):
    """An API key without its secret."""

    id: Id
    name: str = Field(description="who or what the key is for")
    created_at: datetime = Field(description="creation time (UTC)")
    revoked_at: datetime | None = Field(None, description="revocation time (UTC); a revoked key is refused")


class Health(_Response):
    """``GET /healthz``: the process answers."""

    status: Literal["ok"] = Field("ok", description="always ok when the process answers")
    version: str = Field(description="slam-service version")


class Check(_Response):
    """One readiness check."""

    name: str = Field(description="what was checked (data_dir, store, workers...)")
    ok: bool = Field(description="true when usable")
    detail: str | None = Field(None, description="why the check failed")


class Readiness(_Response):
    """``GET /readyz`` when every check passes."""

    status: Literal["ready"] = Field("ready", description="always ready with status 200")
    checks: list[Check] = Field(description="every check, all passed")


# ------------------------------------------------------------------------------------------ problems
class ProblemItem(_Response):
    """One invalid field."""

    loc: list[str | int] = Field(
        description="where: 'body' / 'query' / 'path' / 'header', then keys and indices"
    )
    msg: str = Field(description="what is wrong")


class Problem(BaseModel):
    """An RFC 9457 problem body (``application/problem+json``); extension members may follow."""

    model_config = ConfigDict(extra="allow")
    type: str = Field("about:blank", description="URI of the problem type; about:blank = just the status")
    title: str = Field(description="short summary of the problem type")
    status: int = Field(ge=400, le=599, description="HTTP status code")
    detail: str = Field(description="what was wrong with this request")
    instance: str | None = Field(None, description="the request path")
    errors: list[ProblemItem] | None = Field(None, description="the invalid fields, for 422")


class NotReadyProblem(Problem):
    """``GET /readyz`` when a check fails (503)."""

    checks: list[Check] = Field(description="every check; at least one failed")
