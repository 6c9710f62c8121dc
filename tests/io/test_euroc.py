"""slam_service.io.euroc: sensor.yaml, data.csv, stereo pairing, IMU and ground truth.

The sequences are written here in the layout of ../shared/tools/render_euroc (same headers); oracles
are the numbers written and scipy's quaternion -> matrix conversion.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import Equidistant
from slam_service.io.euroc import EurocError, parse_camera_sensor, parse_imu_sensor
from slam_service.io.sequence import SequenceError, open_sequence
from slam_service.messages import Frame, GroundTruthPose, ImuSample
from tests.support.cameras import EUROC_CAM0

CAM0_YAML = """# General sensor definitions.
sensor_type: camera
comment: VI-Sensor cam0 (MT9M034)

# Sensor extrinsics wrt. the body-frame.
T_BS:
  cols: 4
  rows: 4
  data: [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975,
         0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768,
        -0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949,
         0.0, 0.0, 0.0, 1.0]

# Camera specific definitions.
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""
CAM1_YAML = CAM0_YAML.replace("-0.0216401454975", "-0.0198435579556").replace(
    "0.00414029679422, -0.0216", "0.00414029679422, -0.0216"
)
IMU_YAML = """#Default imu sensor yaml file
sensor_type: imu
comment: VI-Sensor IMU (ADIS16448)
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0,
         0.0, 1.0, 0.0, 0.0,
         0.0, 0.0, 1.0, 0.0,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 200
gyroscope_noise_density: 1.6968e-04     # [ rad / s / sqrt(Hz) ]
gyroscope_random_walk: 1.9393e-05       # [ rad / s^2 / sqrt(Hz) ]
accelerometer_noise_density: 2.0000e-3  # [ m / s^2 / sqrt(Hz) ]
accelerometer_random_walk: 3.0000e-3    # [ m / s^3 / sqrt(Hz) ]
"""
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GT_HEADER = "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"

T0 = 1403715524907144000
CAM_DT = 50_000_000
IMU_DT = 5_000_000


@dataclass
class Written:
    t_cam: list[int]
    t_imu: list[int]
    gyro: np.ndarray
    accel: np.ndarray
    q_xyzw: np.ndarray
    p: np.ndarray


def _num(v: float) -> str:
    return repr(float(v))


def _euroc(root: Path, n_frames: int = 4, stereo: bool = True, drop_cam1: int | None = None) -> Written:
    """A small sequence: n_frames at 20 Hz, IMU and GT at 200 Hz; returns the numbers written."""
    rng = np.random.default_rng(7)
    cams = ("cam0", "cam1") if stereo else ("cam0",)
    t_cam = [T0 + k * CAM_DT for k in range(n_frames)]
    for cam, text in zip(cams, (CAM0_YAML, CAM1_YAML), strict=False):
        (root / cam / "data").mkdir(parents=True)
        (root / cam / "sensor.yaml").write_text(text)
        rows = ["#timestamp [ns],filename"]
        for k, t in enumerate(t_cam):
            if cam == "cam1" and k == drop_cam1:
                continue
            (root / cam / "data" / f"{t}.png").write_bytes(f"{cam}-{k}".encode())
            rows.append(f"{t},{t}.png")
        (root / cam / "data.csv").write_text("\n".join(rows) + "\n")
    n_imu = (n_frames - 1) * 10 + 1
    t_imu = [T0 + i * IMU_DT for i in range(n_imu)]
    gyro = rng.normal(size=(n_imu, 3))
    accel = rng.normal(size=(n_imu, 3)) + np.array([9.81, 0.0, 0.0])
    (root / "imu0").mkdir()
    (root / "imu0" / "sensor.yaml").write_text(IMU_YAML)
    rows = [IMU_HEADER] + [
        f"{t}," + ",".join(_num(v) for v in (*g, *a)) for t, g, a in zip(t_imu, gyro, accel, strict=True)
    ]
    (root / "imu0" / "data.csv").write_text("\n".join(rows) + "\n")
    q_xyzw = Rotation.random(n_imu, random_state=3).as_quat()
    p = rng.normal(size=(n_imu, 3))
    (root / "state_groundtruth_estimate0").mkdir()
    rows = [GT_HEADER] + [
        f"{t}," + ",".join(_num(v) for v in (*pp, q[3], q[0], q[1], q[2], 0, 0, 0))
        for t, pp, q in zip(t_imu, p, q_xyzw, strict=True)
    ]
    (root / "state_groundtruth_estimate0" / "data.csv").write_text("\n".join(rows) + "\n")
    return Written(t_cam, t_imu, gyro, accel, q_xyzw, p)


