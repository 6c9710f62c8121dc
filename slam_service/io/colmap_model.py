"""COLMAP models (cameras, images, points3D with tracks) in our conventions, written by
:mod:`.colmap_files` (numpy only) and read through pycolmap (imported by :func:`read_colmap_model` alone).

Conventions converted here and nowhere else (DESIGN.md "Conventions"):

- Poses: we keep ``T_w_c`` (camera -> world); COLMAP stores ``cam_from_world`` = ``T_c_w`` as a unit
  quaternion (w, x, y, z) and a translation (:func:`cam_from_world`, :func:`T_w_c_from_colmap`). The
  quaternion is computed as Eigen computes it from a rotation matrix, so that the files are the bytes
  pycolmap writes.
- Pixels: our (0, 0) is the centre of the top-left pixel (OpenCV); COLMAP's is (0.5, 0.5). Principal
  points and 2D observations are shifted by +0.5 on the way out, -0.5 on the way in
  (:func:`colmap_from_pixels`, :func:`pixels_from_colmap`).
- Cameras: no distortion -> PINHOLE; RadTan -> OPENCV (FULL_OPENCV if k3 != 0); Equidistant ->
  OPENCV_FISHEYE. COLMAP has no skew: a skewed camera is an error. SIMPLE_PINHOLE, SIMPLE_RADIAL and
  RADIAL are also read.

One rig and one frame per image (COLMAP's "trivial" rig / frame); the ids are 1-based indices:
camera i has id i + 1, image k id k + 1, point j id j + 1.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import is_se3
from slam_service.io.colmap_files import (
    NO_ERROR,
    ColmapCamera,
    ColmapFileError,
    ColmapTables,
    binary_files,
    text_files,
    write_files,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
UInt8Array = NDArray[np.uint8]

PIXEL_OFFSET = 0.5  # COLMAP pixel coordinates = ours + 0.5


class ColmapModelError(ValueError):
    """A model that cannot be written (skew, bad shapes, bad indices) or read (unknown camera model)."""


def colmap_from_pixels(uv: ArrayLike) -> FloatArray:
    """Our pixel coordinates (..., 2) (top-left pixel centre at 0, 0) -> COLMAP's (centre at 0.5)."""
    return np.asarray(uv, dtype=np.float64) + PIXEL_OFFSET


def pixels_from_colmap(xy: ArrayLike) -> FloatArray:
    """COLMAP pixel coordinates (..., 2) -> ours."""
    return np.asarray(xy, dtype=np.float64) - PIXEL_OFFSET


