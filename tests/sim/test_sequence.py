"""The sequence writer: files, columns and counts of the EuRoC and TUM layouts, ground truth consistent
with the rendered camera poses (T_w_c = T_w_b T_b_c, quaternions checked with scipy), images that
re-render bit for bit from what the files say, determinism, and a read-back through slam_service.io."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.sim.render import CameraRenderer, RenderOptions, depth_to_png16
from slam_service.sim.sensor_files import GT_HEADER, IMU_HEADER
from slam_service.sim.sequence import SimulationError, plan_simulation, simulate_sequence
from slam_service.sim.settings import SimulationConfig

SMALL: dict[str, object] = {
    "camera": {"width": 160, "height": 120, "rate_hz": 10.0},
    "world": {"texel_size": 0.03, "n_landmarks": 100, "n_boxes": 4},
    "render": {"noise_sigma": 0.0, "png_compression": 1},
}


def config(**kw: object) -> SimulationConfig:
    base: dict[str, object] = {**SMALL, "duration_s": 1.5}
    for key, value in kw.items():
        old = base.get(key)
        base[key] = {**old, **value} if isinstance(value, dict) and isinstance(old, dict) else value
    return SimulationConfig.model_validate(base)


def imread(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    return np.asarray(img)


def read_csv(path: Path) -> tuple[str, np.ndarray]:
    lines = path.read_text().splitlines()
    return lines[0], np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])


def pose_from_row(p, q_wxyz) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]]).as_matrix()
    T[:3, 3] = p
    return T


def euroc_camera(sensor: dict) -> tuple[CameraModel, np.ndarray]:
    fu, fv, cu, cv = sensor["intrinsics"]
    coeffs = [float(c) for c in sensor["distortion_coefficients"]]
    dist = RadTan(*coeffs) if sensor["distortion_model"] == "radial-tangential" else Equidistant(*coeffs)
    w, h = sensor["resolution"]
    return CameraModel(w, h, fu, fv, cu, cv, 0.0, dist), np.array(sensor["T_BS"]["data"], float).reshape(4, 4)


@pytest.fixture(scope="module")
def euroc(tmp_path_factory):
    cfg = config(layout="euroc", sensor="stereo", vehicle="quadrotor")
    out = tmp_path_factory.mktemp("euroc")
    return cfg, out, simulate_sequence(cfg, out)


@pytest.fixture(scope="module")
def tum(tmp_path_factory):
    cfg = config(
        layout="tum",
        sensor="rgbd",
        vehicle="ground",
        duration_s=1.0,
        camera={"distortion_model": "equidistant", "distortion": [0.05, -0.01, 0.002, 0.0]},
    )
    out = tmp_path_factory.mktemp("tum")
    return cfg, out, simulate_sequence(cfg, out)


def test_euroc_files_columns_and_counts(euroc):
    cfg, out, summary = euroc
    mav = out / "mav0"
    assert summary.n_frames == 16  # 0 .. 1.5 s at 10 Hz
    t = summary.frame_t_ns
    assert t[0] == cfg.t0_ns and np.all(np.diff(t) == 100_000_000)
    for cam in ("cam0", "cam1"):
        lines = (mav / cam / "data.csv").read_text().splitlines()
        assert lines[0] == "#timestamp [ns],filename"
        assert lines[1:] == [f"{x},{x}.png" for x in t.tolist()]
        img = imread(mav / cam / "data" / f"{t[5]}.png")
        assert img.shape == (120, 160) and img.dtype == np.uint8
        assert img.std() > 20  # textured walls in view
        assert len(list((mav / cam / "data").iterdir())) == 16
    header, imu = read_csv(mav / "imu0" / "data.csv")
    assert header == IMU_HEADER and imu.shape == (301, 7) == (summary.n_imu, 7)
    assert np.all(np.diff(imu[:, 0]) == 5_000_000)
    assert np.abs(np.linalg.norm(imu[:, 4:], axis=1).mean() - 9.81) < 0.5  # gravity in the accelerometer
    header, gt = read_csv(mav / "state_groundtruth_estimate0" / "data.csv")
    assert header == GT_HEADER and len(header.split(",")) == 17 and gt.shape == (301, 17)
    np.testing.assert_array_equal(gt[:, 0], imu[:, 0])
    np.testing.assert_allclose(np.linalg.norm(gt[:, 4:8], axis=1), 1.0, atol=1e-12)
    assert np.all(np.einsum("ij,ij->i", gt[1:, 4:8], gt[:-1, 4:8]) > 0)  # continuous quaternion sign
    # velocity is the derivative of position (central differences at 200 Hz)
    v_fd = (gt[2:, 1:4] - gt[:-2, 1:4]) / 0.01
    np.testing.assert_allclose(gt[1:-1, 8:11], v_fd, atol=2e-3)
    header, gps = read_csv(mav / "gps0" / "data.csv")
    assert header == "#timestamp [ns],p_x [m],p_y [m],p_z [m],sigma [m]" and gps.shape == (8, 5)
    assert not (mav / "odometry0").exists()  # a quadrotor has no wheels
    for name in ("body.yaml", "imu0/sensor.yaml", "state_groundtruth_estimate0/sensor.yaml"):
        assert yaml.safe_load((mav / name).read_text())["T_BS"]["data"] == np.eye(4).reshape(-1).tolist()
    imu_yaml = yaml.safe_load((mav / "imu0" / "sensor.yaml").read_text())
    assert imu_yaml["rate_hz"] == 200 and imu_yaml["gyroscope_noise_density"] == cfg.imu.gyro_noise_density
    assert SimulationConfig.model_validate(json.loads((out / "simulation.json").read_text())) == cfg
    assert sorted(summary.files) == sorted(
        p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()
    )


def test_euroc_ground_truth_is_the_rendered_camera_pose(euroc):
    """T_w_b (GT csv, scipy quaternion) @ T_BS (sensor.yaml) = the pose each frame was rendered from,
    and re-rendering from the files' calibration and ground truth reproduces the PNGs exactly."""
    cfg, out, summary = euroc
    mav = out / "mav0"
    _, gt = read_csv(mav / "state_groundtruth_estimate0" / "data.csv")
    cams = [euroc_camera(yaml.safe_load((mav / c / "sensor.yaml").read_text())) for c in ("cam0", "cam1")]
    assert cams[0][0] == cfg.camera.model() == summary.cameras[0]
    T_c0_c1 = np.linalg.inv(cams[0][1]) @ cams[1][1]
    expected = np.eye(4)
    expected[0, 3] = 0.11
    np.testing.assert_allclose(T_c0_c1, expected, atol=1e-15)
    # the camera looks forward and down (quadrotor: 15 degrees): body x is its z axis, body -y its x
    R_b_c = cams[0][1][:3, :3]
    assert R_b_c[:, 2] @ [1, 0, 0] == pytest.approx(np.cos(np.radians(15)))
    assert R_b_c[:, 2][2] < 0 and R_b_c[:, 0] @ [0, -1, 0] == pytest.approx(1.0)
    plan = plan_simulation(cfg)
    renderer = CameraRenderer(cams[0][0], RenderOptions(vignetting=cfg.render.vignetting))
    for k in (0, 7, 15):
        t = summary.frame_t_ns[k]
        row = gt[np.flatnonzero(gt[:, 0] == t)[0]]
        T_w_b = pose_from_row(row[1:4], row[4:8])
        np.testing.assert_allclose(T_w_b @ cams[0][1], summary.T_w_c0[k], atol=1e-12)
        for ci, (_cam, T_BS) in enumerate(cams):
            view = renderer.render(plan.world, T_w_b @ T_BS)
            png = imread(mav / f"cam{ci}" / "data" / f"{t}.png")
            assert np.array_equal(view.image, png)


