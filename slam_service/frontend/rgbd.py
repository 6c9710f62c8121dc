"""RGB-D initialisation pieces: robust depth of keypoints from a depth image, the virtual stereo
measurement of ORB-SLAM and back-projection to camera-frame points (notes 2.2 un-projection).

Depth images are 16-bit (TUM RGB-D, 7-Scenes: value = depth x ``depth_scale``, camera.yaml) or float
metres (the simulator's ``RenderedView.depth``, ``depth_scale = 1``); raw values listed in
``depth_invalid`` (camera.yaml), zero, negative and non-finite values carry no depth. Depth is the
z-depth along the optical axis (not the range along the ray).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.config import RgbdConfig
from slam_service.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class RgbdError(ValueError):
    """Bad depth image, options or keypoint arrays (the message names the field)."""


@dataclass(frozen=True)
class DepthOptions:
    """How keypoint depth is read: the sensor's units, its range, the virtual baseline, and how the
    neighbourhood of a keypoint is read (``reading``, a ``config.RgbdConfig``). Defaults: 7-Scenes'
    camera.yaml and ORB-SLAM's TUM settings; a run sets every field (``observe_rgbd``).

    depth_scale: raw depth value per metre (camera.yaml ``depth_scale``; 1 for float metres).
    depth_invalid: raw values that mean "no measurement" (camera.yaml ``depth_invalid``).
    min_depth / max_depth: accepted range [m] (the sensor's working range).
    virtual_baseline: b [m] of the virtual stereo measurement u_right = u - fu b / d (ORB-SLAM's TUM
        files use bf = 40 at fu ~ 500-520, b ~ 0.08 m).
    """

    depth_scale: float = 1000.0
    depth_invalid: tuple[float, ...] = (0.0, 65535.0)
    min_depth: float = 0.1
    max_depth: float = 10.0
    virtual_baseline: float = 0.08
    reading: RgbdConfig = field(default_factory=RgbdConfig)

    def __post_init__(self) -> None:
        checks: list[tuple[str, bool]] = [
            ("depth_scale must be finite and > 0", math.isfinite(self.depth_scale) and self.depth_scale > 0),
            ("min_depth must be >= 0", self.min_depth >= 0.0),
            ("max_depth must be > min_depth", self.max_depth > self.min_depth),
            (
                "virtual_baseline must be finite and > 0",
                math.isfinite(self.virtual_baseline) and self.virtual_baseline > 0,
            ),
        ]
        for message, ok in checks:
            if not ok:
                raise RgbdError(f"DepthOptions: {message}")
        object.__setattr__(self, "depth_invalid", tuple(float(x) for x in self.depth_invalid))


def _uv(uv: ArrayLike) -> FloatArray:
    arr = np.asarray(uv, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise RgbdError(f"uv must have shape (..., 2), got {arr.shape}")
    return arr


def valid_depth_mask(raw: NDArray, options: DepthOptions) -> BoolArray:
    """True where a raw depth value is a measurement (finite, > 0, not one of ``depth_invalid``)."""
    r = np.asarray(raw)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(r) & (r > 0)
    if options.depth_invalid:
        ok &= ~np.isin(r.astype(np.float64), np.asarray(options.depth_invalid, dtype=np.float64))
    return np.asarray(ok, dtype=np.bool_)


def lookup_depth(depth_image: NDArray, uv: ArrayLike, options: DepthOptions | None = None) -> FloatArray:
    """Depth [m] (...,) of keypoints uv (..., 2): the median of the valid depths in the window around
    the nearest pixel (``reading``); NaN when fewer than ``min_valid`` are valid, when they straddle a discontinuity
    (relative spread over ``max_relative_spread``), when the median is out of range or the keypoint is
    outside the image. Window pixels outside the image count as invalid."""
    opt = options or DepthOptions()
    img = np.asarray(depth_image)
    if img.ndim != 2 or img.size == 0:
        raise RgbdError(f"depth image must be 2-D (H, W), got shape {img.shape}")
    if img.dtype.kind not in "uif":
        raise RgbdError(f"depth image must be integer or float, got {img.dtype}")
    p = _uv(uv)
    shape = p.shape[:-1]
    flat = p.reshape(-1, 2)
    h, w = img.shape
    with np.errstate(invalid="ignore"):
        inside = (flat[:, 0] >= -0.5) & (flat[:, 0] < w - 0.5) & (flat[:, 1] >= -0.5) & (flat[:, 1] < h - 0.5)
    u = np.where(inside, np.rint(np.where(inside, flat[:, 0], 0.0)), 0).astype(np.int64)
    v = np.where(inside, np.rint(np.where(inside, flat[:, 1], 0.0)), 0).astype(np.int64)
    r = opt.reading.window // 2
    d = np.arange(-r, r + 1)
    uu = u[:, None, None] + d[None, None, :]
    vv = v[:, None, None] + d[None, :, None]
    in_img = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    raw = img[np.clip(vv, 0, h - 1), np.clip(uu, 0, w - 1)].reshape(len(flat), -1)
    ok = valid_depth_mask(raw, opt) & in_img.reshape(len(flat), -1)
    z = np.where(ok, raw.astype(np.float64) / opt.depth_scale, np.nan)
    count = ok.sum(axis=1)
    enough = inside & (count >= opt.reading.min_valid)
    out = np.full(len(flat), np.nan)
    if enough.any():
        zs = z[enough]
        med = np.nanmedian(zs, axis=1)
        spread = np.nanmax(zs, axis=1) - np.nanmin(zs, axis=1)
        good = (
            (spread <= opt.reading.max_relative_spread * med)
            & (med >= opt.min_depth)
            & (med <= opt.max_depth)
        )
        out[np.flatnonzero(enough)[good]] = med[good]
    return out.reshape(shape)


def virtual_u_right(uv: ArrayLike, depth: ArrayLike, fu: float, baseline: float = 0.08) -> FloatArray:
    """ORB-SLAM's virtual stereo coordinate u_right = u - fu b / d (...,): the pixel of the point in a
    virtual rectified right camera at +b along x; NaN where d is not a positive depth."""
    p = _uv(uv)
    z = np.asarray(depth, dtype=np.float64)
    if not (math.isfinite(fu) and fu > 0.0 and math.isfinite(baseline) and baseline > 0.0):
        raise RgbdError(f"virtual_u_right: fu and baseline must be > 0, got fu={fu}, baseline={baseline}")
    with np.errstate(divide="ignore", invalid="ignore"):
        out = p[..., 0] - fu * baseline / z
    return np.asarray(np.where(z > 0.0, out, np.nan), dtype=np.float64)


def backproject(camera: CameraModel, uv: ArrayLike, depth: ArrayLike) -> tuple[FloatArray, BoolArray]:
    """Camera-frame points (..., 3) of pixels uv (..., 2) at z-depth d (...,): the unit ray of
    ``camera.unproject`` (distortion included, notes 2.2) scaled so that z = d; (points, valid) with NaN
    points where the depth is missing or the pixel does not unproject."""
    p = _uv(uv)
    z = np.asarray(depth, dtype=np.float64)
    if z.shape != p.shape[:-1]:
        raise RgbdError(f"depth shape {z.shape} does not match uv shape {p.shape} (..., 2)")
    rays, ok = camera.unproject(p)
    with np.errstate(invalid="ignore", divide="ignore"):
        valid = ok & np.isfinite(z) & (z > 0.0) & (rays[..., 2] > 0.0)
        pts = rays * (z / rays[..., 2])[..., None]
    return np.where(valid[..., None], pts, np.nan), np.asarray(valid, dtype=np.bool_)


@dataclass(frozen=True)
class RgbdMeasurements:
    """Per keypoint: depth [m], the pixel in the camera's distortion-free pinhole image ``uv_pinhole``
    (= uv without distortion), its virtual stereo u_right [px] and the camera-frame point (NaN where
    invalid). The backend's stereo factor works on (uv_pinhole, u_right) (messages.Rig)."""

    depth: FloatArray
    uv_pinhole: FloatArray
    u_right: FloatArray
    points_c: FloatArray
    valid: BoolArray


def rgbd_measurements(
    depth_image: NDArray, uv: ArrayLike, camera: CameraModel, options: DepthOptions | None = None
) -> RgbdMeasurements:
    """Everything the RGB-D frontend needs of its keypoints: ``lookup_depth``, ``backproject`` and
    ``virtual_u_right`` (``options.virtual_baseline``) of the point's pinhole pixel (ORB-SLAM uses the
    undistorted keypoint, as the stereo factor is distortion-free)."""
    opt = options or DepthOptions()
    img = np.asarray(depth_image)
    if img.ndim == 2 and img.shape != (camera.height, camera.width):
        raise RgbdError(
            f"depth image is {img.shape[0]}x{img.shape[1]} but the camera is {camera.height}x{camera.width}"
        )
    p = _uv(uv)
    z = lookup_depth(img, p, opt)
    pts, valid = backproject(camera, p, z)
    with np.errstate(invalid="ignore"):
        x, y = pts[..., 0] / pts[..., 2], pts[..., 1] / pts[..., 2]
    uv_pin = np.stack([camera.fu * x + camera.skew * y + camera.cu, camera.fv * y + camera.cv], axis=-1)
    if camera.distortion is None:
        uv_pin = np.where(valid[..., None], p, np.nan)  # exact: no round trip through the ray
    u_r = virtual_u_right(uv_pin, np.where(valid, z, np.nan), camera.fu, opt.virtual_baseline)
    return RgbdMeasurements(np.where(valid, z, np.nan), uv_pin, u_r, pts, valid)
