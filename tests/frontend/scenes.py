"""What the frontend tests share: the EuRoC calibration files, a textured plane for the simulator to
render, frames of encoded images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from slam_service.geometry.camera import CameraModel, RadTan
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
