"""slam_service.io: dataset readers and map/model writers (DESIGN.md, Layers).

- :func:`open_sequence` reads a TUM RGB-D, EuRoC/ASL or KITTI odometry sequence from a folder or a
  .zip / .tar / .tar.gz archive (read in place, with the safety limits of :class:`ArchiveLimits`),
  with its IMU, wheel-odometry and GPS sample files (:mod:`.sample_csv`).
- :mod:`.camera_yaml` reads and writes ``camera.yaml``; :mod:`.trajectory_io` the trajectory files;
  :mod:`.ply` point clouds; :mod:`.colmap_model` COLMAP models through pycolmap.
"""

from slam_service.io.archive import open_source
from slam_service.io.camera_yaml import (
    CameraConfig,
    CameraYamlError,
    format_camera_yaml,
    parse_camera_yaml,
    read_camera_yaml,
    write_camera_yaml,
)
from slam_service.io.sequence import (
    ImuNoise,
    OdometryNoise,
    Sequence,
    SequenceError,
    detect_format,
    open_sequence,
)
from slam_service.io.sequence_source import ArchiveError, ArchiveLimits, SequenceSource

__all__ = [
    "ArchiveError",
    "ArchiveLimits",
    "CameraConfig",
    "CameraYamlError",
    "ImuNoise",
    "OdometryNoise",
    "Sequence",
    "SequenceError",
    "SequenceSource",
    "detect_format",
    "format_camera_yaml",
    "open_sequence",
    "open_source",
    "parse_camera_yaml",
    "read_camera_yaml",
    "write_camera_yaml",
]
