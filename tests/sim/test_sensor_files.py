"""The EuRoC/ASL sensor files the simulator writes, read back by slam_service.io.euroc (an independent
reader of the dataset's format) and by PyYAML: the same camera, extrinsics, rate and IMU noise."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.io.euroc import parse_camera_sensor, parse_imu_sensor
from slam_service.sim.sensor_files import (
    BODY_YAML,
    GT_SENSOR_YAML,
    IMU_HEADER,
    camera_sensor_yaml,
    imu_sensor_yaml,
    write_csv,
)
from slam_service.sim.settings import ImuSettings
from tests.support.cameras import EUROC_CAM0


def _T_b_c(seed: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = [0.1, -0.02, 0.03]
    return T


@pytest.mark.parametrize(
    ("camera", "read_back"),
    [
        (EUROC_CAM0, EUROC_CAM0),
        (
            CameraModel(320, 240, 200.0, 201.0, 160.2, 119.7, 0.0, RadTan(-0.2, 0.05, 1e-3, -2e-3, 0.01)),
            None,
        ),
        (
            CameraModel(
                512, 512, 190.9, 190.8, 254.9, 256.8, 0.0, Equidistant(0.0034, 0.0007, -0.002, 0.0002)
            ),
            None,
        ),
        # no distortion is written as radial-tangential with four zeros
        (
            CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5),
            CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5, 0.0, RadTan()),
        ),
    ],
)
def test_camera_sensor_yaml_reads_back(camera: CameraModel, read_back: CameraModel | None) -> None:
    T = _T_b_c(3)
    text = camera_sensor_yaml(camera, T, 20.0, "a test camera")
    sensor = parse_camera_sensor(text, "cam0/sensor.yaml")
    assert sensor.camera == (read_back or camera)
    np.testing.assert_array_equal(sensor.T_b_c, T)  # shortest repr of each double: exact
    assert sensor.rate_hz == 20.0
    raw = yaml.safe_load(text)
    assert raw["sensor_type"] == "camera" and raw["comment"] == "a test camera" and raw["rate_hz"] == 20


def test_a_radtan_k3_of_zero_is_left_out_and_a_fractional_rate_is_kept() -> None:
    text = camera_sensor_yaml(EUROC_CAM0, np.eye(4), 12.5, "c")
    raw = yaml.safe_load(text)
    assert len(raw["distortion_coefficients"]) == 4 and raw["rate_hz"] == 12.5


def test_negative_zero_is_written_as_zero() -> None:
    T = np.eye(4)
    T[0, 1] = -0.0
    assert "-0.0" not in camera_sensor_yaml(EUROC_CAM0, T, 20.0, "c")


def test_imu_sensor_yaml_reads_back() -> None:
    imu = ImuSettings(gyro_noise_density=1.5e-4, accel_random_walk=2.5e-3, rate_hz=400.0)
    noise = parse_imu_sensor(imu_sensor_yaml(imu), "imu0/sensor.yaml")
    assert (noise.gyro_noise_density, noise.gyro_random_walk) == (1.5e-4, imu.gyro_random_walk)
    assert (noise.accel_noise_density, noise.accel_random_walk) == (imu.accel_noise_density, 2.5e-3)
    assert noise.rate_hz == 400.0


def test_body_and_ground_truth_yaml_are_the_identity() -> None:
    for text in (BODY_YAML, GT_SENSOR_YAML):
        raw = yaml.safe_load(text)
        assert raw["T_BS"]["data"] == np.eye(4).reshape(-1).tolist()


def test_write_csv_rows_read_back_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t = 1_403_715_524_907_143_168 + 5_000_000 * np.arange(7, dtype=np.int64)
    cols = rng.normal(size=(7, 6))
    write_csv(tmp_path / "data.csv", IMU_HEADER, t, cols)
    lines = (tmp_path / "data.csv").read_text().splitlines()
    assert lines[0] == IMU_HEADER and len(lines) == 8
    assert [int(line.split(",")[0]) for line in lines[1:]] == t.tolist()  # integer ns, no float on the way
    back = np.array([[float(v) for v in line.split(",")[1:]] for line in lines[1:]])
    np.testing.assert_array_equal(back, cols)