def _quat_wxyz(R: FloatArray) -> list[float]:
    """The unit quaternion (w, x, y, z) of rotation matrix ``R`` (3, 3), computed operation by operation as
    Eigen's ``Quaterniond(matrix).normalized()`` does (Shoemake's method), so that the written files hold
    the same bits as pycolmap's."""
    m = [[float(v) for v in row] for row in R]
    trace = m[0][0] + (m[1][1] + m[2][2])  # Eigen's summation order
    q = [0.0, 0.0, 0.0, 0.0]  # x, y, z, w (Eigen's coefficient order)
    if trace > 0.0:
        t = math.sqrt(trace + 1.0)
        q[3] = 0.5 * t
        t = 0.5 / t
        q[0] = (m[2][1] - m[1][2]) * t
        q[1] = (m[0][2] - m[2][0]) * t
        q[2] = (m[1][0] - m[0][1]) * t
    else:
        i = 0
        if m[1][1] > m[0][0]:
            i = 1
        if m[2][2] > m[i][i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        t = math.sqrt(m[i][i] - m[j][j] - m[k][k] + 1.0)
        q[i] = 0.5 * t
        t = 0.5 / t
        q[3] = (m[k][j] - m[j][k]) * t
        q[j] = (m[j][i] + m[i][j]) * t
        q[k] = (m[k][i] + m[i][k]) * t
    x, y, z, w = q
    norm = math.sqrt((x * x + z * z) + (y * y + w * w))  # Eigen's pairwise (vectorised) sum
    return [w / norm, x / norm, y / norm, z / norm]


def cam_from_world(T_w_c: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """COLMAP's ``cam_from_world`` (T_c_w) of our camera pose T_w_c (4, 4): quaternion (w, x, y, z) and
    translation."""
    T = np.asarray(T_w_c, dtype=np.float64)
    R_c_w = T[:3, :3].T
    t_c_w = -R_c_w @ T[:3, 3]
    return np.array(_quat_wxyz(R_c_w)), t_c_w


def T_w_c_from_colmap(cam_from_world_3x4: ArrayLike) -> FloatArray:
    """Our T_w_c (4, 4) from COLMAP's ``cam_from_world`` as a 3x4 matrix [R_c_w | t_c_w]."""
    M = np.asarray(cam_from_world_3x4, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = M[:, :3].T
    T[:3, 3] = -M[:, :3].T @ M[:, 3]
    return T


def colmap_camera(camera: CameraModel, camera_id: int) -> ColmapCamera:
    """COLMAP's form of our camera model (principal point shifted by +0.5)."""
    if camera.skew != 0.0:
        raise ColmapModelError(f"COLMAP cameras have no skew: cannot write a camera with skew={camera.skew}")
    cx, cy = camera.cu + PIXEL_OFFSET, camera.cv + PIXEL_OFFSET
    d = camera.distortion
    base = [camera.fu, camera.fv, cx, cy]
    if d is None:
        model, params = "PINHOLE", base
    elif isinstance(d, RadTan) and d.k3 == 0.0:
        model, params = "OPENCV", [*base, d.k1, d.k2, d.p1, d.p2]
    elif isinstance(d, RadTan):
        model, params = "FULL_OPENCV", [*base, d.k1, d.k2, d.p1, d.p2, d.k3, 0.0, 0.0, 0.0]
    else:
        model, params = "OPENCV_FISHEYE", [*base, d.k1, d.k2, d.k3, d.k4]
    return ColmapCamera(
        camera_id, model, int(camera.width), int(camera.height), tuple(float(p) for p in params)
    )


def camera_from_colmap(cam: ColmapCamera) -> CameraModel:
    """Our CameraModel from COLMAP's form of a camera (principal point shifted by -0.5)."""
    p = list(cam.params)
    name = cam.model
    distortion: RadTan | Equidistant | None = None
    if name == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fu = fv = f
    elif name == "PINHOLE":
        fu, fv, cx, cy = p
    elif name == "SIMPLE_RADIAL":
        f, cx, cy, k = p
        fu = fv = f
        distortion = RadTan(k1=k)
    elif name == "RADIAL":
        f, cx, cy, k1, k2 = p
        fu = fv = f
        distortion = RadTan(k1=k1, k2=k2)
    elif name == "OPENCV":
        fu, fv, cx, cy, k1, k2, p1, p2 = p
        distortion = RadTan(k1, k2, p1, p2)
    elif name == "FULL_OPENCV":
        fu, fv, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = p
        if (k4, k5, k6) != (0.0, 0.0, 0.0):
            raise ColmapModelError(f"camera {cam.camera_id}: FULL_OPENCV with k4..k6 != 0 is not supported")
        distortion = RadTan(k1, k2, p1, p2, k3)
    elif name == "OPENCV_FISHEYE":
        fu, fv, cx, cy, k1, k2, k3, k4 = p
        distortion = Equidistant(k1, k2, k3, k4)
    else:
        raise ColmapModelError(f"camera {cam.camera_id}: COLMAP model {name} is not supported")
    try:
        return CameraModel(
            int(cam.width),
            int(cam.height),
            fu,
            fv,
            cx - PIXEL_OFFSET,
            cy - PIXEL_OFFSET,
            distortion=distortion,
        )
    except CameraError as e:
        raise ColmapModelError(f"camera {cam.camera_id}: {e}") from None


@dataclass(eq=False)
class ColmapModel:
    """A sparse model in our conventions.

    ``image_camera[k]`` is the index in ``cameras`` of image k, ``T_w_c[k]`` its pose. Observation m
    says that point ``obs_point[m]`` is seen in image ``obs_image[m]`` at pixel ``obs_uv[m]`` (ours).
    """

    cameras: list[CameraModel]
    image_names: list[str]
    image_camera: IntArray
    T_w_c: FloatArray
    points: FloatArray
    colors: UInt8Array | None = None
    obs_image: IntArray | None = None
    obs_point: IntArray | None = None
    obs_uv: FloatArray | None = None

    def __post_init__(self) -> None:
        self.image_camera = np.asarray(self.image_camera, dtype=np.int64).reshape(-1)
        self.T_w_c = np.asarray(self.T_w_c, dtype=np.float64).reshape(-1, 4, 4)
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        n_img, n_pts = len(self.image_names), self.points.shape[0]
        if self.image_camera.shape[0] != n_img or self.T_w_c.shape[0] != n_img:
            raise ColmapModelError(
                f"{n_img} image names, {self.image_camera.shape[0]} camera indices, {self.T_w_c.shape[0]} poses"
            )
        if len(set(self.image_names)) != n_img:
            raise ColmapModelError("image names must be unique")
        if n_img and (self.image_camera.min() < 0 or self.image_camera.max() >= len(self.cameras)):
            raise ColmapModelError(f"image_camera must index the {len(self.cameras)} cameras")
        bad = ~is_se3(self.T_w_c) if n_img else np.zeros(0, bool)
        if np.any(bad):
            raise ColmapModelError(f"T_w_c[{int(np.flatnonzero(bad)[0])}] is not a rigid transform")
        if not np.all(np.isfinite(self.points)):
            raise ColmapModelError("points must be finite")
        if self.colors is not None:
            c = np.asarray(self.colors)
            if (
                c.shape != (n_pts, 3)
                or not np.issubdtype(c.dtype, np.integer)
                or (c.size and (c.min() < 0 or c.max() > 255))
            ):
                raise ColmapModelError(f"colors must be ({n_pts}, 3) integers in [0, 255]")
            self.colors = c.astype(np.uint8)
        given = [x is not None for x in (self.obs_image, self.obs_point, self.obs_uv)]
        if any(given) and not all(given):
            raise ColmapModelError("give obs_image, obs_point and obs_uv together")
        if all(given):
            self.obs_image = np.asarray(self.obs_image, dtype=np.int64).reshape(-1)
            self.obs_point = np.asarray(self.obs_point, dtype=np.int64).reshape(-1)
            self.obs_uv = np.asarray(self.obs_uv, dtype=np.float64).reshape(-1, 2)
            m = self.obs_image.shape[0]
            if self.obs_point.shape[0] != m or self.obs_uv.shape[0] != m:
                raise ColmapModelError("obs_image, obs_point and obs_uv must have the same length")
            if m and (self.obs_image.min() < 0 or self.obs_image.max() >= n_img):
                raise ColmapModelError(f"obs_image must index the {n_img} images")
            if m and (self.obs_point.min() < 0 or self.obs_point.max() >= n_pts):
                raise ColmapModelError(f"obs_point must index the {n_pts} points")
            if not np.all(np.isfinite(self.obs_uv)):
                raise ColmapModelError("obs_uv must be finite")
            pairs = self.obs_image * max(n_pts, 1) + self.obs_point
            if np.unique(pairs).size != m:
                raise ColmapModelError("a point is observed twice in the same image")


def colmap_tables(model: ColmapModel) -> ColmapTables:
    """``model`` in COLMAP's conventions (ids = index + 1; see the module docstring). The 2D points of
    image k are its observations in the given order; a point's track lists its observations in the given
    order too."""
    n_img, n_pts = len(model.image_names), model.points.shape[0]
    has_obs = model.obs_image is not None and model.obs_point is not None and model.obs_uv is not None
    obs_image = model.obs_image if has_obs and model.obs_image is not None else np.zeros(0, np.int64)
    obs_point = model.obs_point if has_obs and model.obs_point is not None else np.zeros(0, np.int64)
    obs_uv = model.obs_uv if has_obs and model.obs_uv is not None else np.zeros((0, 2))
    # idx2d[m] is the index of observation m among its image's 2D points
    order = np.argsort(obs_image, kind="stable")
    idx2d = np.zeros(obs_image.shape[0], dtype=np.int64)
    counts = np.bincount(obs_image, minlength=n_img)
    starts = np.cumsum(counts) - counts
    idx2d[order] = np.arange(order.size) - np.repeat(starts, counts)
    by_point = np.argsort(obs_point, kind="stable")
    poses = [cam_from_world(T) for T in model.T_w_c]
    return ColmapTables(
        cameras=[colmap_camera(cam, i + 1) for i, cam in enumerate(model.cameras)],
        image_ids=np.arange(1, n_img + 1, dtype=np.int64),
        image_camera_ids=model.image_camera + 1,
        image_names=list(model.image_names),
        qvec=np.array([q for q, _ in poses], dtype=np.float64).reshape(-1, 4),
        tvec=np.array([t for _, t in poses], dtype=np.float64).reshape(-1, 3),
        points2D_start=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        xy=colmap_from_pixels(obs_uv[order]).reshape(-1, 2),
        point2D_point3D_id=obs_point[order] + 1,
        point_ids=np.arange(1, n_pts + 1, dtype=np.int64),
        xyz=model.points,
        rgb=model.colors if model.colors is not None else np.zeros((n_pts, 3), np.uint8),
        error=np.full(n_pts, NO_ERROR),
        track_start=np.concatenate([[0], np.cumsum(np.bincount(obs_point, minlength=n_pts))]).astype(
            np.int64
        ),
        track_image_id=obs_image[by_point] + 1,
        track_point2D_idx=idx2d[by_point],
    )


def colmap_model_files(model: ColmapModel, binary: bool = True) -> dict[str, bytes]:
    """The files of ``model`` (name -> bytes), COLMAP binary or text."""
    try:
        tables = colmap_tables(model)
    except ColmapFileError as e:
        raise ColmapModelError(str(e)) from None
    return binary_files(tables) if binary else text_files(tables)


def write_colmap_model(path: str | os.PathLike[str], model: ColmapModel, binary: bool = True) -> None:
    """Write ``model`` into folder ``path`` (created if needed) as COLMAP binary or text files."""
    write_files(path, colmap_model_files(model, binary))


def model_from_reconstruction(rec: Any) -> ColmapModel:
    """Our ColmapModel of a ``pycolmap.Reconstruction`` (cameras, images and points in id order)."""
    cam_ids = sorted(rec.cameras)
    cam_index = {cid: i for i, cid in enumerate(cam_ids)}
    cameras = []
    for cid in cam_ids:
        c = rec.cameras[cid]
        try:
            cam = ColmapCamera(
                cid, c.model.name, int(c.width), int(c.height), tuple(float(p) for p in c.params)
            )
        except ColmapFileError as e:
            raise ColmapModelError(str(e)) from None
        cameras.append(camera_from_colmap(cam))
    img_ids = sorted(rec.images)
    img_index = {iid: k for k, iid in enumerate(img_ids)}
    names: list[str] = []
    image_camera: list[int] = []
    poses: list[FloatArray] = []
    for iid in img_ids:
        img = rec.images[iid]
        if not img.has_pose:
            raise ColmapModelError(f"image {iid} ({img.name!r}) has no pose")
        names.append(img.name)
        image_camera.append(cam_index[img.camera_id])
        poses.append(T_w_c_from_colmap(img.cam_from_world().matrix()))
    pt_ids = sorted(rec.points3D)
    points = np.array([rec.points3D[pid].xyz for pid in pt_ids], dtype=np.float64).reshape(-1, 3)
    colors = np.array([rec.points3D[pid].color for pid in pt_ids], dtype=np.uint8).reshape(-1, 3)
    obs_i: list[int] = []
    obs_p: list[int] = []
    obs_xy: list[FloatArray] = []
    for j, pid in enumerate(pt_ids):
        for el in rec.points3D[pid].track.elements:
            obs_i.append(img_index[el.image_id])
            obs_p.append(j)
            obs_xy.append(np.asarray(rec.images[el.image_id].points2D[el.point2D_idx].xy, dtype=np.float64))
    return ColmapModel(
        cameras=cameras,
        image_names=names,
        image_camera=np.array(image_camera, dtype=np.int64),
        T_w_c=np.array(poses, dtype=np.float64).reshape(-1, 4, 4),
        points=points,
        colors=colors,
        obs_image=np.array(obs_i, dtype=np.int64),
        obs_point=np.array(obs_p, dtype=np.int64),
        obs_uv=pixels_from_colmap(np.array(obs_xy, dtype=np.float64).reshape(-1, 2)),
    )


def read_colmap_model(path: str | os.PathLike[str]) -> ColmapModel:
    """Read a COLMAP model folder (binary or text) with pycolmap, in our conventions."""
    import pycolmap  # here only: a process that writes models never loads it (colmap_files docstring)

    p = Path(path)
    if not p.is_dir():
        raise ColmapModelError(f"{p}: not a folder")
    try:
        rec = pycolmap.Reconstruction(str(p))
    except Exception as e:  # pycolmap raises plain RuntimeError / ValueError for missing or bad files
        raise ColmapModelError(f"{p}: cannot read the COLMAP model ({e})") from None
    return model_from_reconstruction(rec)


def keyframe_model(
    cameras: Sequence[CameraModel],
    T_w_c: ArrayLike,
    points: ArrayLike,
    *,
    image_camera: ArrayLike | None = None,
    image_names: Sequence[str] | None = None,
    colors: ArrayLike | None = None,
    obs_image: ArrayLike | None = None,
    obs_point: ArrayLike | None = None,
    obs_uv: ArrayLike | None = None,
) -> ColmapModel:
    """A ColmapModel from keyframe poses T_w_c (K, 4, 4) and landmarks (M, 3); images named
    ``kf_000000.png`` ... and all taken with camera 0 unless given."""
    T = np.asarray(T_w_c, dtype=np.float64).reshape(-1, 4, 4)
    n = T.shape[0]
    return ColmapModel(
        cameras=list(cameras),
        image_names=list(image_names) if image_names is not None else [f"kf_{k:06d}.png" for k in range(n)],
        image_camera=np.zeros(n, np.int64) if image_camera is None else np.asarray(image_camera, np.int64),
        T_w_c=T,
        points=np.asarray(points, dtype=np.float64),
        colors=None if colors is None else np.asarray(colors),
        obs_image=None if obs_image is None else np.asarray(obs_image),
        obs_point=None if obs_point is None else np.asarray(obs_point),
        obs_uv=None if obs_uv is None else np.asarray(obs_uv),
    )
