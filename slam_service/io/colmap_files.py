"""COLMAP's sparse-model files, written with numpy and the standard library alone.

The layout is COLMAP's (3.12 and later, as pycolmap 4 writes it): ``rigs``, ``cameras``, ``frames``,
``images`` and ``points3D``, as little-endian binary (``.bin``) or as text (``.txt``, numbers printed with
17 significant digits, as COLMAP's C++ streams print them). The bytes are those pycolmap writes for the
same reconstruction (tests/io/test_colmap_files.py checks it), so a model written here and one written by
pycolmap cannot be told apart.

Nothing here imports pycolmap: the HTTP service builds its COLMAP downloads with this module, and loading
pycolmap into a process installs glog's fatal-signal handlers, which take SIGTERM away from Python (no
graceful shutdown after that).

The tables are in COLMAP's conventions already (ids, ``cam_from_world`` quaternions w, x, y, z, pixel
centre of the top-left pixel at (0.5, 0.5)); :mod:`.colmap_model` converts ours. Every camera has its own
trivial rig (rig id = camera id, the camera its only sensor) and every image its own frame (frame id =
image id, ``rig_from_world`` = the image's ``cam_from_world``), as pycolmap's ``add_camera_with_trivial_rig``
and ``add_image_with_trivial_frame`` make them.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
UInt8Array = NDArray[np.uint8]

# COLMAP's CameraModelId of each model name, and the number of parameters it has
CAMERA_MODELS: Final[dict[str, tuple[int, int]]] = {
    "SIMPLE_PINHOLE": (0, 3),
    "PINHOLE": (1, 4),
    "SIMPLE_RADIAL": (2, 4),
    "RADIAL": (3, 5),
    "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8),
    "FULL_OPENCV": (6, 12),
}
SENSOR_CAMERA: Final = 0  # COLMAP's SensorType::CAMERA
NO_ERROR: Final = -1.0  # a 3D point's reprojection error before any is computed
FILE_NAMES: Final = ("rigs", "cameras", "frames", "images", "points3D")


class ColmapFileError(ValueError):
    """Tables that COLMAP's files cannot hold (the message says what and where)."""


@dataclass(frozen=True)
class ColmapCamera:
    """One camera as COLMAP stores it: its id, model name, image size and parameters (model order)."""

    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.model not in CAMERA_MODELS:
            raise ColmapFileError(f"camera {self.camera_id}: COLMAP model {self.model} is not supported")
        n = CAMERA_MODELS[self.model][1]
        if len(self.params) != n:
            raise ColmapFileError(
                f"camera {self.camera_id}: {self.model} has {n} parameters, got {len(self.params)}"
            )


@dataclass(eq=False)
class ColmapTables:
    """A whole model in COLMAP's conventions, images and points in id order.

    Image k: ``image_ids[k]``, ``image_camera_ids[k]``, ``image_names[k]``, its ``cam_from_world`` as the
    quaternion ``qvec[k]`` (w, x, y, z) and translation ``tvec[k]``, and its 2D points
    ``xy[points2D_start[k]:points2D_start[k + 1]]`` with the id of the 3D point each one observes
    (``point2D_point3D_id``: every 2D point is an observation, so the model has as many of them as
    track elements). Point j: ``point_ids[j]``, ``xyz[j]``, ``rgb[j]``, ``error[j]`` and its track
    ``track_image_id`` / ``track_point2D_idx`` in ``[track_start[j]:track_start[j + 1]]``.
    """

    cameras: list[ColmapCamera]
    image_ids: IntArray
    image_camera_ids: IntArray
    image_names: list[str]
    qvec: FloatArray
    tvec: FloatArray
    points2D_start: IntArray
    xy: FloatArray
    point2D_point3D_id: IntArray
    point_ids: IntArray
    xyz: FloatArray
    rgb: UInt8Array
    error: FloatArray
    track_start: IntArray
    track_image_id: IntArray
    track_point2D_idx: IntArray

    def __post_init__(self) -> None:
        for k, name in enumerate(self.image_names):
            # the binary form ends a name at NUL, the text form splits a line at spaces
            if not name or any(c.isspace() or c == "\0" for c in name):
                raise ColmapFileError(f"image {k}: name {name!r} is empty or has whitespace or NUL")


