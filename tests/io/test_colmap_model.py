"""slam_service.io.colmap_model: pose and pixel-centre conventions of the models it writes.

Oracles: the observations are OpenCV projections (cv2.projectPoints / cv2.fisheye.projectPoints,
pixel (0, 0) = centre of the top-left pixel); the written model is read back by pycolmap, whose own
projection (``Image.project_point``) and reprojection error must agree with them after the +0.5 shift;
pycolmap's ``Rigid3d`` gives the quaternion of a pose. tests/io/test_colmap_files.py compares the bytes
with pycolmap's own writer.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.io.colmap_model import (
    ColmapModel,
    ColmapModelError,
    T_w_c_from_colmap,
    cam_from_world,
    camera_from_colmap,
    colmap_camera,
    colmap_from_pixels,
    keyframe_model,
    pixels_from_colmap,
    read_colmap_model,
    write_colmap_model,
)

CAMERAS = [
    CameraModel(640, 480, 520.0, 515.0, 319.5, 239.5),
    CameraModel(
        752, 480, 458.654, 457.296, 367.215, 248.375, distortion=RadTan(-0.2834, 0.07396, 1.9e-4, 1.8e-5)
    ),
    CameraModel(640, 480, 500.0, 500.0, 300.0, 250.0, distortion=RadTan(-0.1, 0.02, 1e-3, -2e-3, 0.005)),
    CameraModel(800, 600, 300.0, 301.0, 400.2, 299.7, distortion=Equidistant(0.01, -0.002, 3e-4, -4e-5)),
]


def _look_at(centre: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_w_c of a camera at ``centre`` looking at ``target`` (z forward, y down, world z up)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = centre
    return T


def _opencv_project(camera: CameraModel, T_w_c: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T_c_w = np.linalg.inv(T_w_c)
    rvec = cv2.Rodrigues(T_c_w[:3, :3])[0]
    tvec = T_c_w[:3, 3]
    K = camera.K
    d = camera.distortion
    if isinstance(d, Equidistant):
        uv = cv2.fisheye.projectPoints(X.reshape(-1, 1, 3), rvec, tvec, K, d.as_array())[0].reshape(-1, 2)
    else:
        dist = np.zeros(5) if d is None else d.as_array()
        uv = cv2.projectPoints(X, rvec, tvec, K, dist)[0].reshape(-1, 2)
    z = X @ T_c_w[:3, :3].T[:, 2] + T_c_w[2, 3]
    visible = (
        (z > 0.5)
        & (uv[:, 0] > 0)
        & (uv[:, 1] > 0)
        & (uv[:, 0] < camera.width - 1)
        & (uv[:, 1] < camera.height - 1)
    )
    return uv, visible


def _scene(seed: int = 0) -> ColmapModel:
    rng = np.random.default_rng(seed)
    n_img = 8
    angles = np.linspace(0.0, 2.0 * np.pi, n_img, endpoint=False)
    T = np.stack(
        [_look_at(np.array([6.0 * np.cos(a), 6.0 * np.sin(a), 1.0]), rng.normal(0, 0.2, 3)) for a in angles]
    )
    X = rng.uniform(-1.5, 1.5, (60, 3))
    image_camera = np.arange(n_img) % len(CAMERAS)
    obs_i, obs_p, obs_uv = [], [], []
    for k in range(n_img):
        uv, vis = _opencv_project(CAMERAS[image_camera[k]], T[k], X)
        for j in np.flatnonzero(vis):
            obs_i.append(k)
            obs_p.append(int(j))
            obs_uv.append(uv[j])
    perm = rng.permutation(len(obs_i))  # observations in any order
    return keyframe_model(
        CAMERAS,
        T,
        X,
        image_camera=image_camera,
        colors=rng.integers(0, 256, (60, 3)),
        obs_image=np.array(obs_i)[perm],
        obs_point=np.array(obs_p)[perm],
        obs_uv=np.array(obs_uv)[perm],
    )


def test_pixel_and_pose_conversions() -> None:
    uv = np.array([[0.0, 0.0], [639.0, 479.0]])
    assert np.array_equal(colmap_from_pixels(uv), [[0.5, 0.5], [639.5, 479.5]])
    assert np.array_equal(pixels_from_colmap(colmap_from_pixels(uv)), uv)
    T = _look_at(np.array([1.0, 2.0, 3.0]), np.zeros(3))
    q, t = cam_from_world(T)
    rig = pycolmap.Rigid3d(pycolmap.Rotation3d(q[[1, 2, 3, 0]]), t)  # pycolmap's quaternion is x, y, z, w
    assert np.allclose(rig.matrix(), np.linalg.inv(T)[:3], atol=1e-14)  # COLMAP stores T_c_w
    assert np.allclose(T_w_c_from_colmap(rig.matrix()), T, atol=1e-14)
    for cam in CAMERAS:
        c = colmap_camera(cam, 7)
        assert c.camera_id == 7 and c.params[2:4] == (cam.cu + 0.5, cam.cv + 0.5)
        assert camera_from_colmap(c) == cam
        oracle = pycolmap.Camera(camera_id=7, model=c.model, width=c.width, height=c.height, params=c.params)
        assert (oracle.principal_point_x, oracle.principal_point_y) == (cam.cu + 0.5, cam.cv + 0.5)
    assert [colmap_camera(c, 1).model for c in CAMERAS] == [
        "PINHOLE",
        "OPENCV",
        "FULL_OPENCV",
        "OPENCV_FISHEYE",
    ]


@pytest.mark.parametrize("binary", [True, False])
def test_written_model_reads_back_in_pycolmap_with_consistent_conventions(
    tmp_path: Path, binary: bool
) -> None:
    model = _scene()
    assert model.obs_uv is not None and model.obs_image is not None and model.obs_point is not None
    assert len(model.obs_uv) > 200
    write_colmap_model(tmp_path / "sparse", model, binary=binary)
    names = {p.name for p in (tmp_path / "sparse").iterdir()}
    assert (
        {"cameras.bin", "images.bin", "points3D.bin"} <= names
        if binary
        else {"cameras.txt", "points3D.txt"} <= names
    )
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (4, 8, 60)
    assert rec.compute_num_observations() == len(model.obs_uv)
    for k in range(8):
        img = rec.images[k + 1]
        assert img.name == model.image_names[k] and img.camera_id == model.image_camera[k] + 1
        assert np.allclose(img.cam_from_world().matrix(), np.linalg.inv(model.T_w_c[k])[:3], atol=1e-12)
        assert np.allclose(img.projection_center(), model.T_w_c[k][:3, 3], atol=1e-12)
    # pycolmap's own projection of every landmark hits the OpenCV observation shifted by +0.5
    worst = 0.0
    for m in range(len(model.obs_uv)):
        img = rec.images[int(model.obs_image[m]) + 1]
        xy = img.project_point(model.points[model.obs_point[m]])
        assert xy is not None
        worst = max(worst, float(np.abs(np.asarray(xy) - (model.obs_uv[m] + 0.5)).max()))
    assert worst < 1e-6
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 1e-6
    for j in range(60):
        p = rec.points3D[j + 1]
        assert np.array_equal(p.xyz, model.points[j]) and model.colors is not None
        assert np.array_equal(p.color, model.colors[j])
        assert p.track.length() == int(np.sum(model.obs_point == j))


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip_through_our_reader(tmp_path: Path, binary: bool) -> None:
    model = _scene(seed=1)
    write_colmap_model(tmp_path / "m", model, binary=binary)
    back = read_colmap_model(tmp_path / "m")
    assert back.cameras == CAMERAS and back.image_names == model.image_names
    assert np.array_equal(back.image_camera, model.image_camera)
    assert np.allclose(back.T_w_c, model.T_w_c, atol=1e-12)
    assert np.array_equal(back.points, model.points)
    assert back.colors is not None and model.colors is not None and np.array_equal(back.colors, model.colors)
    assert back.obs_image is not None and back.obs_point is not None and back.obs_uv is not None
    assert model.obs_image is not None and model.obs_point is not None and model.obs_uv is not None
    key = lambda i, p: i * 1000 + p  # observations come back grouped by point
    a = np.argsort(key(model.obs_image, model.obs_point))
    b = np.argsort(key(back.obs_image, back.obs_point))
    assert np.array_equal(model.obs_image[a], back.obs_image[b]) and np.array_equal(
        model.obs_point[a], back.obs_point[b]
    )
    assert np.allclose(model.obs_uv[a], back.obs_uv[b], atol=1e-12)


def test_model_without_observations(tmp_path: Path) -> None:
    T = np.stack([np.eye(4), _look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3))])
    model = keyframe_model(CAMERAS[:1], T, np.array([[0.0, 0.0, 5.0]]))
    write_colmap_model(tmp_path / "m", model)
    back = read_colmap_model(tmp_path / "m")
    assert back.image_names == ["kf_000000.png", "kf_000001.png"] and back.points.shape == (1, 3)
    assert back.obs_image is not None and back.obs_image.size == 0


def test_errors(tmp_path: Path) -> None:
    skewed = CameraModel(10, 10, 5.0, 5.0, 5.0, 5.0, skew=0.1)
    with pytest.raises(ColmapModelError, match="no skew"):
        colmap_camera(skewed, 1)
    I = np.eye(4)[None]
    pts = np.zeros((2, 3))
    with pytest.raises(ColmapModelError, match="observed twice"):
        keyframe_model(CAMERAS, I, pts, obs_image=[0, 0], obs_point=[1, 1], obs_uv=[[1, 1], [2, 2]])
    with pytest.raises(ColmapModelError, match="obs_point must index the 2 points"):
        keyframe_model(CAMERAS, I, pts, obs_image=[0], obs_point=[2], obs_uv=[[1, 1]])
    with pytest.raises(ColmapModelError, match="obs_image must index the 1 images"):
        keyframe_model(CAMERAS, I, pts, obs_image=[1], obs_point=[0], obs_uv=[[1, 1]])
    with pytest.raises(ColmapModelError, match="together"):
        keyframe_model(CAMERAS, I, pts, obs_image=[0])
    with pytest.raises(ColmapModelError, match="image_camera must index the 4 cameras"):
        keyframe_model(CAMERAS, I, pts, image_camera=[4])
    bad = I.copy()
    bad[0, 0, 0] = 2.0
    with pytest.raises(ColmapModelError, match=r"T_w_c\[0\] is not a rigid transform"):
        keyframe_model(CAMERAS, bad, pts)
    with pytest.raises(ColmapModelError, match="colors must be"):
        keyframe_model(CAMERAS, I, pts, colors=[[0, 0, 300], [0, 0, 0]])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            camera_id=1, model="RADIAL_FISHEYE", width=10, height=10, params=[5.0, 5.0, 5.0, 0.1, 0.0]
        )
    )
    rec.write_binary(str(tmp_path))
    with pytest.raises(ColmapModelError, match="RADIAL_FISHEYE is not supported"):
        read_colmap_model(tmp_path)
    with pytest.raises(ColmapModelError, match="not a folder"):
        read_colmap_model(tmp_path / "missing")


def test_colmap_reader_rotation_matches_scipy() -> None:
    """cam_from_world's quaternion (w, x, y, z) is the rotation R_c_w = R_w_c^T."""
    R = Rotation.from_rotvec([0.3, -0.2, 0.9])
    T = np.eye(4)
    T[:3, :3] = R.as_matrix()
    q, _ = cam_from_world(T)
    assert np.allclose(Rotation.from_quat(q, scalar_first=True).as_matrix(), R.as_matrix().T, atol=1e-14)


