"""The factors of the backend's graph: one kind per module behind ``kind.FactorKind``.

``observation`` (what the image kinds share), ``projection`` (an image observation through the camera),
``stereo`` (a rectified or virtual-stereo observation), ``priors`` (pose, anchor, mono scale, landmark),
``imu`` (preintegrated IMU between keyframes, velocity and bias priors), ``odometry`` (wheel odometry
between keyframes), ``gps`` (a fix on a keyframe, and the world-to-ENU alignment); ``timed`` cuts the
interval between two keyframes into integration steps. ``builder.FactorBuilder`` holds the kinds of one
rig (IMU and odometry only when it is given the camera's extrinsic ``T_b_c``); a new kind (loop) is its
own module and one attribute there.
"""

from slam_service.backend.factors.builder import FactorBuilder, max_parallax_deg
from slam_service.backend.factors.kind import MAX_ID, FactorError, FactorKind, FactorName, pose_sigmas

__all__ = [
    "MAX_ID",
    "FactorBuilder",
    "FactorError",
    "FactorKind",
    "FactorName",
    "max_parallax_deg",
    "pose_sigmas",
]
