"""Text of the EuRoC/ASL sensor files that only the simulator writes (``io`` reads them): ``sensor.yaml``
of a camera, of the IMU and of the ground truth, ``body.yaml``, and the csv of the IMU, odometry and GPS
samples. Floats are written as the shortest text that reads back to the same double.

Camera distortion in sensor.yaml: ``radial-tangential`` with (k1, k2, p1, p2) (and k3 as a fifth
coefficient when it is not 0; [0, 0, 0, 0] for a camera without distortion), or ``equidistant`` with
(k1, k2, k3, k4).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.sim.settings import ImuSettings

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


def _num(x: float) -> str:
    """Shortest repr of a float that round-trips (exact ground truth in text files)."""
    return repr(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0


def write_csv(path: Path, header: str, t_ns: IntArray, cols: FloatArray) -> None:
    """``header``, then one ``t_ns,col,col,...`` line per sample."""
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
