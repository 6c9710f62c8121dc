"""Scenes the observer tests share: a textured plane rendered by the simulator, frames of encoded images."""

from __future__ import annotations

import cv2
import numpy as np

from slam_service.messages import Frame, ImageRef
from slam_service.sim.world import TexturedPlane, World, surface_texture


def plane_world(rng: np.random.Generator, centre: np.ndarray, tilt_deg: float) -> tuple[World, np.ndarray]:
    """A 12 x 9 m textured plane through ``centre`` (camera frame = world), turned by ``tilt_deg`` about
    the y axis; (world, unit normal)."""
    a = np.radians(tilt_deg)
    axis_u = np.array([np.cos(a), 0.0, np.sin(a)])
    axis_v = np.array([0.0, -1.0, 0.0])
    size = (12.0, 9.0)
    tex = surface_texture((900, 1200), rng, 0.01)
    origin = centre - 0.5 * size[0] * axis_u - 0.5 * size[1] * axis_v
    plane = TexturedPlane(origin, axis_u, axis_v, size, tex, colour_lo=np.array([0.1, 0.3, 0.2]))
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
