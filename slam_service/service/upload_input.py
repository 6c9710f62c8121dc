"""A sequence read from an upload's archive, as a session: its setup document and each frame's parts.

Imports neither gtsam nor OpenCV (the API process imports it): frames stay encoded.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from slam_service.io.sequence import Sequence
from slam_service.messages import Frame, SensorKind
from slam_service.service.session_setup import camera_to_document
from slam_service.service.upload_errors import INVALID_ARGUMENT, UploadError


def session_setup(
    seq: Sequence, sensor: SensorKind, *, odometry: bool = False, gps: bool = False
) -> dict[str, Any]:
    """The session setup JSON (``POST /v1/sessions``) of a sequence run with ``sensor``.

    Cameras, ``T_b_c`` and the depth encoding are those ``pipeline.run.sensor_setup`` gives the pipeline,
    so an upload tracks exactly as ``slam-service run`` on the same frames; an inertial sensor also needs
    the sequence's IMU noise and samples (EuRoC ``imu0/``, or a TUM layout's ``imu.csv`` with the
    noise in ``simulation.json``). ``odometry`` and ``gps`` ask for the sequence's wheel odometry and GPS
    fixes too (``setup.aiding``), as ``slam-service run --odometry --gps``."""
    stereo = sensor.startswith("stereo")
    n = 2 if stereo else 1
    if len(seq.cameras) < n:
        raise UploadError(
            INVALID_ARGUMENT,
            f"sensor {sensor!r} needs two cameras; the {seq.format} sequence has {len(seq.cameras)}",
        )
    first = seq.frame_list[0] if seq.frame_list else None
    if stereo and first is not None and first.right is None:
        raise UploadError(INVALID_ARGUMENT, f"sensor {sensor!r} needs right images; the sequence has none")
    doc: dict[str, Any] = {
        "sensor": sensor,
        "name": seq.name[:200] or None,
        "cameras": [camera_to_document(seq.cameras[i], np.asarray(seq.T_b_c[i])) for i in range(n)],
    }
    if sensor.startswith("rgbd"):
        if first is not None and first.depth is None:
            raise UploadError(
                INVALID_ARGUMENT, f"sensor {sensor!r} needs depth images; the sequence has none"
            )
        if seq.depth_scale is None:
            raise UploadError(
                INVALID_ARGUMENT,
                f"sensor {sensor!r} needs depth_scale in camera.yaml (depth value per metre)",
            )
        doc["depth"] = {
            "scale": float(seq.depth_scale),
            "invalid": [int(v) for v in seq.depth_invalid] or [0],
        }
    if sensor.endswith("-inertial"):
        if seq.imu_noise is None or len(seq.imu_t_ns) == 0:
            raise UploadError(
                INVALID_ARGUMENT,
                f"sensor {sensor!r} needs IMU samples and noise parameters (EuRoC imu0/, or imu.csv and "
                "simulation.json beside rgb.txt); the sequence has none",
            )
        noise = seq.imu_noise
        doc["imu"] = {
            "gyro_noise_density": noise.gyro_noise_density,
            "gyro_random_walk": noise.gyro_random_walk,
            "accel_noise_density": noise.accel_noise_density,
            "accel_random_walk": noise.accel_random_walk,
            "rate_hz": noise.rate_hz,
        }
    for stream, wanted, have in (("odometry", odometry, seq.odometry), ("gps", gps, seq.gps)):
        if wanted and not have():
            raise UploadError(
                INVALID_ARGUMENT,
                f"{stream}: the {seq.format} sequence has no {stream} samples ({stream}.csv beside rgb.txt, "
                f"or mav0/{stream}0/data.csv)",
            )
    if odometry or gps:
        doc["aiding"] = {"odometry": odometry, "gps": gps}
    return doc


def frame_parts(frame: Frame, sensor: SensorKind) -> dict[str, bytes]:
    """The encoded parts of a frame for ``sensor`` (``image``, plus ``right`` or ``depth``), read from the
    archive without decoding them."""
    parts = {"image": frame.image.load()}
    if sensor.startswith("stereo"):
        if frame.right is None:
            raise UploadError(INVALID_ARGUMENT, f"frame {frame.seq} has no right image")
        parts["right"] = frame.right.load()
    elif sensor.startswith("rgbd"):
        if frame.depth is None:
            raise UploadError(INVALID_ARGUMENT, f"frame {frame.seq} has no depth image")
        parts["depth"] = frame.depth.load()
    return parts
