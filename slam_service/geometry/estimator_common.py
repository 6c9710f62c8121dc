"""What the PnP and essential-matrix estimators (``geometry/pnp.py``, ``geometry/essential.py``) share:
their error, the checks of their inputs and options, and the conversions to pycolmap's and OpenCV's
conventions (DESIGN.md "Conventions": OpenCV and pycolmap return T_c_w, inverted only in
``cam_from_world_to_T_w_c``).

Pixel conventions: ours (and OpenCV's) put (0, 0) at the centre of the top-left pixel; COLMAP puts
(0.5, 0.5) there, so pixels and principal points gain +0.5 on the way into pycolmap
(``to_pycolmap_camera``, ``to_colmap_pixels``).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Literal

import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.geometry.lie import se3_inverse

FloatArray = NDArray[np.float64]
Method = Literal["pycolmap", "opencv"]


class EstimatorError(ValueError):
    """Invalid inputs or options of a PnP / essential-matrix estimator."""


def cam_from_world_to_T_w_c(cam_from_world: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(T_w_c, T_c_w) of a camera-from-world pose (3x4 or 4x4 T_c_w, as pycolmap's
    ``Rigid3d.matrix()`` or OpenCV's [R(rvec) | tvec]). The one place where T_c_w is inverted."""
    M = np.asarray(cam_from_world, dtype=np.float64)
    if M.shape not in ((3, 4), (4, 4)):
        raise EstimatorError(f"cam_from_world must be 3x4 or 4x4, got shape {M.shape}")
    T_c_w = np.eye(4)
    T_c_w[:3, :] = M[:3, :]
    return se3_inverse(T_c_w), T_c_w


# --- cameras and points ---------------------------------------------------------------------------------


def to_pycolmap_camera(camera: CameraModel) -> pycolmap.Camera:
    """pycolmap.Camera of our model: PINHOLE, OPENCV (k1, k2, p1, p2), FULL_OPENCV (with k3) or
    OPENCV_FISHEYE; the principal point gains +0.5 (COLMAP's pixel convention). No skew in COLMAP."""
    if camera.skew != 0.0:
        raise EstimatorError(f"COLMAP camera models have no skew: cannot convert skew={camera.skew}")
    c = camera
    base = [c.fu, c.fv, c.cu + 0.5, c.cv + 0.5]
    d = c.distortion
    if d is None:
        model, params = "PINHOLE", base
    elif isinstance(d, RadTan):
        if d.k3 == 0.0:
            model, params = "OPENCV", [*base, d.k1, d.k2, d.p1, d.p2]
        else:
            model, params = "FULL_OPENCV", [*base, d.k1, d.k2, d.p1, d.p2, d.k3, 0.0, 0.0, 0.0]
    else:
        model, params = "OPENCV_FISHEYE", [*base, d.k1, d.k2, d.k3, d.k4]
    return pycolmap.Camera(model=model, width=c.width, height=c.height, params=params)


def to_colmap_pixels(pixels: FloatArray) -> FloatArray:
    """Our pixels in COLMAP's convention (+0.5), contiguous as pycolmap needs them."""
    return np.ascontiguousarray(pixels + 0.5)


def pinhole_part(camera: CameraModel) -> CameraModel:
    """The camera without its distortion (where undistorted pixels live)."""
    return replace(camera, distortion=None)


# --- inputs ---------------------------------------------------------------------------------------------


def check_ransac_options(threshold_px: float, confidence: float, max_iterations: int, method: str) -> None:
    """Raise EstimatorError unless the RANSAC options are usable."""
    if not (math.isfinite(threshold_px) and threshold_px > 0.0):
        raise EstimatorError(f"threshold_px must be finite and > 0, got {threshold_px}")
    if not 0.0 < confidence < 1.0:
        raise EstimatorError(f"confidence must be in (0, 1), got {confidence}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise EstimatorError(f"max_iterations must be an int >= 1, got {max_iterations!r}")
    if method not in ("pycolmap", "opencv"):
        raise EstimatorError(f"method must be 'pycolmap' or 'opencv', got {method!r}")


def as_points(a: ArrayLike, dim: int, name: str) -> FloatArray:
    """``a`` as an (n, dim) float array, or EstimatorError naming it."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise EstimatorError(f"{name} must have shape (n, {dim}), got {arr.shape}")
    return arr


def observations_as_pixels(
    points2d: ArrayLike, camera: CameraModel, normalised: bool, name: str
) -> tuple[FloatArray, CameraModel]:
    """Pixels and the camera they belong to: normalised (undistorted) coordinates become pixels of the
    camera's pinhole part, so thresholds stay in pixels."""
    x = as_points(points2d, 2, name)
    if not normalised:
        return x, camera
    pin = pinhole_part(camera)
    pixels = np.column_stack([pin.fu * x[:, 0] + pin.skew * x[:, 1] + pin.cu, pin.fv * x[:, 1] + pin.cv])
    return pixels, pin