def test_tum_files_columns_and_counts(tum):
    cfg, out, summary = tum
    assert summary.n_frames == 11
    names = [f"{t // 10**9}.{t % 10**9:09d}" for t in summary.frame_t_ns.tolist()]
    rgb = [ln for ln in (out / "rgb.txt").read_text().splitlines() if not ln.startswith("#")]
    depth = [ln for ln in (out / "depth.txt").read_text().splitlines() if not ln.startswith("#")]
    assert rgb == [f"{n} rgb/{n}.png" for n in names]
    assert depth == [f"{n} depth/{n}.png" for n in names]
    img = imread(out / "rgb" / f"{names[3]}.png")
    dep = imread(out / "depth" / f"{names[3]}.png")
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert dep.shape == (120, 160) and dep.dtype == np.uint16 and dep.min() > 0  # the room is closed
    cam = yaml.safe_load((out / "camera.yaml").read_text())
    assert cam["model"] == "fisheye" and cam["distortion"] == {
        "model": "equidistant", "k1": 0.05, "k2": -0.01, "k3": 0.002, "k4": 0.0
    }  # fmt: skip
    assert cam["depth_scale"] == 5000.0 and cam["depth_invalid"] == [0]
    assert (cam["width"], cam["height"]) == (160, 120)
    gt_lines = [
        ln.split() for ln in (out / "groundtruth.txt").read_text().splitlines() if not ln.startswith("#")
    ]
    assert len(gt_lines) == summary.n_imu == 201 and all(len(r) == 8 for r in gt_lines)
    assert all(len(r[0].split(".")[1]) == 9 for r in gt_lines)
    header, odo = read_csv(out / "odometry.csv")
    assert header == "#timestamp [ns],v_x [m s^-1],omega_z [rad s^-1]" and odo.shape == (51, 3)
    assert np.all(np.diff(odo[:, 0]) == 20_000_000)
    _, gps = read_csv(out / "gps.csv")
    assert gps.shape == (6, 5) and np.all(gps[:, 4] == cfg.gps.sigma)
    header, imu = read_csv(out / "imu.csv")
    assert header == IMU_HEADER and imu.shape == (201, 7)


