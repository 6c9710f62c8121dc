"""KITTI odometry sequences: image_0/, image_1/, times.txt, calib.txt, poses.txt.

Layout (one sequence of the KITTI odometry benchmark, ``sequences/NN`` + ``poses/NN.txt``)::

    image_0/000000.png ...   left grayscale images (rectified), one per line of times.txt
    image_1/000000.png ...   right images (optional)
    times.txt                one time in seconds per frame
    calib.txt                "P0: 12 numbers" (3x4 row-major projection matrices P0..P3, Tr)
    poses.txt                optional ground truth: 12 numbers per line, T_w_c0 (trajectory_io)

Calibration: images are rectified, so ``P_i = K_i [I | t_i]`` with K_i upper triangular; cam0's model
is ``K_0`` with no distortion and the image size read from the first PNG's header. The right camera
sits at ``t_0 - t_1`` in cam0 (for KITTI ``b = -P1[0,3] / P1[0,0]`` along x, about 0.54 m), so
``T_b_c = [I, T_c0_c1]`` with body = cam0, and the ground truth is of 'cam0'. A camera appears in
``Sequence.cameras`` only if its images are there (the calibration of P1 is in
:class:`KittiCalib` either way).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraError, CameraModel
from slam_service.io.camera_yaml import CameraConfig
from slam_service.io.sequence import Sequence, SequenceError
from slam_service.io.sequence_source import SequenceSource
from slam_service.io.timestamps import data_lines
from slam_service.io.trajectory_io import TrajectoryFormatError, parse_kitti, parse_kitti_times
from slam_service.messages import Frame

FloatArray = NDArray[np.float64]

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class KittiError(SequenceError):
    """A KITTI sequence with a missing or malformed file (``file:line: ...``)."""


@dataclass(frozen=True, eq=False)
class KittiCalib:
    """calib.txt: every 3x4 matrix by name, and the rectified K and offset t of P0 and P1."""

    matrices: dict[str, FloatArray]
    K0: FloatArray
    t0: FloatArray
    K1: FloatArray | None
    t1: FloatArray | None

    @property
    def T_c0_c1(self) -> FloatArray | None:
        """Pose of the right camera in the left one (a pure translation for rectified images)."""
        if self.t1 is None:
            return None
        T = np.eye(4)
        T[:3, 3] = self.t0 - self.t1
        return T

    @property
    def baseline(self) -> float | None:
        """Stereo baseline [m], ``-P1[0,3] / P1[0,0]`` for KITTI's P0 with zero offset."""
        T = self.T_c0_c1
        return None if T is None else float(np.linalg.norm(T[:3, 3]))


def _rectified(P: FloatArray, where: str, key: str) -> tuple[FloatArray, FloatArray]:
    """Split P = K [I | t]: K is P[:, :3] (upper triangular, K[2,2] = 1), t = K^-1 P[:, 3]."""
    K = P[:, :3]
    if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        raise KittiError(f"{where}: {key} is not a rectified projection K [I | t] (left block {K.tolist()})")
    if not (K[0, 0] > 0.0 and K[1, 1] > 0.0):
        raise KittiError(f"{where}: {key} has a non-positive focal length ({K[0, 0]}, {K[1, 1]})")
    t: FloatArray = np.linalg.solve(K, P[:, 3]).astype(np.float64)
    return K.copy(), t


def parse_calib(text: str, name: str) -> KittiCalib:
    """calib.txt -> KittiCalib; every line is ``NAME: 12 numbers``; P0 is required."""
    matrices: dict[str, FloatArray] = {}
    lines: dict[str, int] = {}
    for line, s in data_lines(text):
        key, sep, rest = s.partition(":")
        key = key.strip()
        if not sep or not key or " " in key:
            raise KittiError(f"{name}:{line}: expected 'NAME: 12 numbers', got {s[:40]!r}")
        fields = rest.split()
        if len(fields) != 12:
            raise KittiError(f"{name}:{line}: {key} has {len(fields)} numbers, expected 12 (3x4 row-major)")
        try:
            m = np.array([float(f) for f in fields], dtype=np.float64).reshape(3, 4)
        except ValueError:
            raise KittiError(f"{name}:{line}: {key} has a field that is not a number") from None
        if not np.all(np.isfinite(m)):
            raise KittiError(f"{name}:{line}: {key} has a non-finite number")
        if key in matrices:
            raise KittiError(f"{name}:{line}: {key} appears twice (first on line {lines[key]})")
        matrices[key] = m
        lines[key] = line
    if "P0" not in matrices:
        raise KittiError(f"{name}: no P0 line (the left camera's projection matrix)")
    K0, t0 = _rectified(matrices["P0"], f"{name}:{lines['P0']}", "P0")
    K1 = t1 = None
    if "P1" in matrices:
        K1, t1 = _rectified(matrices["P1"], f"{name}:{lines['P1']}", "P1")
    return KittiCalib(matrices=matrices, K0=K0, t0=t0, K1=K1, t1=t1)