@pytest.mark.parametrize("with_mav0", [True, False])
def test_reads_stereo_imu_and_ground_truth(tmp_path: Path, with_mav0: bool) -> None:
    root = tmp_path / "V102"
    truth = _euroc(root / "mav0" if with_mav0 else root)
    seq = open_sequence(root)
    assert seq.format == "euroc" and seq.sensor_kind == "stereo-inertial" and seq.name == "V102"
    assert len(seq) == 4 and seq.warnings == []
    frames = list(seq.frames())
    assert [f.t_ns for f in frames] == truth.t_cam
    assert frames[2].image.load() == b"cam0-2"
    assert frames[2].right is not None and frames[2].right.load() == b"cam1-2"
    assert seq.cameras[0] == EUROC_CAM0  # CAM0_YAML holds EuRoC's cam0 calibration
    assert seq.T_b_c[0][0, 3] == -0.0216401454975 and seq.T_b_c[1][0, 3] == -0.0198435579556
    assert seq.T_b_c[0][2, 2] == 0.999660727178
    assert seq.imu_noise is not None and seq.imu_noise.gyro_noise_density == 1.6968e-04
    assert seq.imu_noise.accel_random_walk == 3.0e-3 and seq.imu_noise.rate_hz == 200.0
    imu = seq.imu()
    assert [s.t_ns for s in imu] == truth.t_imu
    assert np.array_equal(seq.imu_gyro, truth.gyro) and np.array_equal(seq.imu_accel, truth.accel)
    gt = seq.ground_truth
    assert gt is not None and seq.ground_truth_frame == "body"
    assert gt.t_ns.tolist() == truth.t_imu
    R = Rotation.from_quat(truth.q_xyzw).as_matrix()
    assert np.allclose(gt.poses[:, :3, :3], R, atol=1e-12)
    assert np.array_equal(gt.poses[:, :3, 3], truth.p)
    stream = list(seq.measurements())
    assert len(stream) == 4 + 2 * 31
    assert [m.t_ns for m in stream] == sorted(m.t_ns for m in stream)
    # at a camera time: IMU sample, then ground truth, then the frame
    first = [type(m) for m in stream[:4]]
    assert first == [ImuSample, GroundTruthPose, Frame, ImuSample]


def test_stereo_pairs_by_identical_timestamps(tmp_path: Path) -> None:
    truth = _euroc(tmp_path / "s" / "mav0", n_frames=5, drop_cam1=2)
    seq = open_sequence(tmp_path / "s")
    assert [f.t_ns for f in seq.frames()] == [t for k, t in enumerate(truth.t_cam) if k != 2]
    assert [f.seq for f in seq.frames()] == [0, 1, 2, 3]
    assert seq.warnings == ["1 cam0 images have no cam1 image with the same timestamp and were left out"]


def test_mono_sequence_without_cam1(tmp_path: Path) -> None:
    _euroc(tmp_path / "s", stereo=False)
    seq = open_sequence(tmp_path / "s")
    assert seq.sensor_kind == "mono-inertial" and len(seq.cameras) == 1
    assert all(f.right is None for f in seq.frames())


def test_equidistant_camera_sensor() -> None:
    text = CAM0_YAML.replace("radial-tangential", "equidistant").replace(
        "[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]", "[0.01, -0.002, 0.0003, -4e-05]"
    )
    s = parse_camera_sensor(text, "cam0/sensor.yaml")
    assert s.camera.distortion == Equidistant(0.01, -0.002, 0.0003, -4e-05)
    assert s.rate_hz == 20.0


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "distortion_model: radial-tangential",
            "distortion_model: fov",
            r"sensor.yaml:19: field 'distortion_model'",
        ),
        (
            "[458.654, 457.296, 367.215, 248.375]",
            "[458.654, 457.296]",
            r":18: field 'intrinsics': must have 4",
        ),
        ("resolution: [752, 480]", "resolution: [752]", r":16: field 'resolution'"),
        ("camera_model: pinhole", "camera_model: omni", r":17: field 'camera_model': only 'pinhole'"),
        ("sensor_type: camera", "sensor_type: imu", r":2: field 'sensor_type': expected 'camera'"),
        ("intrinsics: [458.654", "focal: [458.654", r"required field 'intrinsics' is missing"),
        ("0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 0.0, 2.0]", r":6: field 'T_BS': last row"),
        ("1.76187114e-05]", "1.76187114e-05, 0, 0]", r"radial-tangential needs 4 or 5, got 6"),
    ],
)
def test_camera_sensor_errors(old: str, new: str, message: str) -> None:
    assert old in CAM0_YAML
    with pytest.raises(EurocError, match=message):
        parse_camera_sensor(CAM0_YAML.replace(old, new), "cam0/sensor.yaml")


