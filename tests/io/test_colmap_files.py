"""slam_service.io.colmap_files: COLMAP's model files without pycolmap.

Oracle: pycolmap's own writers. The same model is built as a ``pycolmap.Reconstruction`` (trivial rig per
camera, trivial frame per image, the observations in the same order) and written with ``write_binary`` /
``write_text``; every file we write must be byte for byte the file pycolmap writes. A subprocess checks that
writing a model (and the service's COLMAP zip) never loads pycolmap.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.io.colmap_files import ColmapCamera, ColmapFileError, ColmapTables
from slam_service.io.colmap_model import (
    ColmapModel,
    ColmapModelError,
    colmap_model_files,
    keyframe_model,
    write_colmap_model,
)

REPO = Path(__file__).resolve().parents[2]
CAMERAS = [
    CameraModel(640, 480, 520.0, 515.0, 319.5, 239.5),
    CameraModel(
        752, 480, 458.654, 457.296, 367.215, 248.375, distortion=RadTan(-0.2834, 0.07396, 1.9e-4, 1.8e-5)
    ),
    CameraModel(640, 480, 500.0, 500.0, 300.0, 250.0, distortion=RadTan(-0.1, 0.02, 1e-3, -2e-3, 0.005)),
    CameraModel(800, 600, 300.0, 301.0, 400.2, 299.7, distortion=Equidistant(0.01, -0.002, 3e-4, -4e-5)),
]


def _random_model(seed: int, n_img: int, n_pts: int, p_obs: float) -> ColmapModel:
    """Random poses and points, each point seen in a random subset of the images (observations shuffled;
    some points seen nowhere, some images seeing nothing)."""
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n_img, 1, 1))
    T[:, :3, :3] = Rotation.random(n_img, random_state=seed).as_matrix() if n_img else np.zeros((0, 3, 3))
    T[:, :3, 3] = rng.normal(0.0, 3.0, (n_img, 3))
    seen = rng.random((n_img, n_pts)) < p_obs
    if n_img > 1:
        seen[-1] = False  # the last image sees nothing
    obs_i, obs_p = np.nonzero(seen)
    perm = rng.permutation(obs_i.size)
    return keyframe_model(
        CAMERAS,
        T,
        rng.normal(0.0, 2.0, (n_pts, 3)),
        image_camera=rng.integers(0, len(CAMERAS), n_img),
        image_names=[f"kf_{k:06d}_{1_000_000 * k}.png" for k in range(n_img)],
        colors=rng.integers(0, 256, (n_pts, 3)),
        obs_image=obs_i[perm],
        obs_point=obs_p[perm],
        obs_uv=rng.uniform(0.0, 600.0, (obs_i.size, 2)),
    )


def _pycolmap_reconstruction(model: ColmapModel) -> pycolmap.Reconstruction:
    """The oracle: the same model built with pycolmap's own objects (ids = index + 1)."""
    rec = pycolmap.Reconstruction()
    for i, cam in enumerate(model.cameras):
        d = cam.distortion
        base = [cam.fu, cam.fv, cam.cu + 0.5, cam.cv + 0.5]
        if d is None:
            name, params = "PINHOLE", base
        elif isinstance(d, RadTan) and d.k3 == 0.0:
            name, params = "OPENCV", [*base, d.k1, d.k2, d.p1, d.p2]
        elif isinstance(d, RadTan):
            name, params = "FULL_OPENCV", [*base, d.k1, d.k2, d.p1, d.p2, d.k3, 0.0, 0.0, 0.0]
        else:
            name, params = "OPENCV_FISHEYE", [*base, d.k1, d.k2, d.k3, d.k4]
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(camera_id=i + 1, model=name, width=cam.width, height=cam.height, params=params)
        )
    assert model.obs_image is not None and model.obs_point is not None and model.obs_uv is not None
    index_in_image: dict[int, int] = {}
    for k in range(len(model.image_names)):
        rows = np.flatnonzero(model.obs_image == k)  # this image's observations, in the given order
        index_in_image.update({int(m): n for n, m in enumerate(rows)})
        R_c_w = model.T_w_c[k][:3, :3].T
        pose = pycolmap.Rigid3d(np.hstack([R_c_w, (-R_c_w @ model.T_w_c[k][:3, 3])[:, None]]))
        image = pycolmap.Image(
            name=model.image_names[k],
            keypoints=(model.obs_uv[rows] + 0.5).reshape(-1, 2),
            camera_id=int(model.image_camera[k]) + 1,
            image_id=k + 1,
        )
        rec.add_image_with_trivial_frame(image, pose)
    assert model.colors is not None
    for j in range(model.points.shape[0]):
        rows = np.flatnonzero(model.obs_point == j)
        track = pycolmap.Track(
            [pycolmap.TrackElement(int(model.obs_image[m]) + 1, index_in_image[int(m)]) for m in rows]
        )
        rec.add_point3D_with_id(
            j + 1, pycolmap.Point3D(xyz=model.points[j], track=track, color=model.colors[j])
        )
    return rec


