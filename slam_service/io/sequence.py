"""A dataset sequence as one typed, time-ordered stream of measurements.

:func:`open_sequence` opens a folder or an archive (:mod:`slam_service.io.archive`), recognises its
layout and hands it to the reader of that format (:mod:`.tum_rgbd`, :mod:`.euroc`, :mod:`.kitti`),
which returns a :class:`Sequence`. Images are never decoded here: frames carry lazy
:class:`~slam_service.messages.ImageRef` s that read the encoded bytes when asked.

Errors: content problems (unknown layout, a missing file, a malformed line) raise
:class:`SequenceError` or the reader's subclass of it, naming the file (archive member) and 1-based
line; an unsafe or corrupt archive raises :class:`~slam_service.io.sequence_source.ArchiveError`, also
from ``ImageRef.load()``.
"""

from __future__ import annotations

import decimal
import heapq
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.io.archive import open_source
from slam_service.io.sequence_source import ArchiveLimits, SequenceSource
from slam_service.io.timestamps import TimestampError
from slam_service.io.timestamps import integer_ns as _integer_ns
from slam_service.io.timestamps import seconds_to_ns as _seconds_to_ns
from slam_service.messages import (
    Frame,
    GpsSample,
    GroundTruthPose,
    ImuSample,
    Measurement,
    OdometrySample,
    SensorKind,
    Trajectory,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
SequenceFormat = Literal["tum", "euroc", "kitti"]
GroundTruthFrame = Literal["body", "cam0"]

_NS_PER_S = 1_000_000_000
_INT64_MAX = int(np.iinfo(np.int64).max)
_DECIMAL = decimal.Context(prec=60, traps=[decimal.InvalidOperation, decimal.Overflow])
_ARCHIVE_SUFFIXES = (".tar.gz", ".tgz", ".tar", ".zip")
DEFAULT_GAP_FACTOR = 3.0
"""In a sample file (IMU, odometry, GPS) a step longer than this many median periods is a warning: two or
more samples missing in a row (one missing sample, a gap of 2 periods, is within a jittery clock's reach)."""


class SequenceError(ValueError):
    """A sequence whose layout is unknown, or with a missing or malformed file (``file:line: ...``)."""


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities and random walks (EuRoC / Kalibr ``imu0/sensor.yaml``)."""

    gyro_noise_density: float  # rad / s / sqrt(Hz)
    gyro_random_walk: float  # rad / s^2 / sqrt(Hz)
    accel_noise_density: float  # m / s^2 / sqrt(Hz)
    accel_random_walk: float  # m / s^3 / sqrt(Hz)
    rate_hz: float


@dataclass(frozen=True)
class OdometryNoise:
    """White-noise standard deviations of wheel odometry (``simulation.json``'s ``odometry``)."""

    sigma_v: float  # m / s
    sigma_omega: float  # rad / s
    rate_hz: float


@dataclass(eq=False)
class Sequence:
    """A read sequence: calibration, ground truth and the frames / IMU, odometry and GPS samples in time
    order.

    ``T_b_c[i]`` maps camera i to the body frame B (EuRoC: B = IMU; TUM and KITTI: B = cam0, or the body
    of camera.yaml's T_b_c).
    ``ground_truth`` holds ``T_w_x`` of frame ``ground_truth_frame`` ('body' for EuRoC, 'cam0' for
    TUM and KITTI). ``warnings`` says what the reader left out (e.g. frames without a partner).
    """

    name: str
    format: SequenceFormat
    cameras: list[CameraModel]
    T_b_c: list[FloatArray] = field(repr=False)
    frame_list: list[Frame] = field(repr=False)
    depth_scale: float | None = None
    depth_invalid: tuple[int, ...] = ()
    imu_noise: ImuNoise | None = None
    ground_truth: Trajectory | None = field(default=None, repr=False)
    ground_truth_frame: GroundTruthFrame = "cam0"
    imu_t_ns: IntArray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    imu_gyro: FloatArray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    imu_accel: FloatArray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    odometry_noise: OdometryNoise | None = None
    odometry_t_ns: IntArray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    odometry_v: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)  # m / s
    odometry_omega: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)  # rad / s
    gps_t_ns: IntArray = field(default_factory=lambda: np.zeros(0, np.int64), repr=False)
    gps_p_w: FloatArray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)  # m, the fixes' frame
    gps_sigma: FloatArray = field(default_factory=lambda: np.zeros(0), repr=False)  # m
    warnings: list[str] = field(default_factory=list)
    source: SequenceSource | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if len(self.cameras) != len(self.T_b_c):
            raise SequenceError(f"{self.name}: {len(self.cameras)} cameras but {len(self.T_b_c)} T_b_c")
        self.imu_t_ns = np.asarray(self.imu_t_ns, dtype=np.int64).reshape(-1)
        self.imu_gyro = np.asarray(self.imu_gyro, dtype=np.float64).reshape(-1, 3)
        self.imu_accel = np.asarray(self.imu_accel, dtype=np.float64).reshape(-1, 3)
        n = self.imu_t_ns.shape[0]
        if self.imu_gyro.shape[0] != n or self.imu_accel.shape[0] != n:
            raise SequenceError(f"{self.name}: IMU arrays have different lengths")
        self.odometry_t_ns = np.asarray(self.odometry_t_ns, dtype=np.int64).reshape(-1)
        self.odometry_v = np.asarray(self.odometry_v, dtype=np.float64).reshape(-1)
        self.odometry_omega = np.asarray(self.odometry_omega, dtype=np.float64).reshape(-1)
        n = self.odometry_t_ns.shape[0]
        if self.odometry_v.shape[0] != n or self.odometry_omega.shape[0] != n:
            raise SequenceError(f"{self.name}: odometry arrays have different lengths")
        self.gps_t_ns = np.asarray(self.gps_t_ns, dtype=np.int64).reshape(-1)
        self.gps_p_w = np.asarray(self.gps_p_w, dtype=np.float64).reshape(-1, 3)
        self.gps_sigma = np.asarray(self.gps_sigma, dtype=np.float64).reshape(-1)
        n = self.gps_t_ns.shape[0]
        if self.gps_p_w.shape[0] != n or self.gps_sigma.shape[0] != n:
            raise SequenceError(f"{self.name}: GPS arrays have different lengths")

    def __len__(self) -> int:
        """Number of frames."""
        return len(self.frame_list)

    @property
    def sensor_kind(self) -> SensorKind:
        """mono, stereo, rgbd, mono-inertial or stereo-inertial (RGB-D with an IMU is rgbd: there is no
        RGB-D-inertial kind; its samples are in ``imu()`` all the same)."""
        stereo = len(self.cameras) >= 2
        if not stereo and self.frame_list and self.frame_list[0].depth is not None:
            return "rgbd"
        if len(self.imu_t_ns):
            return "stereo-inertial" if stereo else "mono-inertial"
        return "stereo" if stereo else "mono"

    @property
    def frame_t_ns(self) -> IntArray:
        """(N,) frame timestamps [ns]."""
        return np.array([f.t_ns for f in self.frame_list], dtype=np.int64)

    def frames(self) -> Iterator[Frame]:
        """The frames in time order."""
        return iter(self.frame_list)

    def imu(self) -> list[ImuSample]:
        """The IMU samples in time order (empty without an IMU)."""
        return [
            ImuSample(t_ns=int(t), gyro=g, accel=a)
            for t, g, a in zip(self.imu_t_ns, self.imu_gyro, self.imu_accel, strict=True)
        ]

    def odometry(self) -> list[OdometrySample]:
        """The wheel-odometry samples in time order (empty without odometry)."""
        return [
            OdometrySample(t_ns=int(t), v=float(v), omega=float(w))
            for t, v, w in zip(self.odometry_t_ns, self.odometry_v, self.odometry_omega, strict=True)
        ]

    def gps(self) -> list[GpsSample]:
        """The GPS fixes in time order (empty without GPS)."""
        return [
            GpsSample(t_ns=int(t), p_w=p, sigma=float(s))
            for t, p, s in zip(self.gps_t_ns, self.gps_p_w, self.gps_sigma, strict=True)
        ]

    def ground_truth_poses(self) -> list[GroundTruthPose]:
        """The ground truth as messages (frame = ``ground_truth_frame``)."""
        gt = self.ground_truth
        if gt is None:
            return []
        return [
            GroundTruthPose(t_ns=int(t), T_w_x=T, frame=self.ground_truth_frame)
            for t, T in zip(gt.t_ns, gt.poses, strict=True)
        ]

    def ground_truth_cam0(self) -> Trajectory | None:
        """The ground truth of the left camera, ``T_w_c0 = T_w_b T_b_c0`` when it is given for the body;
        None without one."""
        gt = self.ground_truth
        if gt is None or len(gt) == 0:
            return None
        if self.ground_truth_frame == "body":
            return Trajectory(gt.t_ns, gt.poses @ np.asarray(self.T_b_c[0]))
        return gt

    def measurements(self) -> Iterator[Measurement]:
        """Frames, IMU, odometry and GPS samples and ground-truth poses merged into one stream ordered by
        time.

        At equal timestamps the IMU sample comes first, then odometry, GPS, the ground truth and last the
        frame: everything measured at t is known before the frame taken at t is processed. Each stream's
        stamps increase strictly (the readers check it), so (time, rank) orders the stream totally.
        """
        streams: list[list[Measurement]] = [
            [*self.imu()],
            [*self.odometry()],
            [*self.gps()],
            [*self.ground_truth_poses()],
            [*self.frame_list],
        ]
        keyed = [_ranked(rank, ms) for rank, ms in enumerate(streams)]
        for *_, m in heapq.merge(*keyed, key=lambda x: (x[0], x[1], x[2])):
            yield m

    def close(self) -> None:
        """Close the underlying folder / archive (frames' ``ImageRef.load()`` fail afterwards)."""
        if self.source is not None:
            self.source.close()

    def __enter__(self) -> Sequence:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ranked(rank: int, ms: list[Measurement]) -> Iterator[tuple[int, int, int, Measurement]]:
    """(time, rank, index, message) of one stream (a function: a generator in a comprehension would
    see the comprehension's last rank)."""
    return ((m.t_ns, rank, i, m) for i, m in enumerate(ms))