def test_imu_sensor_errors() -> None:
    noise = parse_imu_sensor(IMU_YAML, "imu0/sensor.yaml")
    assert (noise.gyro_random_walk, noise.accel_noise_density) == (1.9393e-05, 2.0e-3)
    with pytest.raises(EurocError, match=r"imu0/sensor.yaml:4: field 'T_BS': must be the identity"):
        parse_imu_sensor(
            IMU_YAML.replace("data: [1.0, 0.0, 0.0, 0.0,", "data: [1.0, 0.0, 0.0, 0.5,"), "imu0/sensor.yaml"
        )
    with pytest.raises(
        EurocError, match=r"imu0/sensor.yaml:12: field 'gyroscope_noise_density': must be > 0"
    ):
        parse_imu_sensor(IMU_YAML.replace("1.6968e-04", "-1.0"), "imu0/sensor.yaml")
    with pytest.raises(EurocError, match="required field 'rate_hz' is missing"):
        parse_imu_sensor(IMU_YAML.replace("rate_hz: 200", ""), "imu0/sensor.yaml")


def _edit_line(text: str, index: int, edit: Callable[[str], str]) -> str:
    lines = text.splitlines()
    lines[index] = edit(lines[index])
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(
    ("file", "transform", "message"),
    [
        (
            "cam0/data.csv",
            lambda s: s.replace(f"{T0},{T0}.png", f"{T0}"),
            r"cam0/data.csv:2: expected 'timestamp",
        ),
        ("cam0/data.csv", lambda s: s.replace(f"{T0},", "1.5e18,"), r"cam0/data.csv:2: timestamp '1.5e18'"),
        ("cam0/data.csv", lambda s: s.replace(f"{T0},{T0}.png", f"{T0},nope.png"), r"cam0/data.csv:2: image"),
        ("cam1/data.csv", lambda s: s + f"{T0},{T0}.png\n", r"cam1/data.csv:6: timestamp .* is not after"),
        (
            "imu0/data.csv",
            lambda s: _edit_line(s, 1, lambda ln: ln.replace(",", ",x", 1)),
            r"imu0/data.csv:2: a field is not a number",
        ),
        ("imu0/data.csv", lambda s: s + "1,2,3\n", r"imu0/data.csv:33: expected 7 fields"),
        (
            "state_groundtruth_estimate0/data.csv",
            lambda s: s + "5,1,2\n",
            r"state_groundtruth_estimate0/data.csv:33",
        ),
        (
            "cam0/sensor.yaml",
            lambda s: s.replace("rate_hz: 20", "rate_hz: [20"),
            r"cam0/sensor.yaml:\d+: invalid YAML",
        ),
    ],
)
def test_malformed_files_name_file_and_line(
    tmp_path: Path, file: str, transform: Callable[[str], str], message: str
) -> None:
    root = tmp_path / "s"
    _euroc(root / "mav0")
    p = root / "mav0" / file
    p.write_text(transform(p.read_text()))
    with pytest.raises(SequenceError, match=message):
        open_sequence(root)


def test_missing_pieces(tmp_path: Path) -> None:
    root = tmp_path / "s"
    _euroc(root / "mav0")
    (root / "mav0" / "cam1" / "sensor.yaml").unlink()
    with pytest.raises(
        EurocError, match=r"s/mav0/cam1/data.csv exists but .*/s/mav0/cam1/sensor.yaml does not"
    ):
        open_sequence(root)
    (root / "mav0" / "cam0" / "sensor.yaml").unlink()
    with pytest.raises(EurocError, match=r"mav0/cam0/sensor.yaml is missing"):
        open_sequence(root)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "README.md").write_text("x")
    with pytest.raises(EurocError, match=r"other/cam0/data.csv is missing"):
        open_sequence(tmp_path / "other", format="euroc")