def png_size(data: bytes, where: str) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk, without decoding the image."""
    if len(data) < 24 or data[:8] != _PNG_MAGIC or data[12:16] != b"IHDR":
        raise KittiError(f"{where}: not a PNG image (cannot read its size)")
    width, height = struct.unpack(">II", data[16:24])
    if width == 0 or height == 0:
        raise KittiError(f"{where}: PNG header gives an empty image ({width}x{height})")
    return int(width), int(height)


def _images(source: SequenceSource, folder: str, n: int) -> list[str]:
    """image_k/000000.png ... for the n frames of times.txt; missing or extra PNGs are errors."""
    expected = [f"{folder}/{i:06d}.png" for i in range(n)]
    present = {m for m in source.list_dir(folder) if m.lower().endswith(".png")}
    for m in expected:
        if m not in present:
            raise KittiError(f"{source.describe(m)}: missing (times.txt lists {n} frames)")
    extra = sorted(present - set(expected))
    if extra:
        raise KittiError(f"{source.describe(extra[0])}: not one of the {n} frames of times.txt")
    return expected


def _camera(K: FloatArray, width: int, height: int, where: str) -> CameraModel:
    try:
        return CameraModel(
            width=width,
            height=height,
            fu=float(K[0, 0]),
            fv=float(K[1, 1]),
            cu=float(K[0, 2]),
            cv=float(K[1, 2]),
            skew=float(K[0, 1]),
        )
    except CameraError as e:
        raise KittiError(f"{where}: {e}") from None


def read_kitti(source: SequenceSource, name: str, camera: CameraConfig | None = None) -> Sequence:
    """Read a KITTI odometry sequence from ``source`` (see the module docstring)."""
    for required in ("times.txt", "calib.txt"):
        if required not in source:
            raise KittiError(f"{source.path}: not a KITTI sequence: {required} is missing")
    if not source.is_dir("image_0"):
        raise KittiError(f"{source.path}: not a KITTI sequence: image_0/ is missing")
    try:
        t_ns = parse_kitti_times(source.read_text("times.txt"), source.describe("times.txt"))
    except TrajectoryFormatError as e:
        raise KittiError(str(e)) from e
    if np.any(np.diff(t_ns) <= 0):
        k = int(np.flatnonzero(np.diff(t_ns) <= 0)[0]) + 1
        raise KittiError(f"{source.describe('times.txt')}: time of frame {k} is not after the previous one")
    n = int(t_ns.size)
    calib_name = source.describe("calib.txt")
    calib = parse_calib(source.read_text("calib.txt"), calib_name)
    left = _images(source, "image_0", n)
    width, height = png_size(source.read_bytes(left[0]), source.describe(left[0]))
    cameras = [_camera(calib.K0, width, height, calib_name)]
    T_b_c = [np.eye(4)]
    if camera is not None:
        cameras[0] = camera.camera
        if camera.T_b_c is not None:
            T_b_c[0] = np.array(camera.T_b_c, dtype=np.float64)
    right: list[str] | None = None
    if source.is_dir("image_1"):
        if calib.K1 is None or calib.T_c0_c1 is None:
            raise KittiError(f"{calib_name}: image_1/ exists but calib.txt has no P1")
        right = _images(source, "image_1", n)
        w1, h1 = png_size(source.read_bytes(right[0]), source.describe(right[0]))
        cameras.append(_camera(calib.K1, w1, h1, calib_name))
        T_b_c.append(T_b_c[0] @ calib.T_c0_c1)
    frames = [
        Frame(
            t_ns=int(t_ns[i]),
            seq=i,
            image=source.image_ref(left[i]),
            right=None if right is None else source.image_ref(right[i]),
        )
        for i in range(n)
    ]
    ground_truth = None
    if "poses.txt" in source:
        try:
            ground_truth = parse_kitti(
                source.read_text("poses.txt"), source.describe("poses.txt"), times_ns=t_ns
            )
        except TrajectoryFormatError as e:
            raise KittiError(str(e)) from e
    return Sequence(
        name=name,
        format="kitti",
        cameras=cameras,
        T_b_c=T_b_c,
        frame_list=frames,
        ground_truth=ground_truth,
        ground_truth_frame="cam0",
        source=source,
    )
