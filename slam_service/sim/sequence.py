"""Write a simulated sequence with ground truth in the EuRoC/ASL or TUM RGB-D layout.

:func:`simulate_sequence` flies a vehicle (``vehicle.py``) round a loop fitted to a seeded room
(``world.py``), simulates its IMU, wheel odometry and GPS (``sensors.py``), renders its cameras
(``render.py``) and writes everything with exact ground truth, as its :class:`SimulationConfig`
(``settings.py``) says. The files ``slam_service.io`` has a writer of (camera.yaml, TUM and EuRoC
trajectories, seconds in file names) are written by ``io``; the sensor files that only the simulator
writes (``sensor.yaml``, the IMU, odometry and GPS csv) by ``sensor_files.py``.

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
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.io.camera_yaml import CameraConfig, write_camera_yaml
from slam_service.io.timestamps import format_seconds
from slam_service.io.trajectory_io import write_euroc, write_tum
from slam_service.messages import GpsSample, OdometrySample, Trajectory
from slam_service.sim.render import CameraRenderer, PackedWorld, RenderOptions, depth_to_png16
from slam_service.sim.sensor_files import (
    BODY_YAML,
    CAMERA_CSV_HEADER,
    GPS_HEADER,
    GT_HEADER,
    GT_SENSOR_YAML,
    IMU_HEADER,
    ODOMETRY_HEADER,
    camera_sensor_yaml,
    imu_sensor_yaml,
    write_csv,
)
from slam_service.sim.sensors import ImuNoise, simulate_gps, simulate_imu, simulate_odometry
from slam_service.sim.settings import SimulationConfig
from slam_service.sim.vehicle import VehicleTrajectory, fly_ground_robot, fly_quadrotor
from slam_service.sim.world import World, make_room_world

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_MIN_CLEARANCE = 0.5  # [m] body and camera centres from the room's faces and the boxes


class SimulationError(ValueError):
    """A simulation that cannot be written as configured (output folder, room too small, ...)."""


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
        write_csv(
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
        write_csv(out / "imu.csv", IMU_HEADER, imu_t, np.array([np.r_[s.gyro, s.accel] for s in imu]))
        rel(out / "imu.csv")
        odo_path, gps_path = out / "odometry.csv", out / "gps.csv"

    if odometry:
        odo_path.parent.mkdir(parents=True, exist_ok=True)
        write_csv(
            odo_path,
            ODOMETRY_HEADER,
            np.array([s.t_ns for s in odometry], dtype=np.int64),
            np.array([[s.v, s.omega] for s in odometry]),
        )
        rel(odo_path)
    if gps:
        gps_path.parent.mkdir(parents=True, exist_ok=True)
        write_csv(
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
