"""Simulated point observations of the world's landmarks, with ground truth.

A landmark is observed by a camera at ``T_w_c`` when it projects into the image (``CameraModel.project``
valid: in front, inside the distortion's valid region and the image; notes 2.1, errata 5), lies within
``max_range`` and, with ``occlusion``, no plane of the world is hit before it along the viewing ray.
The measurement is the true pixel plus N(0, sigma_px^2 I); each observation is, independently with
probability ``outlier_fraction``, replaced by an outlier: a pixel uniform over the image, at least
``outlier_min_px`` from the true one. These records feed frontend/backend tests that need known data
association and noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse, transform_points
from slam_service.sim.render import PackedWorld, Scene, cast_rays
from slam_service.sim.world import World

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_MAX_REDRAWS = 1000


class ObservationError(ValueError):
    """Bad observation-model parameters or inputs (the message names the field)."""


@dataclass(frozen=True)
class ObservationModel:
    """Noise and visibility of simulated point observations (see the module docstring)."""

    sigma_px: float = 1.0  # standard deviation of the pixel noise per axis [px]
    outlier_fraction: float = 0.0  # probability that an observation is an outlier
    outlier_min_px: float = 10.0  # an outlier is at least this far from the true pixel [px]
    max_range: float = math.inf  # [m] along the ray
    occlusion: bool = True  # test the viewing ray against the world's planes
    occlusion_tol: float = 1e-3  # [m] a hit closer than this to the landmark does not occlude it

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma_px) and self.sigma_px >= 0.0):
            raise ObservationError(f"ObservationModel.sigma_px must be >= 0, got {self.sigma_px}")
        if not 0.0 <= self.outlier_fraction <= 1.0:
            raise ObservationError(
                f"ObservationModel.outlier_fraction must be in [0, 1], got {self.outlier_fraction}"
            )
        if not (math.isfinite(self.outlier_min_px) and self.outlier_min_px >= 0.0):
            raise ObservationError(f"ObservationModel.outlier_min_px must be >= 0, got {self.outlier_min_px}")
        if not self.max_range > 0.0:
            raise ObservationError(f"ObservationModel.max_range must be > 0 m, got {self.max_range}")
        if not (math.isfinite(self.occlusion_tol) and self.occlusion_tol >= 0.0):
            raise ObservationError(f"ObservationModel.occlusion_tol must be >= 0 m, got {self.occlusion_tol}")


@dataclass(frozen=True)
class PointObservations:
    """The observations of one camera frame: K landmarks seen at ``t_ns`` from ``T_w_c``.

    pixels: measured (noisy or outlier) pixels (K, 2); pixels_true: exact projections (K, 2);
    points_w: the landmarks (K, 3); depth: their z in the camera frame (K,) [m];
    is_outlier: (K,) ground-truth outlier flags.
    """

    t_ns: int
    T_w_c: FloatArray
    landmark_ids: IntArray
    pixels: FloatArray
    pixels_true: FloatArray
    points_w: FloatArray
    depth: FloatArray
    is_outlier: BoolArray
    sigma_px: float

    def __len__(self) -> int:
        return int(self.landmark_ids.shape[0])

    @property
    def inliers(self) -> BoolArray:
        return np.asarray(~self.is_outlier)


def visible_landmarks(
    camera: CameraModel,
    T_w_c: ArrayLike,
    points_w: ArrayLike,
    model: ObservationModel,
    world: Scene | None = None,
) -> tuple[BoolArray, FloatArray, FloatArray]:
    """(visible (N,), true pixels (N, 2), camera-frame points (N, 3)) of world points (N, 3)."""
    T = np.asarray(T_w_c, dtype=np.float64)
    if T.shape != (4, 4):
        raise ObservationError(f"T_w_c must be a 4x4 pose, got shape {T.shape}")
    P = np.asarray(points_w, dtype=np.float64).reshape(-1, 3)
    p_c = transform_points(se3_inverse(T), P)
    pixels, valid = camera.project(p_c)
    rng_ = np.linalg.norm(p_c, axis=1)
    vis = np.asarray(valid & (rng_ <= model.max_range), dtype=bool)
    if model.occlusion and world is not None and np.any(vis):
        idx = np.flatnonzero(vis)
        dirs = P[idx] - T[:3, 3]
        t_hit, _ = cast_rays(world, T[:3, 3], dirs)
        # The renderer's intersection runs in float32: allow its rounding on top of the tolerance.
        tol = model.occlusion_tol + 1e-6 * rng_[idx]
        vis[idx[t_hit < rng_[idx] - tol]] = False
    return vis, pixels, p_c


def observe_landmarks(
    camera: CameraModel,
    T_w_c: ArrayLike,
    world: World,
    model: ObservationModel,
    rng: np.random.Generator,
    t_ns: int = 0,
    packed: PackedWorld | None = None,
) -> PointObservations:
    """Observe the world's landmarks from one camera pose (module docstring). ``packed`` (geometry of
    the same world) saves re-packing the planes on every call."""
    T = np.asarray(T_w_c, dtype=np.float64)
    geometry: Scene = packed if packed is not None else world
    vis, px_all, p_c = visible_landmarks(camera, T, world.landmarks, model, geometry)
    idx = np.flatnonzero(vis)
    true_px = px_all[idx]
    k = idx.size
    noisy = true_px + model.sigma_px * rng.standard_normal((k, 2))
    outlier = rng.random(k) < model.outlier_fraction
    if np.any(outlier):
        noisy[outlier] = _draw_outliers(camera, true_px[outlier], model.outlier_min_px, rng)
    return PointObservations(
        t_ns=int(t_ns),
        T_w_c=T.copy(),
        landmark_ids=world.landmark_ids[idx].copy(),
        pixels=noisy,
        pixels_true=true_px,
        points_w=world.landmarks[idx].copy(),
        depth=p_c[idx, 2].copy(),
        is_outlier=np.asarray(outlier, dtype=bool),
        sigma_px=float(model.sigma_px),
    )


def _draw_outliers(
    camera: CameraModel, true_px: FloatArray, min_px: float, rng: np.random.Generator
) -> FloatArray:
    """Uniform pixels over the image, redrawn where closer than ``min_px`` to the true pixel."""
    W, H = camera.width, camera.height
    if min_px >= math.hypot(W, H):
        raise ObservationError(f"outlier_min_px {min_px} does not fit in a {W}x{H} image")
    out = np.empty_like(true_px)
    todo = np.arange(true_px.shape[0])
    for _ in range(_MAX_REDRAWS):
        if todo.size == 0:
            return out
        cand = rng.random((todo.size, 2)) * np.array([W, H]) - 0.5
        good = np.linalg.norm(cand - true_px[todo], axis=1) >= min_px
        out[todo[good]] = cand[good]
        todo = todo[~good]
    raise ObservationError(
        f"could not draw outliers at least {min_px} px from the true pixel in a {W}x{H} image"
    )


def observe_trajectory(
    camera: CameraModel,
    T_w_c: ArrayLike,
    t_ns: ArrayLike,
    world: World,
    model: ObservationModel,
    rng: np.random.Generator,
) -> list[PointObservations]:
    """``observe_landmarks`` at every pose of (N, 4, 4) ``T_w_c`` with timestamps (N,)."""
    T = np.asarray(T_w_c, dtype=np.float64)
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] != t.shape[0]:
        raise ObservationError(f"T_w_c must be (N, 4, 4) with N timestamps, got {T.shape} and {t.shape}")
    packed = PackedWorld(world, textures=False) if model.occlusion else None
    return [observe_landmarks(camera, T[i], world, model, rng, int(t[i]), packed) for i in range(T.shape[0])]
