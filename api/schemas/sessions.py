"""``/v1/sessions``: the sensor setup of a session (cameras, IMU noise, depth encoding) and the session
resource (DESIGN.md, "Conventions"; notes 2.1 for the camera models)."""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from api.schemas.common import (
    MAX_EXTRINSIC_TRANSLATION_M,
    MAX_IMAGE_SIDE,
    Id,
    Matrix4,
    RequestModel,
    ResponseModel,
    SchemaError,
    SessionState,
    check_rigid,
)
from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.messages import SensorKind
from slam_service.service.session_setup import MapMode, distortion_fault

STORED_SETUP: Final = "stored_setup"
"""Validation context key: ``{STORED_SETUP: True}`` re-reads a setup the store holds (validated when it was
created) without the costlier checks (the distortion's inverse over the image)."""


# ------------------------------------------------------------------------------ session creation
class Intrinsics(RequestModel):
    """Pinhole intrinsics K = [[fu, skew, cu], [0, fv, cv], [0, 0, 1]] in pixels (notes 2.1)."""

    fu: float = Field(gt=0.0, le=1.0e6, description="focal length along x [px]")
    fv: float = Field(gt=0.0, le=1.0e6, description="focal length along y [px]")
    cu: float = Field(description="principal point x [px]; within [-0.5, width - 0.5]")
    cv: float = Field(description="principal point y [px]; within [-0.5, height - 0.5]")
    skew: float = Field(0.0, ge=-1.0e6, le=1.0e6, description="skew [px], usually 0")


