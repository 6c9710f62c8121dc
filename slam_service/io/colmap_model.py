"""COLMAP models (cameras, images, points3D with tracks) written and read through pycolmap.

Conventions converted here and nowhere else (DESIGN.md "Conventions"):

- Poses: we keep ``T_w_c`` (camera -> world); COLMAP stores ``cam_from_world`` = ``T_c_w``
  (:func:`cam_from_world`, :func:`T_w_c_from_colmap`).
- Pixels: our (0, 0) is the centre of the top-left pixel (OpenCV); COLMAP's is (0.5, 0.5). Principal
  points and 2D observations are shifted by +0.5 on the way out, -0.5 on the way in
  (:func:`colmap_from_pixels`, :func:`pixels_from_colmap`).
- Cameras: no distortion -> PINHOLE; RadTan -> OPENCV (FULL_OPENCV if k3 != 0); Equidistant ->
  OPENCV_FISHEYE. COLMAP has no skew: a skewed camera is an error. SIMPLE_PINHOLE, SIMPLE_RADIAL and
  RADIAL are also read.

One rig and one frame per image (pycolmap's "trivial" rig / frame); the ids are 1-based indices:
camera i has id i + 1, image k id k + 1, point j id j + 1.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import is_se3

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


def cam_from_world(T_w_c: ArrayLike) -> pycolmap.Rigid3d:
    """COLMAP's ``cam_from_world`` (T_c_w) of our camera pose T_w_c (4, 4)."""
    T = np.asarray(T_w_c, dtype=np.float64)
    R_c_w = T[:3, :3].T
    t_c_w = -R_c_w @ T[:3, 3]
    return pycolmap.Rigid3d(np.hstack([R_c_w, t_c_w[:, None]]))


def T_w_c_from_colmap(cam_from_world: pycolmap.Rigid3d) -> FloatArray:
    """Our T_w_c (4, 4) from COLMAP's ``cam_from_world``."""
    M = np.asarray(cam_from_world.matrix(), dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = M[:, :3].T
    T[:3, 3] = -M[:, :3].T @ M[:, 3]
    return T


def colmap_camera(camera: CameraModel, camera_id: int) -> pycolmap.Camera:
    """pycolmap.Camera of our model (principal point shifted by +0.5)."""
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
    return pycolmap.Camera(
        camera_id=camera_id, model=model, width=int(camera.width), height=int(camera.height), params=params
    )


def camera_from_colmap(cam: pycolmap.Camera) -> CameraModel:
    """Our CameraModel from a pycolmap.Camera (principal point shifted by -0.5)."""
    p = [float(x) for x in cam.params]
    name = cam.model.name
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


def build_reconstruction(model: ColmapModel) -> pycolmap.Reconstruction:
    """The pycolmap.Reconstruction of ``model`` (ids = index + 1; see the module docstring)."""
    rec = pycolmap.Reconstruction()
    for i, cam in enumerate(model.cameras):
        rec.add_camera_with_trivial_rig(colmap_camera(cam, i + 1))
    n_img = len(model.image_names)
    has_obs = model.obs_image is not None and model.obs_point is not None and model.obs_uv is not None
    obs_image = model.obs_image if has_obs and model.obs_image is not None else np.zeros(0, np.int64)
    obs_point = model.obs_point if has_obs and model.obs_point is not None else np.zeros(0, np.int64)
    obs_uv = model.obs_uv if has_obs and model.obs_uv is not None else np.zeros((0, 2))
    # the 2D points of image k are its observations in the given order; idx2d[m] is the index of
    # observation m among its image's points2D
    order = np.argsort(obs_image, kind="stable")
    idx2d = np.zeros(obs_image.shape[0], dtype=np.int64)
    counts = np.bincount(obs_image, minlength=n_img)
    starts = np.cumsum(counts) - counts
    idx2d[order] = np.arange(order.size) - np.repeat(starts, counts)
    xy = colmap_from_pixels(obs_uv)
    for k in range(n_img):
        rows = order[starts[k] : starts[k] + counts[k]]
        image = pycolmap.Image(
            name=model.image_names[k],
            keypoints=xy[rows].reshape(-1, 2),
            camera_id=int(model.image_camera[k]) + 1,
            image_id=k + 1,
        )
        rec.add_image_with_trivial_frame(image, cam_from_world(model.T_w_c[k]))
    by_point = np.argsort(obs_point, kind="stable")
    p_counts = np.bincount(obs_point, minlength=model.points.shape[0])
    p_starts = np.cumsum(p_counts) - p_counts
    for j in range(model.points.shape[0]):
        rows = by_point[p_starts[j] : p_starts[j] + p_counts[j]]
        track = pycolmap.Track([pycolmap.TrackElement(int(obs_image[m]) + 1, int(idx2d[m])) for m in rows])
        color = model.colors[j] if model.colors is not None else np.zeros(3, np.uint8)
        point = pycolmap.Point3D(xyz=model.points[j], track=track, color=color)
        rec.add_point3D_with_id(j + 1, point)
    return rec


def write_colmap_model(path: str | os.PathLike[str], model: ColmapModel, binary: bool = True) -> None:
    """Write ``model`` into folder ``path`` (created if needed) as COLMAP binary or text files."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    rec = build_reconstruction(model)
    if binary:
        rec.write_binary(str(out))
    else:
        rec.write_text(str(out))


def model_from_reconstruction(rec: pycolmap.Reconstruction) -> ColmapModel:
    """Our ColmapModel of a pycolmap.Reconstruction (cameras, images and points in id order)."""
    cam_ids = sorted(rec.cameras)
    cam_index = {cid: i for i, cid in enumerate(cam_ids)}
    cameras = [camera_from_colmap(rec.cameras[cid]) for cid in cam_ids]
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
        poses.append(T_w_c_from_colmap(img.cam_from_world()))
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