# ------------------------------------------------------------------------ text helpers for readers
def seconds_to_ns(token: str, where: str) -> int:
    """Decimal seconds -> int ns exactly (``io/timestamps.py``), as a SequenceError."""
    try:
        return _seconds_to_ns(token, where)
    except TimestampError as e:
        raise SequenceError(str(e)) from None


def integer_ns(token: str, where: str) -> int:
    """An integer nanosecond timestamp (EuRoC csv), as a SequenceError."""
    try:
        return _integer_ns(token, where)
    except TimestampError as e:
        raise SequenceError(str(e)) from None


def check_increasing(t_ns: list[int], lines: list[int], name: str) -> None:
    """Timestamps must increase strictly (a repeated or earlier one is an error on its line)."""
    for k in range(1, len(t_ns)):
        if t_ns[k] <= t_ns[k - 1]:
            raise SequenceError(
                f"{name}:{lines[k]}: timestamp {t_ns[k]} ns is not after the previous one "
                f"({t_ns[k - 1]} ns, line {lines[k - 1]})"
            )


def sequence_name(source: SequenceSource) -> str:
    """The stripped top-level folder, else the folder / archive name without its suffix (EuRoC's
    ``mav0/`` is part of the layout, not a name)."""
    if source.prefix and source.prefix != "mav0/":
        return source.prefix.rstrip("/")
    name = source.path.name
    for suffix in _ARCHIVE_SUFFIXES:
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