class Distortion(RequestModel):
    """Lens distortion: ``radtan`` = OpenCV's (k1, k2, p1, p2[, k3]); ``equidistant`` = fisheye (k1..k4)."""

    model: Literal["none", "radtan", "equidistant"] = Field(
        "none", description="none | radtan (pinhole cameras) | equidistant (fisheye cameras)"
    )
    coefficients: list[float] = Field(
        default_factory=list,
        max_length=5,
        description="none: []; radtan: [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]; equidistant: [k1, k2, k3, k4]. "
        "The distortion must be invertible over the image (radtan) or the image's inscribed circle "
        "(equidistant): a 422 names the coefficient that makes it fold over",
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


class Camera(RequestModel):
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
    def _consistent(self, info: ValidationInfo) -> Camera:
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
        # Coefficients whose distortion cannot be inverted over the image (1e300, a fold-over inside it)
        # leave pixels without a ray: the pipeline would drop their features or fail.
        # A stored setup passed this check when it was created (STORED_SETUP skips it).
        fault = None if (info.context or {}).get(STORED_SETUP) else distortion_fault(self.camera_model())
        if fault is not None:
            sep = "." if fault.coefficient is not None else ": "
            raise SchemaError(f"distortion{sep}{fault.message}")
        return self

    def camera_model(self) -> CameraModel:
        """The geometry of this camera (``geometry.camera``; its extrinsics are ``T_b_c``)."""
        k, d = self.intrinsics, self.distortion
        distortion = (
            RadTan(*d.coefficients)
            if d.model == "radtan"
            else Equidistant(*d.coefficients)
            if d.model == "equidistant"
            else None
        )
        return CameraModel(self.width, self.height, k.fu, k.fv, k.cu, k.cv, k.skew, distortion)


class Imu(RequestModel):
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


class Depth(RequestModel):
    """How an RGB-D depth image (16-bit PNG registered to the colour camera) encodes metres."""

    scale: float = Field(
        gt=0.0, le=1.0e6, description="depth value per metre (TUM RGB-D: 5000; 7-Scenes: 1000)"
    )
    invalid: list[Annotated[int, Field(ge=0, le=65535)]] = Field(
        default_factory=lambda: [0], max_length=16, description="depth values that mean 'no measurement'"
    )


class Aiding(RequestModel):
    """Aiding sensors fused beside the cameras, in any mode (``POST .../odometry``, ``.../gps``): wheel odometry
    between keyframes (it makes mono metric), GPS fixes on keyframe poses (the trajectory is then in the fixes'
    frame once aligned). Off by default: their samples are stored either way."""

    odometry: bool = Field(False, description="fuse the session's wheel odometry (forward speed, yaw rate)")
    gps: bool = Field(False, description="fuse the session's GPS fixes (mono needs odometry too)")


class SessionCreate(RequestModel):
    """Body of ``POST /v1/sessions``: the sensor setup of a live session."""

    sensor: SensorKind = Field(
        description="mono | stereo | rgbd | mono-inertial | stereo-inertial | rgbd-inertial"
    )
    name: str | None = Field(None, min_length=1, max_length=200, description="a label for people; not unique")
    cameras: list[Camera] = Field(
        min_length=1,
        max_length=2,
        description="one camera, or the left and the right camera of a stereo pair",
    )
    imu: Imu | None = Field(None, description="IMU noise: required exactly when the sensor is *-inertial")
    depth: Depth | None = Field(None, description="depth encoding: required exactly when the sensor is rgbd")
    aiding: Aiding = Field(default_factory=Aiding, description="wheel odometry and GPS to fuse (any sensor)")
    config: dict[str, Any] | None = Field(
        None,
        description="pipeline configuration overrides (the slam_service.config tree, as in config.yaml); "
        "validated at creation: a 422 names each invalid field",
    )
    map_id: Id | None = Field(
        None,
        description="start from this map (GET /v1/maps): the session's pipeline takes it before its first "
        "frame and tracks in its frame; its sensor, cameras, depth and features must be the session's "
        "(a 422 names what differs), an unknown map a 404",
    )
    mode: MapMode | None = Field(
        None,
        description="with map_id: localize (track in the map, add nothing to it) or extend (new keyframes "
        "and landmarks join it); default extend",
    )

    @model_validator(mode="after")
    def _map(self) -> SessionCreate:
        if self.mode is not None and self.map_id is None:
            raise SchemaError("'mode' is only for a session that starts from a map: give 'map_id' too")
        if self.map_id is not None and self.mode is None:
            self.mode = "extend"
        return self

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
            raise SchemaError(f"'imu' is only for the *-inertial sensors, not {self.sensor!r}")
        rgbd = self.sensor.startswith("rgbd")
        if rgbd and self.depth is None:
            raise SchemaError(f"sensor {self.sensor!r} needs 'depth' (its scale in depth values per metre)")
        if self.aiding.gps and self.sensor.startswith("mono") and not self.aiding.odometry:
            raise SchemaError(
                f"aiding.gps with sensor {self.sensor!r} needs aiding.odometry too: a mono map must be metric "
                "to be aligned to the fixes"
            )
        if not rgbd and self.depth is not None:
            raise SchemaError(f"'depth' is only for the rgbd sensors, not {self.sensor!r}")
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


#: ``Session.rejected_frames`` lists at most this many (the first in seq order); ``frames_rejected`` counts all.
MAX_LISTED_REJECTED: Final = 100


class RejectedFrame(ResponseModel):
    """An acknowledged frame its worker could not process (also sent as a ``frame_error`` event)."""

    seq: int = Field(ge=0, description="frame sequence number")
    reason: str = Field(description="why the frame could not be processed")


class Session(ResponseModel):
    """A session resource (``GET /v1/sessions/{id}``)."""

    id: Id
    state: SessionState = Field(description="open (accepts data) | closed | failed")
    setup: SessionCreate = Field(description="the sensor setup as created, defaults resolved")
    frames: int = Field(ge=0, description="frames acknowledged so far (rejected ones included)")
    frames_rejected: int = Field(
        0,
        ge=0,
        description="acknowledged frames the worker could not process: left out of the trajectory",
    )
    rejected_frames: list[RejectedFrame] = Field(
        default_factory=list,
        max_length=MAX_LISTED_REJECTED,
        description=f"the first {MAX_LISTED_REJECTED} rejected frames in seq order, with the reason",
    )
    created_at: datetime = Field(description="creation time (UTC)")
    updated_at: datetime = Field(description="last change of the session's state (UTC)")


class SessionList(ResponseModel):
    """``GET /v1/sessions``: the caller's sessions, oldest first."""

    sessions: list[Session] = Field(description="sessions visible to the API key")


class SessionListQuery(BaseModel):
    """Query of ``GET /v1/sessions``."""

    model_config = ConfigDict(extra="forbid")
    state: SessionState | None = Field(None, description="only sessions in this state")
    limit: int = Field(100, ge=1, le=1000, description="at most this many sessions")