# ------------------------------------------------------------------------------------------ binary
def _u64(n: int) -> bytes:
    return struct.pack("<Q", n)


def _rigs_bin(t: ColmapTables) -> bytes:
    rows = [struct.pack("<IIiI", c.camera_id, 1, SENSOR_CAMERA, c.camera_id) for c in t.cameras]
    return _u64(len(rows)) + b"".join(rows)


def _cameras_bin(t: ColmapTables) -> bytes:
    rows = [
        struct.pack(
            f"<IiQQ{len(c.params)}d", c.camera_id, CAMERA_MODELS[c.model][0], c.width, c.height, *c.params
        )
        for c in t.cameras
    ]
    return _u64(len(rows)) + b"".join(rows)


def _frames_bin(t: ColmapTables) -> bytes:
    rows = [
        struct.pack("<II7dIiIQ", iid, cid, *q, *tr, 1, SENSOR_CAMERA, cid, iid)
        for iid, cid, q, tr in zip(
            t.image_ids.tolist(), t.image_camera_ids.tolist(), t.qvec.tolist(), t.tvec.tolist(), strict=True
        )
    ]
    return _u64(len(rows)) + b"".join(rows)


_POINT2D: Final = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<u8")])
_TRACK_ELEMENT: Final = np.dtype([("image_id", "<u4"), ("point2D_idx", "<u4")])


def _images_bin(t: ColmapTables) -> bytes:
    points = np.empty(t.xy.shape[0], dtype=_POINT2D)
    points["x"], points["y"], points["point3D_id"] = t.xy[:, 0], t.xy[:, 1], t.point2D_point3D_id
    rows = []
    for k, (iid, cid, q, tr) in enumerate(
        zip(t.image_ids.tolist(), t.image_camera_ids.tolist(), t.qvec.tolist(), t.tvec.tolist(), strict=True)
    ):
        a, b = int(t.points2D_start[k]), int(t.points2D_start[k + 1])
        rows.append(struct.pack("<I7dI", iid, *q, *tr, cid))
        rows.append(t.image_names[k].encode() + b"\0")
        rows.append(_u64(b - a) + points[a:b].tobytes())
    return _u64(len(t.image_names)) + b"".join(rows)


def _points3D_bin(t: ColmapTables) -> bytes:
    track = np.empty(t.track_image_id.shape[0], dtype=_TRACK_ELEMENT)
    track["image_id"], track["point2D_idx"] = t.track_image_id, t.track_point2D_idx
    rows = []
    for j, (pid, p, c, e) in enumerate(
        zip(t.point_ids.tolist(), t.xyz.tolist(), t.rgb.tolist(), t.error.tolist(), strict=True)
    ):
        a, b = int(t.track_start[j]), int(t.track_start[j + 1])
        rows.append(struct.pack("<Q3d3BdQ", pid, *p, *c, e, b - a) + track[a:b].tobytes())
    return _u64(len(rows)) + b"".join(rows)


def binary_files(tables: ColmapTables) -> dict[str, bytes]:
    """The five ``.bin`` files of the model, by file name."""
    return {
        "rigs.bin": _rigs_bin(tables),
        "cameras.bin": _cameras_bin(tables),
        "frames.bin": _frames_bin(tables),
        "images.bin": _images_bin(tables),
        "points3D.bin": _points3D_bin(tables),
    }


# -------------------------------------------------------------------------------------------- text
def _g(values: list[float]) -> str:
    """Numbers as COLMAP's streams print them (``precision(17)``, default float format = ``%.17g``)."""
    return ("%.17g " * len(values) % tuple(values))[:-1] if values else ""


def _mean(total: int, count: int) -> str:
    return "%.17g" % (total / count if count else 0.0)


