"""Typed messages that flow between layers (DESIGN.md, "Data flow"). Data only, no logic.

Conventions (DESIGN.md, "Conventions"):
- timestamps are ``int`` nanoseconds;
- poses are 4x4 ``float64`` homogeneous matrices named ``T_a_b`` (maps coordinates in b to a);
- quaternions are Hamilton ``(w, x, y, z)``;
- metres, radians, seconds; gravity 9.81 m/s^2 along -z of a gravity-aligned W.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SensorKind = Literal["mono", "stereo", "rgbd", "mono-inertial", "stereo-inertial", "rgbd-inertial"]


@dataclass(frozen=True)
class ImageRef:
    """An image that is read on demand: ``load()`` returns its encoded bytes.

    Readers do not decode images (decoding belongs to the frontend / worker); they only say where
    the bytes are, so an archive member or a file on disk is read when it is needed.
    """

    name: str  # file or archive member name, for error messages
    load: Callable[[], bytes] = field(repr=False, compare=False)


@dataclass(frozen=True)
class Frame:
    """One camera frame: the left (or only) image, plus the right image or the depth image."""

    t_ns: int
    seq: int
    image: ImageRef
    right: ImageRef | None = None
    depth: ImageRef | None = None


@dataclass(frozen=True)
class ImuSample:
    """Gyroscope [rad/s] and accelerometer [m/s^2] in the IMU (= body) frame B."""

    t_ns: int
    gyro: FloatArray  # (3,)
    accel: FloatArray  # (3,)


@dataclass(frozen=True)
class OdometrySample:
    """Wheel odometry: forward speed [m/s] and yaw rate [rad/s] of the body."""

    t_ns: int
    v: float
    omega: float


@dataclass(frozen=True)
class GpsSample:
    """A position fix of the GPS antenna [m] in the fixes' own world frame (a local ENU frame; the
    simulator's world), with its standard deviation [m]. The backend estimates that frame's alignment to
    its map (``backend/factors/gps.py``)."""

    t_ns: int
    p_w: FloatArray  # (3,)
    sigma: float


@dataclass(frozen=True)
class GroundTruthPose:
    """Ground-truth pose ``T_w_x`` of frame x (named by ``frame``: "body" or "cam0") at ``t_ns``."""

    t_ns: int
    T_w_x: FloatArray  # (4, 4)
    frame: str = "body"


TimedSample = ImuSample | OdometrySample | GpsSample
"""A measurement between frames: the pipeline hands each keyframe those of its interval."""
Measurement = Frame | ImuSample | OdometrySample | GpsSample | GroundTruthPose


@dataclass
class Trajectory:
    """A stamped sequence of poses ``T_w_x`` (N, 4, 4) with int64 nanosecond timestamps (N,)."""

    t_ns: IntArray
    poses: FloatArray

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if self.t_ns.shape[0] != self.poses.shape[0]:
            raise ValueError(f"Trajectory: {self.t_ns.shape[0]} timestamps but {self.poses.shape[0]} poses")

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def positions(self) -> FloatArray:
        """(N, 3) translations ``p_w_x``."""
        return self.poses[:, :3, 3]

    @property
    def t_s(self) -> FloatArray:
        """(N,) timestamps in float seconds."""
        return self.t_ns.astype(np.float64) * 1e-9


# --- frontend <-> backend (DESIGN.md, "Data flow") -------------------------------------------------

# inertial: the images placed nothing, the pose is the IMU's prediction (the map goes on)
TrackingState = Literal["ok", "weak", "lost", "inertial"]


@dataclass(frozen=True)
class Rig:
    """What the backend needs to know about the cameras, fixed for a run.

    ``camera`` is the camera of the observations' pixels (the left one of a pair). ``kind`` says which
    factor the observations get: "mono" (a projection factor through ``camera``, distortion included), or
    "stereo" (``camera`` is the rectified, distortion-free left camera of a pair with ``baseline`` [m]: a
    stereo factor on (u_left, u_right, v)). RGB-D runs as "stereo" with a virtual baseline: a depth d
    becomes u_right = u_left - fu * baseline / d, as ORB-SLAM does, so depth is weighed in pixels like
    disparity.
    """

    kind: Literal["mono", "stereo"]
    camera: CameraModel
    baseline: float = 0.0


@dataclass(frozen=True)
class KeyframeMsg:
    """A new keyframe: its pose guess, what it observes, and guesses of landmarks it creates.

    ``uv`` are left-image pixels; ``u_right`` is the right-image column of a stereo / virtual-stereo
    measurement or NaN when the landmark has none (then the observation is monocular).
    """

    kf_id: int
    t_ns: int
    T_w_c: FloatArray  # (4, 4) guess from tracking
    landmark_ids: IntArray  # (N,)
    uv: FloatArray  # (N, 2)
    u_right: FloatArray  # (N,)
    new_landmark_ids: IntArray  # (M,) subset of landmark_ids first seen by this keyframe set
    new_landmark_p_w: FloatArray  # (M, 3) initial guesses
    earlier_observations: tuple[tuple[int, IntArray, FloatArray, FloatArray], ...] = ()
    """(kf_id, ids, uv, u_right) observations of the new landmarks in earlier keyframes (triangulation)."""
    samples: tuple[TimedSample, ...] = ()
    """The timed samples after the previous keyframe, up to and including ``t_ns``, in time order (for
    the inertial, odometry and GPS factors; the visual factors do not read them)."""


@dataclass(frozen=True)
class BackendUpdate:
    """What the backend changed after a keyframe: optimised poses and landmarks, and removed landmarks."""

    kf_ids: IntArray  # (K,)
    T_w_c: FloatArray  # (K, 4, 4)
    landmark_ids: IntArray  # (L,)
    landmark_p_w: FloatArray  # (L, 3)
    removed_landmark_ids: IntArray  # landmarks dropped as outliers (reprojection error over threshold)
    update_ms: float
    status: str = "ok"  # or a short reason when GTSAM raised and the update was recovered
    # mono-inertial: the backend scaled its map by this about W's origin (map units to metres) before
    # this update; the frontend scales what it holds first, then applies the update
    scale: float = 1.0