# ------------------------------------------------------------------------------------ open_sequence
def detect_format(source: SequenceSource) -> SequenceFormat:
    """The layout of ``source``: rgb.txt -> tum; mav0/ or cam0/data.csv -> euroc; image_0/ + times.txt -> kitti."""
    found: list[SequenceFormat] = []
    if "rgb.txt" in source:
        found.append("tum")
    if source.is_dir("mav0") or "cam0/data.csv" in source:
        found.append("euroc")
    if source.is_dir("image_0") and "times.txt" in source:
        found.append("kitti")
    if len(found) == 1:
        return found[0]
    if found:
        raise SequenceError(
            f"{source.path}: ambiguous layout (looks like {' and '.join(found)}): pass format="
        )
    top = sorted({n.split("/", 1)[0] + ("/" if "/" in n else "") for n in source.names()})
    listing = ", ".join(top[:12]) + (", ..." if len(top) > 12 else "") if top else "nothing"
    raise SequenceError(
        f"{source.path}: unknown sequence layout: expected rgb.txt (TUM RGB-D), mav0/ or cam0/data.csv "
        f"(EuRoC/ASL) or image_0/ with times.txt (KITTI odometry); found {listing}"
    )


def open_sequence(
    path: str | os.PathLike[str],
    format: Literal["auto", "tum", "euroc", "kitti"] = "auto",
    camera: str | os.PathLike[str] | None = None,
    limits: ArchiveLimits | None = None,
    *,
    follow_symlinks: bool = True,
    gap_factor: float = DEFAULT_GAP_FACTOR,
) -> Sequence:
    """Open a TUM RGB-D, EuRoC/ASL or KITTI odometry sequence from a folder, .zip, .tar or .tar.gz.

    Symbolic links inside a folder are followed unless ``follow_symlinks`` is False; inside an archive
    they are always refused (``io.archive``). In the IMU, odometry and GPS files a step longer than
    ``gap_factor`` (> 1) times the file's median period is a warning in ``Sequence.warnings``
    (``io/sample_csv.py``).

    ``camera`` is a camera.yaml on disk: required for TUM without its own camera.yaml (and then
    preferred to it); for EuRoC and KITTI it replaces cam0's calibration. The returned sequence keeps
    the archive open for its lazy images: close it (or use it as a context manager) when done.
    """
    from slam_service.io import euroc, kitti, tum_rgbd  # the readers import this module
    from slam_service.io.camera_yaml import CameraYamlError, read_camera_yaml

    if not gap_factor > 1.0:
        raise ValueError(f"gap_factor must be > 1 (a multiple of the median period), got {gap_factor}")
    config = None
    if camera is not None:
        try:
            config = read_camera_yaml(Path(camera))
        except CameraYamlError as e:
            raise SequenceError(str(e)) from e
    source = open_source(
        path, limits if limits is not None else ArchiveLimits(), follow_symlinks=follow_symlinks
    )
    try:
        fmt = detect_format(source) if format == "auto" else format
        name = sequence_name(source)
        if fmt == "tum":
            return tum_rgbd.read_tum(source, name, camera=config, gap_factor=gap_factor)
        if fmt == "euroc":
            return euroc.read_euroc(source, name, camera=config, gap_factor=gap_factor)
        if fmt == "kitti":
            return kitti.read_kitti(source, name, camera=config)
        raise SequenceError(f"unknown format {format!r} (expected auto, tum, euroc or kitti)")
    except BaseException:
        source.close()
        raise
