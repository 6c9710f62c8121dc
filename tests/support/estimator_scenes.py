"""Synthetic scenes of the estimator tests (tests/geometry/test_pnp.py, test_essential.py,
test_estimator_common.py): test cameras, poses, 3D-2D correspondences with outliers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from tests.support.cameras import EUROC_CAM0

CAMERAS = {
    "pinhole": CameraModel(640, 480, 500.0, 505.0, 319.5, 239.5),
    "euroc": EUROC_CAM0,
    "radtan-k3": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0, distortion=RadTan(-0.2, 0.05, 1e-3, -1e-3, 0.01)),
    "fisheye": CameraModel(
        512, 512, 190.97847715, 190.97330705, 254.93170606, 256.89744290,
        distortion=Equidistant(0.0034823894, 0.0007150348, -0.0020532361, 0.0002029367),
    ),
}  # fmt: skip


def rotation_error(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(Rotation.from_matrix(R1.T @ R2).magnitude())


def random_T_w_c(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def pnp_scene(
    cam: CameraModel, rng: np.random.Generator, n: int = 300, outlier_ratio: float = 0.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(T_w_c, points_w, pixels, is_inlier): points seen inside the image, outliers >= 20 px off."""
    T_w_c = random_T_w_c(rng)
    rays, ok = cam.unproject(
        np.column_stack([rng.uniform(0, cam.width - 1, 3 * n), rng.uniform(0, cam.height - 1, 3 * n)])
    )
    rays = rays[ok][:n]
    p_c = rays * rng.uniform(2.0, 10.0, (n, 1))
    points_w = p_c @ T_w_c[:3, :3].T + T_w_c[:3, 3]
    pixels, valid = cam.project(p_c)
    assert valid.all()
    is_in = rng.uniform(size=n) >= outlier_ratio
    angle = rng.uniform(-np.pi, np.pi, n)
    offset = rng.uniform(20.0, 80.0, n)[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    pixels = np.where(is_in[:, None], pixels, pixels + offset)
    return T_w_c, points_w, pixels, is_in
