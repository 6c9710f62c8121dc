"""What the frontend tests share: the EuRoC calibration files, a textured plane for the simulator to
render, frames of encoded images, matches of two views with known truth."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from slam_service.frontend.rectification import RectifiedStereo, stereo_rectify_from_body
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.geometry.lie import make_se3, so3_exp
from slam_service.messages import Frame, ImageRef
from slam_service.sim.world import TexturedPlane, World, surface_texture


def euroc_camera(path: Path) -> tuple[CameraModel, np.ndarray]:
    """CameraModel and T_b_c (EuRoC T_BS) of one ../shared/data/euroc_v102/camX/sensor.yaml."""
    y = yaml.safe_load(path.read_text())
    fu, fv, cu, cv = y["intrinsics"]
    w, h = y["resolution"]
    assert y["distortion_model"] == "radial-tangential"
    cam = CameraModel(w, h, fu, fv, cu, cv, distortion=RadTan(*y["distortion_coefficients"]))
    T = np.asarray(y["T_BS"]["data"], dtype=np.float64).reshape(4, 4)
    return cam, T


def euroc_pair(shared_data: Path) -> tuple[CameraModel, np.ndarray, CameraModel, np.ndarray, RectifiedStereo]:
    """EuRoC's cam0 and cam1 with their T_b_c, and the pair rectified."""
    cam0, T_b_c0 = euroc_camera(shared_data / "euroc_v102" / "cam0" / "sensor.yaml")
    cam1, T_b_c1 = euroc_camera(shared_data / "euroc_v102" / "cam1" / "sensor.yaml")
    return cam0, T_b_c0, cam1, T_b_c1, stereo_rectify_from_body(cam0, T_b_c0, cam1, T_b_c1)


def plane_world(
    rng: np.random.Generator,
    centre: np.ndarray,
    tilt_deg: float,
    colour_lo: tuple[float, float, float] = (0, 0, 0),
) -> tuple[World, np.ndarray]:
    """A 12 x 9 m textured plane through ``centre`` (camera frame = world), turned by ``tilt_deg`` about
    the y axis, its texture from ``colour_lo`` (BGR) to white; (world, unit normal)."""
    a = np.radians(tilt_deg)
    axis_u = np.array([np.cos(a), 0.0, np.sin(a)])
    axis_v = np.array([0.0, -1.0, 0.0])
    size = (12.0, 9.0)
    tex = surface_texture((900, 1200), rng, 0.01)
    origin = centre - 0.5 * size[0] * axis_u - 0.5 * size[1] * axis_v
    plane = TexturedPlane(origin, axis_u, axis_v, size, tex, colour_lo=np.asarray(colour_lo, np.float64))
    return World((plane,), np.zeros((0, 3)), np.zeros(0, np.int64)), np.cross(axis_u, axis_v)


def png(name: str, image: np.ndarray) -> ImageRef:
    ok, buf = cv2.imencode(".png", image)
    assert ok
    data = buf.tobytes()
    return ImageRef(name, lambda: data)


def frame(
    seq: int, image: np.ndarray, right: np.ndarray | None = None, depth: np.ndarray | None = None
) -> Frame:
    """A frame of PNG-encoded images, as a reader or the service hands them over."""
    return Frame(
        1_000_000 * seq,
        seq,
        png(f"image/{seq}.png", image),
        None if right is None else png(f"right/{seq}.png", right),
        None if depth is None else png(f"depth/{seq}.png", depth),
    )


def plane_depth(rays_c: np.ndarray, centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """z-depth where rays (N, 3) from the camera centre meet the plane through ``centre`` with ``normal``."""
    s = float(normal @ centre) / (rays_c @ normal)
    return np.asarray(rays_c[:, 2] * s)


# --- two views of a scene (the two-view initialisation) ---------------------------------------------------

#: the camera of the two-view scenes, distorted so that the undistortion takes part
TWO_VIEW_CAM = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, distortion=RadTan(-0.1, 0.01))
TWO_VIEW_ROT = np.array([0.03, 0.08, 0.02])


def plane_points(rng: np.random.Generator, n: int, normal: tuple[float, float, float]) -> np.ndarray:
    """n points of the plane through (0, 0, 4) with this normal, 8 x 8 m around that point."""
    nrm = np.asarray(normal) / np.linalg.norm(normal)
    e1 = np.cross(nrm, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nrm, e1)
    a = rng.uniform(-4.0, 4.0, (n, 2))
    return np.array([0.0, 0.0, 4.0]) + a[:, :1] * e1 + a[:, 1:] * e2


def two_view_matches(
    seed: int,
    planar: bool,
    *,
    noise: float,
    outliers: float = 0.2,
    n: int = 400,
    t: tuple[float, float, float] = (0.6, 0.1, 0.15),
    rot: np.ndarray = TWO_VIEW_ROT,
    normal: tuple[float, float, float] = (0.3, -0.2, -1.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Matches (uv0, uv1) in TWO_VIEW_CAM of n points seen by both views, the truth T_c1_c0, the points
    (frame 0) and the indices of the outliers (uv1 replaced by a uniform random pixel)."""
    rng = np.random.default_rng(seed)
    T = make_se3(so3_exp(rot), np.asarray(t, dtype=np.float64))
    if planar:
        X = plane_points(rng, 10 * n, normal)
    else:
        X = np.column_stack(
            [rng.uniform(-3, 3, 10 * n), rng.uniform(-2, 2, 10 * n), rng.uniform(2, 6, 10 * n)]
        )
    uv0, ok0 = TWO_VIEW_CAM.project(X)
    uv1, ok1 = TWO_VIEW_CAM.project(X @ T[:3, :3].T + T[:3, 3])
    keep = np.flatnonzero(ok0 & ok1)[:n]
    assert keep.size == n
    X, uv0, uv1 = X[keep], uv0[keep], uv1[keep]
    uv0 = uv0 + rng.normal(0.0, noise, uv0.shape)
    uv1 = uv1 + rng.normal(0.0, noise, uv1.shape)
    bad = rng.choice(n, int(outliers * n), replace=False)
    uv1[bad] = rng.uniform([0.0, 0.0], [640.0, 480.0], (bad.size, 2))
    return uv0, uv1, T, X, bad
