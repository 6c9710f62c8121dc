"""What a simulated sequence depends on: :class:`SimulationConfig` and its sections (the layout and
sensor, the vehicle, the camera, IMU, odometry, GPS, world and rendering settings). The same config
gives the same bytes (``sequence.py``); ``simulation.json`` of every sequence holds it resolved.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan

# EuRoC cam0 (VI-Sensor MT9M034) calibration: the default camera.
_EUROC_INTRINSICS = (458.654, 457.296, 367.215, 248.375)
_EUROC_RADTAN = [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraSettings(_Model):
    """Camera intrinsics (defaults: EuRoC cam0, scaled to the image size when that differs)."""

    width: int = Field(752, ge=16, le=4096, description="image width [px]")
    height: int = Field(480, ge=16, le=4096, description="image height [px]")
    rate_hz: float = Field(20.0, gt=0.0, le=200.0, description="frame rate [Hz]")
    fu: float | None = Field(None, gt=0.0, description="focal length [px]; default EuRoC's, scaled to width")
    fv: float | None = Field(None, gt=0.0, description="focal length [px]; default EuRoC's, scaled to width")
    cu: float | None = Field(None, description="principal point [px]; default EuRoC's, scaled to width")
    cv: float | None = Field(None, description="principal point [px]; default EuRoC's, scaled to height")
    distortion_model: Literal["none", "radtan", "equidistant"] = Field("radtan", description="lens model")
    distortion: list[float] | None = Field(
        None,
        description="radtan: k1 k2 p1 p2 [k3] (default EuRoC cam0's); equidistant: k1 k2 k3 k4 (default 0); "
        "none: []",
    )

    @model_validator(mode="after")
    def _check(self) -> CameraSettings:
        if self.distortion is None:
            return self
        n = len(self.distortion)
        expected = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}[self.distortion_model]
        if n not in expected:
            raise ValueError(
                f"camera.distortion: {self.distortion_model} takes {' or '.join(map(str, expected))} "
                f"coefficients, got {n}"
            )
        if not all(math.isfinite(c) for c in self.distortion):
            raise ValueError("camera.distortion coefficients must be finite")
        return self

    def model(self) -> CameraModel:
        """The CameraModel of these settings. Default intrinsics: EuRoC cam0's, with the focal lengths
        and cu scaled by width / 752 and cv by height / 480 (pixel-centre convention)."""
        su, sv = self.width / 752.0, self.height / 480.0
        fu = self.fu if self.fu is not None else _EUROC_INTRINSICS[0] * su
        fv = self.fv if self.fv is not None else _EUROC_INTRINSICS[1] * su
        cu = self.cu if self.cu is not None else su * (_EUROC_INTRINSICS[2] + 0.5) - 0.5
        cv = self.cv if self.cv is not None else sv * (_EUROC_INTRINSICS[3] + 0.5) - 0.5
        distortion: RadTan | Equidistant | None
        if self.distortion_model == "radtan":
            distortion = RadTan(*(self.distortion if self.distortion is not None else _EUROC_RADTAN))
        elif self.distortion_model == "equidistant":
            distortion = Equidistant(*(self.distortion or []))
        else:
            distortion = None
        return CameraModel(self.width, self.height, fu, fv, cu, cv, 0.0, distortion)


class ImuSettings(_Model):
    """IMU noise (EuRoC sensor.yaml units; defaults: EuRoC's ADIS16448) and initial biases."""

    rate_hz: float = Field(200.0, gt=0.0, le=2000.0, description="IMU (and ground-truth) rate [Hz]")
    gyro_noise_density: float = Field(1.6968e-04, ge=0.0, description="rad / s / sqrt(Hz)")
    gyro_random_walk: float = Field(1.9393e-05, ge=0.0, description="rad / s^2 / sqrt(Hz)")
    accel_noise_density: float = Field(2.0e-3, ge=0.0, description="m / s^2 / sqrt(Hz)")
    accel_random_walk: float = Field(3.0e-3, ge=0.0, description="m / s^3 / sqrt(Hz)")
    gyro_bias_sigma: float = Field(0.005, ge=0.0, description="std of the initial gyro bias per axis [rad/s]")
    accel_bias_sigma: float = Field(
        0.05, ge=0.0, description="std of the initial accel bias per axis [m/s^2]"
    )


class OdometrySettings(_Model):
    """Wheel odometry of the ground robot (forward speed and yaw rate with white noise)."""

    enabled: bool = Field(True, description="write odometry (ground robot only)")
    rate_hz: float = Field(50.0, gt=0.0, le=1000.0, description="[Hz]")
    sigma_v: float = Field(0.02, ge=0.0, description="forward speed noise std [m/s]")
    sigma_omega: float = Field(0.01, ge=0.0, description="yaw rate noise std [rad/s]")


class GpsSettings(_Model):
    """Position fixes of the body origin in W with white noise."""

    enabled: bool = Field(True, description="write GPS fixes")
    rate_hz: float = Field(5.0, gt=0.0, le=100.0, description="[Hz]")
    sigma: float = Field(0.3, ge=0.0, description="position noise std per axis [m]")


class WorldSettings(_Model):
    """The seeded room (floor at z = 0, centred on the origin) and its boxes."""

    room_size: tuple[float, float, float] = Field((10.0, 8.0, 3.5), description="x, y, z extent [m]")
    n_boxes: int = Field(5, ge=0, le=50, description="boxes standing on the floor")
    texel_size: float = Field(0.01, ge=0.001, le=0.2, description="texture resolution [m per texel]")
    n_landmarks: int = Field(2000, ge=0, le=1_000_000, description="points sampled on the surfaces")
    box_clearance: float = Field(0.8, ge=0.0, description="boxes keep this distance from the path [m]")

    @model_validator(mode="after")
    def _check(self) -> WorldSettings:
        if min(self.room_size) <= 0.0 or max(self.room_size) > 100.0:
            raise ValueError(f"world.room_size must be three lengths in (0, 100] m, got {self.room_size}")
        return self


class RenderSettings(_Model):
    """Image formation (render.RenderOptions)."""

    supersample: int = Field(1, ge=1, le=4, description="n x n rays per pixel (antialiasing)")
    noise_sigma: float = Field(1.0, ge=0.0, le=50.0, description="Gaussian image noise [DN]")
    vignetting: float = Field(0.15, ge=0.0, lt=1.0, description="1 - v r^2 brightness falloff")
    png_compression: int = Field(3, ge=0, le=9, description="PNG compression level")


class SimulationConfig(_Model):
    """Everything a simulated sequence depends on; the same config gives the same bytes."""

    layout: Literal["euroc", "tum"] = Field("euroc", description="output layout")
    sensor: Literal["mono", "stereo", "rgbd"] = Field("stereo", description="stereo: euroc; rgbd: tum")
    vehicle: Literal["quadrotor", "ground"] = Field("quadrotor", description="vehicle model")
    duration_s: float = Field(10.0, gt=0.0, le=600.0, description="sequence length [s]")
    seed: int = Field(0, ge=0, description="seed of every random choice (world, vehicle, sensors, noise)")
    t0_ns: int = Field(1_000_000_000, ge=0, description="timestamp of the first sample [ns]")
    speed_m_s: float | None = Field(
        None, gt=0.0, le=5.0, description="cruise speed; quadrotor 1.0, ground 0.6"
    )
    camera_pitch_deg: float | None = Field(
        None, ge=-60.0, le=60.0, description="downward camera tilt; quadrotor 15, ground 0"
    )
    stereo_baseline_m: float = Field(0.11, gt=0.0, le=2.0, description="cam0 -> cam1 along cam0's x [m]")
    depth_scale: float = Field(5000.0, gt=0.0, description="depth PNG value per metre (TUM: 5000)")
    camera: CameraSettings = Field(default_factory=CameraSettings)
    imu: ImuSettings = Field(default_factory=ImuSettings)
    odometry: OdometrySettings = Field(default_factory=OdometrySettings)
    gps: GpsSettings = Field(default_factory=GpsSettings)
    world: WorldSettings = Field(default_factory=WorldSettings)
    render: RenderSettings = Field(default_factory=RenderSettings)

    @model_validator(mode="after")
    def _check(self) -> SimulationConfig:
        if self.layout == "euroc" and self.sensor == "rgbd":
            raise ValueError("sensor 'rgbd' needs layout 'tum' (EuRoC has no depth images)")
        if self.layout == "tum" and self.sensor == "stereo":
            raise ValueError("sensor 'stereo' needs layout 'euroc' (TUM RGB-D has one colour camera)")
        if self.camera.rate_hz > self.imu.rate_hz:
            raise ValueError(f"camera.rate_hz {self.camera.rate_hz} exceeds imu.rate_hz {self.imu.rate_hz}")
        return self