def _rigs_txt(t: ColmapTables) -> str:
    head = (
        "# Rig calib list with one line of data per calib:\n"
        "#   RIG_ID, NUM_SENSORS, REF_SENSOR_TYPE, REF_SENSOR_ID, SENSORS[] as (SENSOR_TYPE, SENSOR_ID, "
        "HAS_POSE, [QW, QX, QY, QZ, TX, TY, TZ])\n"
        f"# Number of rigs: {len(t.cameras)}\n"
    )
    return head + "".join(f"{c.camera_id} 1 CAMERA {c.camera_id}\n" for c in t.cameras)


def _cameras_txt(t: ColmapTables) -> str:
    head = (
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: {len(t.cameras)}\n"
    )
    return head + "".join(
        f"{c.camera_id} {c.model} {c.width} {c.height} {_g(list(c.params))}\n" for c in t.cameras
    )


def _frames_txt(t: ColmapTables) -> str:
    head = (
        "# Frame list with one line of data per frame:\n"
        "#   FRAME_ID, RIG_ID, RIG_FROM_WORLD[QW, QX, QY, QZ, TX, TY, TZ], NUM_DATA_IDS, DATA_IDS[] as "
        "(SENSOR_TYPE, SENSOR_ID, DATA_ID)\n"
        f"# Number of frames: {len(t.image_names)}\n"
    )
    return head + "".join(
        f"{iid} {cid} {_g(q + tr)} 1 CAMERA {cid} {iid}\n"
        for iid, cid, q, tr in zip(
            t.image_ids.tolist(), t.image_camera_ids.tolist(), t.qvec.tolist(), t.tvec.tolist(), strict=True
        )
    )


def _images_txt(t: ColmapTables) -> str:
    n = len(t.image_names)
    lines = [
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {n}, mean observations per image: {_mean(t.track_image_id.shape[0], n)}\n"
    ]
    xy, ids = t.xy.tolist(), t.point2D_point3D_id.tolist()
    for k, (iid, cid, q, tr) in enumerate(
        zip(t.image_ids.tolist(), t.image_camera_ids.tolist(), t.qvec.tolist(), t.tvec.tolist(), strict=True)
    ):
        lines.append(f"{iid} {_g(q + tr)} {cid} {t.image_names[k]}\n")
        # COLMAP leaves a space after the last 2D point (it moves its stream back without truncating)
        rows = range(int(t.points2D_start[k]), int(t.points2D_start[k + 1]))
        lines.append("".join(f"{xy[m][0]:.17g} {xy[m][1]:.17g} {ids[m]} " for m in rows) + "\n")
    return "".join(lines)


def _points3D_txt(t: ColmapTables) -> str:
    n = t.point_ids.shape[0]
    lines = [
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        f"# Number of points: {n}, mean track length: {_mean(t.track_image_id.shape[0], n)}\n"
    ]
    images, idx = t.track_image_id.tolist(), t.track_point2D_idx.tolist()
    for j, (pid, p, c, e) in enumerate(
        zip(t.point_ids.tolist(), t.xyz.tolist(), t.rgb.tolist(), t.error.tolist(), strict=True)
    ):
        rows = range(int(t.track_start[j]), int(t.track_start[j + 1]))
        track = " ".join(f"{images[m]} {idx[m]}" for m in rows)
        lines.append(f"{pid} {_g(p)} {c[0]} {c[1]} {c[2]} {_g([e])} {track}\n")
    return "".join(lines)


def text_files(tables: ColmapTables) -> dict[str, bytes]:
    """The five ``.txt`` files of the model, by file name."""
    return {
        "rigs.txt": _rigs_txt(tables).encode(),
        "cameras.txt": _cameras_txt(tables).encode(),
        "frames.txt": _frames_txt(tables).encode(),
        "images.txt": _images_txt(tables).encode(),
        "points3D.txt": _points3D_txt(tables).encode(),
    }


def write_files(path: str | os.PathLike[str], files: dict[str, bytes]) -> None:
    """Write ``files`` (name -> bytes) into folder ``path``, created if needed."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        (out / name).write_bytes(data)
