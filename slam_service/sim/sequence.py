"""Write a simulated sequence with ground truth in the EuRoC/ASL or TUM RGB-D layout (issue 2, section 5).

:func:`simulate_sequence` flies a vehicle (``vehicle.py``) round a loop fitted to a seeded room
(``world.py``), simulates its IMU, wheel odometry and GPS (``sensors.py``), renders its cameras
(``render.py``) and writes everything with exact ground truth. The files ``slam_service.io`` has a
writer of (camera.yaml, TUM and EuRoC trajectories, seconds in file names) are written by ``io``; the
EuRoC sensor files (``sensor.yaml``, the IMU, odometry and GPS csv) only the simulator writes, so they
are formatted here.

Frames: W gravity-aligned, z up, floor z = 0; B = body = IMU (x forward, z up); camera i at
``T_w_ci = T_w_b T_b_ci`` (x right, y down, z forward). The cameras look along body x, the quadrotor's
pitched down by ``camera_pitch_deg``; cam1 is cam0 shifted by ``stereo_baseline_m`` along cam0's x.

EuRoC layout (as the ASL dataset and ``shared/tools/render_euroc``)::

    mav0/body.yaml
    mav0/cam0/data.csv             #timestamp [ns],filename   (data/<ns>.png, 8-bit grey)
    mav0/cam0/sensor.yaml          T_BS (= T_b_c0), rate_hz, resolution, intrinsics, distortion
    mav0/cam1/...                  stereo only
    mav0/imu0/data.csv             #timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]
    mav0/imu0/sensor.yaml          T_BS = I, noise densities and random walks
    mav0/state_groundtruth_estimate0/data.csv   timestamp, p_WB (3), q_WB (w x y z), v_WB (3),
                                   b_g (3), b_a (3) at every IMU timestamp (the 17 EuRoC columns)
    mav0/odometry0/data.csv        ground robot: #timestamp [ns],v_x [m s^-1],omega_z [rad s^-1]
    mav0/gps0/data.csv             #timestamp [ns],p_x [m],p_y [m],p_z [m],sigma [m]
    simulation.json                the resolved SimulationConfig

TUM RGB-D layout::

    rgb.txt, rgb/<t>.png           "t filename", t in seconds with 9 decimals; 8-bit BGR
    depth.txt, depth/<t>.png       rgbd only: 16-bit z-depth, value = depth_scale per metre, 0 = invalid
    groundtruth.txt                "t tx ty tz qx qy qz qw": T_w_c0 at every IMU timestamp
    camera.yaml                    the format of shared/data/tum_7scenes_a/camera.yaml, with T_b_c
    imu.csv, odometry.csv, gps.csv the columns of the EuRoC files above (body frame B)
    simulation.json

Camera distortion in sensor.yaml: ``radial-tangential`` with (k1, k2, p1, p2) (and k3 as a fifth
coefficient when it is not 0), or ``equidistant`` with (k1, k2, k3, k4).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.io.camera_yaml import CameraConfig, write_camera_yaml
from slam_service.io.timestamps import format_seconds
from slam_service.io.trajectory_io import write_euroc, write_tum
from slam_service.messages import GpsSample, OdometrySample, Trajectory
from slam_service.sim.render import CameraRenderer, PackedWorld, RenderOptions, depth_to_png16
from slam_service.sim.sensors import ImuNoise, simulate_gps, simulate_imu, simulate_odometry
from slam_service.sim.vehicle import VehicleTrajectory, fly_ground_robot, fly_quadrotor
from slam_service.sim.world import World, make_room_world

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GT_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
    "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
    "b_a_RS_S_z [m s^-2]"
)
ODOMETRY_HEADER = "#timestamp [ns],v_x [m s^-1],omega_z [rad s^-1]"
GPS_HEADER = "#timestamp [ns],p_x [m],p_y [m],p_z [m],sigma [m]"
CAMERA_CSV_HEADER = "#timestamp [ns],filename"

# EuRoC cam0 (VI-Sensor MT9M034) calibration: the default camera.
_EUROC_INTRINSICS = (458.654, 457.296, 367.215, 248.375)
_EUROC_RADTAN = [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
_MIN_CLEARANCE = 0.5  # [m] body and camera centres from the room's faces and the boxes


class SimulationError(ValueError):
    """A simulation that cannot be written as configured (output folder, room too small, ...)."""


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


@dataclass
class SimulationSummary:
    """What :func:`simulate_sequence` wrote: counts, timings and the ground truth of the frames."""

    out_dir: Path
    layout: str
    sensor: str
    vehicle: str
    frame_t_ns: IntArray
    T_w_c0: FloatArray  # (N, 4, 4) ground-truth pose of cam0 at each frame
    T_b_c: list[FloatArray]
    cameras: list[CameraModel]
    n_imu: int
    n_odometry: int
    n_gps: int
    n_boxes: int
    render_s: float
    total_s: float
    files: list[str] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return int(self.frame_t_ns.shape[0])


# ------------------------------------------------------------------------------------- geometry


def body_to_camera(vehicle: str, pitch_deg: float) -> FloatArray:
    """T_b_c0: the camera looks along body x, pitched down by ``pitch_deg`` (camera x = -body y),
    mounted 0.1 m ahead of the body origin (quadrotor: 0.03 m below it; ground robot: 0.4 m above)."""
    th = math.radians(pitch_deg)
    z_c = np.array([math.cos(th), 0.0, -math.sin(th)])
    x_c = np.array([0.0, -1.0, 0.0])
    y_c = np.cross(z_c, x_c)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_c, y_c, z_c], axis=1)
    T[:3, 3] = [0.1, 0.0, -0.03] if vehicle == "quadrotor" else [0.1, 0.0, 0.4]
    return T


def _loop_axes(config: SimulationConfig) -> tuple[float, float]:
    """Semi-axes of the elliptic loop: 2 m inside the walls (less in a small room)."""
    Lx, Ly, _ = config.world.room_size
    margin = min(2.0, 0.3 * min(Lx, Ly))
    ax, ay = 0.5 * Lx - margin, 0.5 * Ly - margin
    if min(ax, ay) < 0.5:
        raise SimulationError(
            f"world.room_size {config.world.room_size} is too small for a loop (need >= 2.5 m)"
        )
    return ax, ay


def _loop_waypoints(config: SimulationConfig, laps: int) -> FloatArray:
    """A loop round the room's centre (``_loop_axes``) with seeded radius/height jitter, repeated
    ``laps`` times and closed on the first waypoint (xy for the ground robot, xyz for the quadrotor)."""
    _, _, Lz = config.world.room_size
    ax, ay = _loop_axes(config)
    rng = np.random.default_rng([config.seed, 21])
    n = 12
    ang = np.arange(n) * (2.0 * math.pi / n)
    radial = 1.0 + 0.08 * (rng.random(n) - 0.5)
    xy = np.stack([ax * radial * np.cos(ang), ay * radial * np.sin(ang)], axis=1)
    if config.vehicle == "ground":
        one = xy
    else:
        z_mid = min(1.4, 0.5 * Lz)
        amp = min(0.3, 0.25 * Lz)
        z = z_mid + amp * np.sin(2.0 * ang + 2.0 * math.pi * rng.random())
        one = np.concatenate([xy, z[:, None]], axis=1)
    return np.concatenate([np.tile(one, (laps, 1)), one[:1]], axis=0)


def _fly(config: SimulationConfig) -> VehicleTrajectory:
    """The vehicle's trajectory over [t0, t0 + duration] at the IMU rate: the loop's waypoints up to
    a little past the distance the duration needs (more if the vehicle turned out slower)."""
    speed = (
        config.speed_m_s if config.speed_m_s is not None else (1.0 if config.vehicle == "quadrotor" else 0.6)
    )
    ax, ay = _loop_axes(config)
    segment = math.pi * (ax + ay) / 12.0  # about the distance between waypoints
    n_wp = math.ceil(config.duration_s * speed / segment) + 3
    end_ns = config.t0_ns + round(config.duration_s * 1e9)
    for _ in range(6):
        laps = math.ceil(n_wp / 12) + 1
        wp = _loop_waypoints(config, laps)[:n_wp]
        if config.vehicle == "quadrotor":
            traj = fly_quadrotor(wp, config.imu.rate_hz, seed=config.seed, speed=speed, t0_ns=config.t0_ns)
        else:
            traj = fly_ground_robot(wp, config.imu.rate_hz, speed=speed, seed=config.seed, t0_ns=config.t0_ns)
        if traj.t_ns[-1] >= end_ns:
            n = int(np.searchsorted(traj.t_ns, end_ns, side="right"))
            return VehicleTrajectory(
                traj.t_ns[:n], traj.p_w[:n], traj.v_w[:n], traj.a_w[:n], traj.R_w_b[:n],
                traj.omega_b[:n], traj.alpha_b[:n],
            )  # fmt: skip
        n_wp *= 2
    raise SimulationError(f"the vehicle trajectory is shorter than duration_s = {config.duration_s} s")


def _check_clearance(world: World, points: FloatArray, what: str, floor: bool = True) -> None:
    """Every point at least _MIN_CLEARANCE inside the room (from the floor too, unless ``floor`` is
    False: a ground robot's body) and outside every box."""
    assert world.room_lo is not None and world.room_hi is not None
    gaps = np.minimum(points - world.room_lo, world.room_hi - points)
    if not floor:
        gaps[:, 2] = world.room_hi[2] - points[:, 2]
    inside = gaps.min()
    if inside < _MIN_CLEARANCE:
        raise SimulationError(f"the {what} comes {inside:.2f} m from a room face (< {_MIN_CLEARANCE} m)")
    for b in world.boxes:
        d = b.distance_xy(points[:, :2])
        close = (d < _MIN_CLEARANCE) & (points[:, 2] < b.size[2] + _MIN_CLEARANCE)
        if np.any(close):
            raise SimulationError(f"the {what} comes within {_MIN_CLEARANCE} m of a box at {b.centre_xy}")


# ------------------------------------------------------------------------------------- file formats


def _num(x: float) -> str:
    """Shortest repr of a float that round-trips (exact ground truth in text files)."""
    return repr(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0


def _write_csv(path: Path, header: str, t_ns: IntArray, cols: FloatArray) -> None:
    lines = [header]
    for t, row in zip(t_ns.tolist(), cols.tolist(), strict=True):
        lines.append(f"{t}," + ",".join(repr(v) for v in row))
    path.write_text("\n".join(lines) + "\n")


def _matrix_yaml(T: FloatArray) -> str:
    rows = [", ".join(_num(v) for v in T[i]) for i in range(4)]
    return "  cols: 4\n  rows: 4\n  data: [" + ",\n         ".join(rows) + "]\n"


def _euroc_distortion(cam: CameraModel) -> tuple[str, list[float]]:
    d = cam.distortion
    if isinstance(d, Equidistant):
        return "equidistant", [d.k1, d.k2, d.k3, d.k4]
    if isinstance(d, RadTan):
        coeffs = [d.k1, d.k2, d.p1, d.p2] + ([d.k3] if d.k3 != 0.0 else [])
        return "radial-tangential", coeffs
    return "radial-tangential", [0.0, 0.0, 0.0, 0.0]


def camera_sensor_yaml(cam: CameraModel, T_b_c: FloatArray, rate_hz: float, comment: str) -> str:
    """EuRoC/ASL cam*/sensor.yaml (the layout of the real dataset's files)."""
    model, coeffs = _euroc_distortion(cam)
    rate = int(rate_hz) if float(rate_hz).is_integer() else rate_hz
    return (
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        f"comment: {comment}\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        "T_BS:\n" + _matrix_yaml(T_b_c) + "\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {rate}\n"
        f"resolution: [{cam.width}, {cam.height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: [{_num(cam.fu)}, {_num(cam.fv)}, {_num(cam.cu)}, {_num(cam.cv)}] #fu, fv, cu, cv\n"
        f"distortion_model: {model}\n"
        f"distortion_coefficients: [{', '.join(_num(c) for c in coeffs)}]\n"
    )


def imu_sensor_yaml(imu: ImuSettings) -> str:
    """EuRoC/ASL imu0/sensor.yaml (body = IMU, so T_BS = I)."""
    rate = int(imu.rate_hz) if float(imu.rate_hz).is_integer() else imu.rate_hz
    return (
        "#Default imu sensor yaml file\n"
        "sensor_type: imu\n"
        "comment: slam-service simulated IMU (body frame)\n\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        "T_BS:\n" + _matrix_yaml(np.eye(4)) + f"rate_hz: {rate}\n\n"
        "# inertial sensor noise model parameters (static)\n"
        f"gyroscope_noise_density: {_num(imu.gyro_noise_density)}     # [ rad / s / sqrt(Hz) ]   ( gyro \"white noise\" )\n"
        f"gyroscope_random_walk: {_num(imu.gyro_random_walk)}       # [ rad / s^2 / sqrt(Hz) ] ( gyro bias diffusion )\n"
        f"accelerometer_noise_density: {_num(imu.accel_noise_density)}  # [ m / s^2 / sqrt(Hz) ]   ( accel \"white noise\" )\n"
        f"accelerometer_random_walk: {_num(imu.accel_random_walk)}    # [ m / s^3 / sqrt(Hz) ].  ( accel bias diffusion )\n"
    )  # fmt: skip


BODY_YAML = (
    "# Body frame.  As in EuRoC, the body frame is the IMU frame (imu0).\n"
    "comment: Body frame = IMU frame. Synthetic data made by slam-service simulate.\n"
    "T_BS:\n" + _matrix_yaml(np.eye(4))
)
GT_SENSOR_YAML = (
    "# Sensor extrinsics wrt. the body-frame.\n"
    "sensor_type: visual-inertial\n"
    'comment: "Exact synthetic ground truth: body (IMU) pose, velocity and true IMU biases."\n'
    "T_BS:\n" + _matrix_yaml(np.eye(4))
)


def _camera_config(
    cam: CameraModel, T_b_c: FloatArray, depth_scale: float | None
) -> tuple[CameraConfig, str, dict[str, str]]:
    """camera.yaml of a TUM-layout sequence: the config, its heading comment and field comments."""
    notes = {"T_b_c": "camera -> body (IMU) frame"}
    if depth_scale is not None:
        notes["depth_scale"] = "depth image value per metre"
    config = CameraConfig(
        camera=cam,
        depth_scale=depth_scale,
        depth_invalid=(0,) if depth_scale is not None else (),
        T_b_c=T_b_c + 0.0,  # + 0.0 writes the rotation's -0.0 entries as 0.0
    )
    return (
        config,
        "slam-service simulated camera (the colour and depth images are registered: one camera)",
        notes,
    )


# ------------------------------------------------------------------------------------- the writer


@dataclass
class SimulationPlan:
    """The deterministic ingredients of a sequence: the vehicle trajectory at the IMU rate over the
    sequence, the world fitted round it, the camera extrinsics T_b_c (cam0[, cam1]) and the camera."""

    trajectory: VehicleTrajectory
    world: World
    T_b_c: list[FloatArray]
    camera: CameraModel


def plan_simulation(config: SimulationConfig) -> SimulationPlan:
    """Fly the vehicle, build the world round its path and mount the cameras (what
    :func:`simulate_sequence` renders; exposed so a test can re-render any frame)."""
    traj = _fly(config)
    pitch = config.camera_pitch_deg if config.camera_pitch_deg is not None else (
        15.0 if config.vehicle == "quadrotor" else 0.0
    )  # fmt: skip
    T_b_c0 = body_to_camera(config.vehicle, pitch)
    T_c0_c1 = np.eye(4)
    T_c0_c1[0, 3] = config.stereo_baseline_m
    T_b_c = [T_b_c0] + ([T_b_c0 @ T_c0_c1] if config.sensor == "stereo" else [])
    # The world keeps its boxes off the path actually flown (subsampled to ~5 cm steps).
    step = max(1, int(config.imu.rate_hz * 0.05))
    world = make_room_world(
        seed=config.seed,
        room_size=config.world.room_size,
        n_boxes=config.world.n_boxes,
        texel_size=config.world.texel_size,
        n_landmarks=config.world.n_landmarks,
        keep_out_xy=traj.p_w[::step, :2],
        clearance=config.world.box_clearance,
    )
    T_w_b = traj.T_w_b()
    ground = config.vehicle == "ground"
    _check_clearance(world, traj.p_w, "vehicle path", floor=not ground)
    for i, T in enumerate(T_b_c):
        _check_clearance(world, (T_w_b @ T)[:, :3, 3], f"camera {i} path", floor=not ground)
    return SimulationPlan(traj, world, T_b_c, config.camera.model())


def _prepare_out_dir(out_dir: Path, layout: str) -> None:
    marker = out_dir / ("mav0" if layout == "euroc" else "rgb.txt")
    if marker.exists():
        raise SimulationError(f"{marker} exists: choose an empty output folder")
    if out_dir.exists() and not out_dir.is_dir():
        raise SimulationError(f"{out_dir} exists and is not a folder")


def simulate_sequence(config: SimulationConfig, out_dir: str | Path) -> SimulationSummary:
    """Simulate and write one sequence (module docstring) into ``out_dir`` (created; must not already
    hold a sequence of the same layout)."""
    start = time.perf_counter()
    out = Path(out_dir)
    _prepare_out_dir(out, config.layout)
    files: list[str] = []

    def rel(p: Path) -> str:
        files.append(p.relative_to(out).as_posix())
        return files[-1]

    plan = plan_simulation(config)
    out.mkdir(parents=True, exist_ok=True)
    traj, world, T_b_c, cam = plan.trajectory, plan.world, plan.T_b_c, plan.camera
    T_b_c0 = T_b_c[0]
    cameras = [cam] * len(T_b_c)

    # Sensors (independent seeded streams).
    bias_rng = np.random.default_rng([config.seed, 15])
    bg = bias_rng.normal(0.0, config.imu.gyro_bias_sigma, 3)
    ba = bias_rng.normal(0.0, config.imu.accel_bias_sigma, 3)
    noise = ImuNoise(
        config.imu.gyro_noise_density,
        config.imu.gyro_random_walk,
        config.imu.accel_noise_density,
        config.imu.accel_random_walk,
        config.imu.rate_hz,
        (float(bg[0]), float(bg[1]), float(bg[2])),
        (float(ba[0]), float(ba[1]), float(ba[2])),
    )
    imu, biases = simulate_imu(traj, noise, np.random.default_rng([config.seed, 11]))
    odometry: list[OdometrySample] = []
    if config.vehicle == "ground" and config.odometry.enabled:
        o = config.odometry
        odometry = simulate_odometry(
            traj, o.rate_hz, o.sigma_v, o.sigma_omega, np.random.default_rng([config.seed, 12])
        )
    gps: list[GpsSample] = []
    if config.gps.enabled:
        gps = simulate_gps(
            traj, config.gps.rate_hz, config.gps.sigma, np.random.default_rng([config.seed, 13])
        )
    imu_t = np.array([s.t_ns for s in imu], dtype=np.int64)
    gt = traj.at(imu_t)

    # Camera frames.
    span = int(traj.t_ns[-1] - traj.t_ns[0])
    n_frames = math.floor(span * config.camera.rate_hz * 1e-9 + 1e-9) + 1
    frame_t = traj.t_ns[0] + np.round(np.arange(n_frames) * (1e9 / config.camera.rate_hz)).astype(np.int64)
    frame_t = frame_t[frame_t <= traj.t_ns[-1]]
    T_w_b_frames = traj.at(frame_t).T_w_b()
    T_w_c0 = T_w_b_frames @ T_b_c0

    r = config.render
    renderer = CameraRenderer(
        cam, RenderOptions(supersample=r.supersample, noise_sigma=r.noise_sigma, vignetting=r.vignetting)
    )
    packed = PackedWorld(world)
    png = [cv2.IMWRITE_PNG_COMPRESSION, r.png_compression]
    t_render = 0.0

    def write_png(path: Path, image: NDArray[np.uint8] | NDArray[np.uint16]) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), image, png):
            raise SimulationError(f"could not write {path}")
        rel(path)

    if config.layout == "euroc":
        mav = out / "mav0"
        for ci, T in enumerate(T_b_c):
            cdir = mav / f"cam{ci}"
            (cdir / "data").mkdir(parents=True, exist_ok=True)
            (cdir / "sensor.yaml").write_text(
                camera_sensor_yaml(
                    cam, T, config.camera.rate_hz, f"slam-service simulated cam{ci} (seed {config.seed})"
                )
            )
            rel(cdir / "sensor.yaml")
            (cdir / "data.csv").write_text(
                CAMERA_CSV_HEADER + "\n" + "".join(f"{t},{t}.png\n" for t in frame_t.tolist())
            )
            rel(cdir / "data.csv")
        for k, t in enumerate(frame_t.tolist()):
            for ci, T in enumerate(T_b_c):
                t1 = time.perf_counter()
                view = renderer.render(
                    packed, T_w_b_frames[k] @ T, rng=np.random.default_rng([config.seed, 14, ci, k])
                )
                t_render += time.perf_counter() - t1
                write_png(mav / f"cam{ci}" / "data" / f"{t}.png", view.image)
        (mav / "imu0").mkdir(parents=True, exist_ok=True)
        _write_csv(
            mav / "imu0" / "data.csv", IMU_HEADER, imu_t, np.array([np.r_[s.gyro, s.accel] for s in imu])
        )
        rel(mav / "imu0" / "data.csv")
        (mav / "imu0" / "sensor.yaml").write_text(imu_sensor_yaml(config.imu))
        rel(mav / "imu0" / "sensor.yaml")
        gdir = mav / "state_groundtruth_estimate0"
        gdir.mkdir(parents=True, exist_ok=True)
        write_euroc(
            gdir / "data.csv",
            Trajectory(imu_t, gt.T_w_b()),
            extra=np.concatenate([gt.v_w, biases], axis=1),
            header=GT_HEADER,
            continuous_sign=True,
        )
        rel(gdir / "data.csv")
        (gdir / "sensor.yaml").write_text(GT_SENSOR_YAML)
        rel(gdir / "sensor.yaml")
        (mav / "body.yaml").write_text(BODY_YAML)
        rel(mav / "body.yaml")
        odo_path, gps_path = mav / "odometry0" / "data.csv", mav / "gps0" / "data.csv"
    else:
        depth = config.sensor == "rgbd"
        rgb_lines, depth_lines = (
            ["# color images", "# timestamp filename"],
            ["# depth maps", "# timestamp filename"],
        )
        for k, t in enumerate(frame_t.tolist()):
            t1 = time.perf_counter()
            view = renderer.render(
                packed,
                T_w_c0[k],
                colour=True,
                depth=depth,
                rng=np.random.default_rng([config.seed, 14, 0, k]),
            )
            t_render += time.perf_counter() - t1
            name = format_seconds(t)
            write_png(out / "rgb" / f"{name}.png", view.image)
            rgb_lines.append(f"{name} rgb/{name}.png")
            if depth:
                assert view.depth is not None
                write_png(out / "depth" / f"{name}.png", depth_to_png16(view.depth, config.depth_scale))
                depth_lines.append(f"{name} depth/{name}.png")
        (out / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        rel(out / "rgb.txt")
        if depth:
            (out / "depth.txt").write_text("\n".join(depth_lines) + "\n")
            rel(out / "depth.txt")
        write_tum(
            out / "groundtruth.txt",
            Trajectory(imu_t, gt.T_w_b() @ T_b_c0),
            comment="ground truth trajectory of the camera (T_w_c)",
            decimals=9,
            continuous_sign=True,
        )
        rel(out / "groundtruth.txt")
        cam_config, comment, notes = _camera_config(cam, T_b_c0, config.depth_scale if depth else None)
        write_camera_yaml(out / "camera.yaml", cam_config, comment, notes)
        rel(out / "camera.yaml")
        _write_csv(out / "imu.csv", IMU_HEADER, imu_t, np.array([np.r_[s.gyro, s.accel] for s in imu]))
        rel(out / "imu.csv")
        odo_path, gps_path = out / "odometry.csv", out / "gps.csv"

    if odometry:
        odo_path.parent.mkdir(parents=True, exist_ok=True)
        _write_csv(
            odo_path,
            ODOMETRY_HEADER,
            np.array([s.t_ns for s in odometry], dtype=np.int64),
            np.array([[s.v, s.omega] for s in odometry]),
        )
        rel(odo_path)
    if gps:
        gps_path.parent.mkdir(parents=True, exist_ok=True)
        _write_csv(
            gps_path,
            GPS_HEADER,
            np.array([s.t_ns for s in gps], dtype=np.int64),
            np.array([np.r_[s.p_w, s.sigma] for s in gps]),
        )
        rel(gps_path)
    (out / "simulation.json").write_text(json.dumps(config.model_dump(mode="json"), indent=2) + "\n")
    rel(out / "simulation.json")
    return SimulationSummary(
        out_dir=out,
        layout=config.layout,
        sensor=config.sensor,
        vehicle=config.vehicle,
        frame_t_ns=frame_t,
        T_w_c0=T_w_c0,
        T_b_c=T_b_c,
        cameras=cameras,
        n_imu=len(imu),
        n_odometry=len(odometry),
        n_gps=len(gps),
        n_boxes=len(world.boxes),
        render_s=t_render,
        total_s=time.perf_counter() - start,
        files=files,
    )