@pytest.mark.parametrize(
    ("seed", "n_img", "n_pts", "p_obs"),
    [(0, 12, 200, 0.3), (1, 3, 40, 0.9), (2, 5, 30, 0.0), (3, 1, 0, 0.0), (4, 0, 0, 0.0), (5, 40, 500, 0.05)],
)
@pytest.mark.parametrize("binary", [True, False])
def test_the_files_are_pycolmaps_bytes(
    tmp_path: Path, seed: int, n_img: int, n_pts: int, p_obs: float, binary: bool
) -> None:
    model = _random_model(seed, n_img, n_pts, p_obs)
    ours = colmap_model_files(model, binary)
    oracle = _pycolmap_reconstruction(model)
    (oracle.write_binary if binary else oracle.write_text)(str(tmp_path))
    theirs = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(ours) == sorted(theirs)
    for name in theirs:
        assert ours[name] == theirs[name], name


def test_write_colmap_model_writes_the_files_pycolmap_reads(tmp_path: Path) -> None:
    model = _random_model(6, 6, 80, 0.5)
    write_colmap_model(tmp_path / "sparse", model)
    assert {p.name for p in (tmp_path / "sparse").iterdir()} == {
        "rigs.bin",
        "cameras.bin",
        "frames.bin",
        "images.bin",
        "points3D.bin",
    }
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert model.obs_image is not None
    assert (rec.num_cameras(), rec.num_images(), rec.num_points3D()) == (4, 6, 80)
    assert rec.compute_num_observations() == model.obs_image.size


def test_what_the_files_cannot_hold_is_refused() -> None:
    with pytest.raises(ColmapFileError, match="camera 3: PINHOLE has 4 parameters, got 3"):
        ColmapCamera(3, "PINHOLE", 10, 10, (1.0, 2.0, 3.0))
    with pytest.raises(ColmapFileError, match="RADIAL_FISHEYE is not supported"):
        ColmapCamera(1, "RADIAL_FISHEYE", 10, 10, (1.0, 2.0, 3.0, 4.0, 5.0))
    for name in ("a b.png", "tab\t.png", "nul\0.png", ""):
        model = keyframe_model(CAMERAS[:1], np.eye(4)[None], np.zeros((0, 3)), image_names=[name])
        with pytest.raises(ColmapModelError, match="image 0: name"):
            colmap_model_files(model)
    with pytest.raises(ColmapFileError, match="whitespace"):
        ColmapTables(
            cameras=[],
            image_ids=np.array([1]),
            image_camera_ids=np.array([1]),
            image_names=["a b"],
            qvec=np.zeros((1, 4)),
            tvec=np.zeros((1, 3)),
            points2D_start=np.zeros(2, np.int64),
            xy=np.zeros((0, 2)),
            point2D_point3D_id=np.zeros(0, np.int64),
            point_ids=np.zeros(0, np.int64),
            xyz=np.zeros((0, 3)),
            rgb=np.zeros((0, 3), np.uint8),
            error=np.zeros(0),
            track_start=np.zeros(1, np.int64),
            track_image_id=np.zeros(0, np.int64),
            track_point2D_idx=np.zeros(0, np.int64),
        )


def test_writing_models_and_the_service_zip_never_loads_pycolmap() -> None:
    """pycolmap's glog handlers would take SIGTERM from the API process (module docstring)."""
    code = (
        "import sys, numpy as np\n"
        "from slam_service.geometry.camera import CameraModel\n"
        "from slam_service.io.colmap_model import colmap_model_files, keyframe_model\n"
        "from slam_service.service.engine import KeyframeMap, MapPoints\n"
        "from slam_service.service.results import colmap_zip\n"
        "cam = CameraModel(64, 48, 50.0, 50.0, 32.0, 24.0)\n"
        "m = keyframe_model([cam], np.eye(4)[None], np.ones((1, 3)), obs_image=[0], obs_point=[0],\n"
        "                   obs_uv=[[3.0, 4.0]])\n"
        "assert len(colmap_model_files(m, True)) == len(colmap_model_files(m, False)) == 5\n"
        "points = MapPoints(ids=np.array([7]), p_w=np.ones((1, 3)), colour=np.zeros((1, 3), np.uint8))\n"
        "kmap = KeyframeMap(cam, np.array([0]), np.array([5]), np.eye(4)[None], points, np.array([0]),\n"
        "                   np.array([0]), np.array([[3.0, 4.0]]))\n"
        "assert colmap_zip('s', 'rgbd', kmap)[:2] == b'PK'\n"
        "print('pycolmap' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True)
    assert out.stdout.splitlines()[-1] == "False", out.stdout