def test_tum_ground_truth_and_depth_match_the_rendering(tum):
    cfg, out, summary = tum
    cam_yaml = yaml.safe_load((out / "camera.yaml").read_text())
    T_b_c = np.array(cam_yaml["T_b_c"], dtype=float)
    plan = plan_simulation(cfg)
    np.testing.assert_array_equal(T_b_c, plan.T_b_c[0])
    assert T_b_c[2, 3] == pytest.approx(0.4) and np.allclose(plan.trajectory.p_w[:, 2], 0.0)  # on the floor
    rows = np.array(
        [
            [float(x) for x in ln.split()]
            for ln in (out / "groundtruth.txt").read_text().splitlines()
            if ln[0] != "#"
        ]
    )
    traj = plan.trajectory
    assert np.array_equal(np.round(rows[:, 0] * 1e9).astype(np.int64), traj.t_ns)
    T_w_c = traj.T_w_b() @ T_b_c
    np.testing.assert_allclose(rows[:, 1:4], T_w_c[:, :3, 3], atol=6e-10)
    R = Rotation.from_quat(rows[:, 4:8]).as_matrix()  # TUM order qx qy qz qw = scipy's
    np.testing.assert_allclose(R, T_w_c[:, :3, :3], atol=3e-9)
    renderer = CameraRenderer(cfg.camera.model(), RenderOptions(vignetting=cfg.render.vignetting))
    for k in (0, 10):
        t = int(summary.frame_t_ns[k])
        np.testing.assert_allclose(summary.T_w_c0[k], T_w_c[np.searchsorted(traj.t_ns, t)], atol=1e-12)
        view = renderer.render(plan.world, summary.T_w_c0[k], colour=True, depth=True)
        name = f"{t // 10**9}.{t % 10**9:09d}.png"
        assert np.array_equal(view.image, imread(out / "rgb" / name))
        assert view.depth is not None
        png = imread(out / "depth" / name)
        assert np.array_equal(depth_to_png16(view.depth, cfg.depth_scale), png)


def test_same_config_same_bytes_and_another_seed_differs(tmp_path):
    cfg = config(layout="euroc", sensor="mono", duration_s=0.3, world={"n_boxes": 1})
    a = simulate_sequence(cfg, tmp_path / "a")
    b = simulate_sequence(cfg, tmp_path / "b")
    simulate_sequence(cfg.model_copy(update={"seed": 1}), tmp_path / "c")
    assert a.files == b.files
    for f in a.files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    img = f"mav0/cam0/data/{a.frame_t_ns[-1]}.png"
    assert (tmp_path / "a" / img).read_bytes() != (tmp_path / "c" / img).read_bytes()
    assert not (tmp_path / "a" / "mav0" / "cam1").exists()


def test_output_folders_and_rooms_that_cannot_hold_a_sequence_are_refused(tmp_path):
    (tmp_path / "mav0").mkdir()
    with pytest.raises(SimulationError, match="mav0"):
        simulate_sequence(config(duration_s=0.2), tmp_path)
    with pytest.raises(SimulationError, match="too small"):
        plan_simulation(config(world={"room_size": (2.0, 2.0, 2.0)}))


def test_sequences_read_back_through_io(euroc, tum):
    """slam_service.io.open_sequence reads both layouts back to the same calibration, frames, IMU and
    ground truth."""
    from slam_service.io.sequence import open_sequence

    cfg, out, summary = euroc
    with open_sequence(out) as seq:
        assert seq.format == "euroc" and seq.sensor_kind == "stereo-inertial"
        assert seq.cameras == summary.cameras
        for T_read, T_ours in zip(seq.T_b_c, summary.T_b_c, strict=True):
            np.testing.assert_array_equal(T_read, T_ours)
        np.testing.assert_array_equal(seq.frame_t_ns, summary.frame_t_ns)
        assert len(seq.imu()) == summary.n_imu
        _, imu = read_csv(out / "mav0" / "imu0" / "data.csv")
        np.testing.assert_array_equal(seq.imu_gyro, imu[:, 1:4])
        assert seq.ground_truth is not None and seq.ground_truth_frame == "body"
        T_w_b = plan_simulation(cfg).trajectory.T_w_b()
        np.testing.assert_allclose(seq.ground_truth.poses, T_w_b, atol=1e-12)
        frame = next(iter(seq.frames()))
        assert frame.right is not None
        img = cv2.imdecode(np.frombuffer(frame.right.load(), np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None and np.array_equal(img, imread(out / "mav0/cam1/data" / f"{frame.t_ns}.png"))
    cfg, out, summary = tum
    with open_sequence(out) as seq:
        assert seq.format == "tum" and seq.sensor_kind == "rgbd"
        assert seq.cameras == summary.cameras and seq.depth_scale == 5000.0
        np.testing.assert_array_equal(seq.T_b_c[0], summary.T_b_c[0])
        np.testing.assert_array_equal(seq.frame_t_ns, summary.frame_t_ns)
        assert seq.ground_truth is not None and seq.ground_truth_frame == "cam0"
        gt_t = seq.ground_truth.t_ns
        i = np.searchsorted(gt_t, summary.frame_t_ns)
        assert np.array_equal(gt_t[i], summary.frame_t_ns)
        np.testing.assert_allclose(seq.ground_truth.poses[i], summary.T_w_c0, atol=1e-8)