def _rotations(n: int, seed: int) -> list[np.ndarray]:
    """Random rotations, with every branch of the matrix -> quaternion conversion: positive trace,
    each diagonal entry the largest, half turns (trace -1) and products that are orthonormal only to
    rounding."""
    rng = np.random.default_rng(seed)
    R = list(Rotation.random(n, random_state=seed).as_matrix())
    R += [R[k] @ R[(k + 1) % n] @ R[(k + 2) % n] for k in range(n)]
    R += [Rotation.from_rotvec(np.pi * v / np.linalg.norm(v)).as_matrix() for v in rng.normal(size=(20, 3))]
    R += [np.diag(d) for d in ([1.0, 1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0], [-1.0, -1.0, 1.0])]
    return R


def test_the_pose_quaternion_is_bit_for_bit_pycolmaps() -> None:
    """The written files hold pycolmap's bits: the quaternion of cam_from_world is exactly the one
    pycolmap.Rigid3d computes from the same 3x4 matrix (Eigen, normalised)."""
    rng = np.random.default_rng(3)
    for R in _rotations(3000, seed=3):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = rng.normal(size=3)
        q, t = cam_from_world(T)
        oracle = pycolmap.Rigid3d(np.hstack([R.T, t[:, None]]))
        assert np.array_equal(q, np.asarray(oracle.rotation.quat)[[3, 0, 1, 2]]), R
        assert np.array_equal(t, np.asarray(oracle.translation))
