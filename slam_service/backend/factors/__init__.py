"""The factors of the backend's graph: one kind per module behind ``kind.FactorKind``.

``observation`` (what the image kinds share), ``projection`` (an image observation through the camera),
``stereo`` (a rectified or virtual-stereo observation), ``priors`` (pose, anchor, mono scale, landmark).
``builder.FactorBuilder`` holds the kinds of one rig; a new kind (IMU, odometry, GPS, loop) is its own
module and one attribute there.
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
