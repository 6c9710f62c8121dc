"""Feature detection and description, chosen by name (notes 7.1): ``harris``, ``harris-multiscale``
(ours, ``frontend/harris.py``), ``sift`` and ``orb`` (OpenCV). Spatial bucketing keeps the features
spread over the image (a PnP pose from clustered points is poorly conditioned).

Harris corners get ORB (binary) or SIFT (float) descriptors computed at the corner; their orientation is
the intensity-centroid angle of ORB, so the descriptor is rotation invariant like ORB's own.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import cv2
import numpy as np
from numpy.typing import NDArray

from slam_service.config import DetectorConfig
from slam_service.frontend.harris import Corners, harris_corners, multiscale_harris_corners

# A descriptor-distance bound is given for binary (ORB, Hamming over 256 bits) descriptors; for float (SIFT,
# L2 over descriptors of norm 512) ones it is this many times larger.
FLOAT_DISTANCE_FACTOR: Final = 4.0


class FeatureError(ValueError):
    """Invalid detector configuration or image."""


@dataclass(frozen=True)
class Features:
    """Keypoints of one image: pixels (N, 2) as (u, v), size [px] (N,), angle [deg] (N,), response (N,),
    octave (N,), and descriptors (N, 32) uint8 (binary, Hamming) or (N, 128) float32 (L2)."""

    uv: NDArray[np.float64]
    size: NDArray[np.float64]
    angle: NDArray[np.float64]
    response: NDArray[np.float64]
    octave: NDArray[np.int64]
    descriptors: NDArray

    def __len__(self) -> int:
        return int(self.uv.shape[0])

    @property
    def binary(self) -> bool:
        """True for binary (Hamming) descriptors."""
        return bool(self.descriptors.dtype == np.uint8)

    def subset(self, idx: NDArray) -> Features:
        return Features(
            self.uv[idx],
            self.size[idx],
            self.angle[idx],
            self.response[idx],
            self.octave[idx],
            self.descriptors[idx],
        )


def bucket(
    uv: NDArray, response: NDArray, width: int, height: int, cols: int, rows: int, max_total: int
) -> NDArray[np.int64]:
    """Indices of at most ``max_total`` features, the strongest of each cell of a cols x rows grid first,
    so that every textured cell contributes (round-robin by rank within its cell)."""
    n = uv.shape[0]
    if n <= max_total:
        return np.argsort(-response, kind="stable").astype(np.int64)
    cx = np.clip((uv[:, 0] + 0.5) * cols / width, 0, cols - 1).astype(np.int64)
    cy = np.clip((uv[:, 1] + 0.5) * rows / height, 0, rows - 1).astype(np.int64)
    cell = cy * cols + cx
    # rank of each feature inside its cell by response (0 = strongest)
    order = np.lexsort((-response, cell))
    sorted_cell = cell[order]
    first = np.searchsorted(sorted_cell, sorted_cell, side="left")
    rank = np.empty(n, np.int64)
    rank[order] = np.arange(n) - first
    pick = np.lexsort((-response, rank))[:max_total]
    return pick.astype(np.int64)


def _gray(image: NDArray) -> NDArray[np.uint8]:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise FeatureError(f"image must be (H, W) grey or (H, W, 3) BGR; got shape {image.shape}")
    if image.dtype != np.uint8:
        raise FeatureError(f"image must be uint8; got {image.dtype}")
    return image


def intensity_centroid_angle(image: NDArray[np.uint8], uv: NDArray, radius: int = 15) -> NDArray[np.float64]:
    """ORB's orientation: the angle [deg, 0..360) of the intensity centroid (m10, m01) of a disc around each
    point (pixels beyond the border repeat the edge).

    Row prefix sums make each of the disc's 2r+1 rows two lookups: over the row's segment
    [u - a, u + a], S0 = sum I and S1 = sum x I, so m10 = sum (S1 - u S0) and m01 = sum dy S0 (exact
    integers: the same angles as summing the disc's pixels, at a fraction of the cost)."""
    img = np.ascontiguousarray(image)
    h, w = img.shape
    u = np.rint(uv[:, 0]).astype(np.int64)
    v = np.rint(uv[:, 1]).astype(np.int64)
    # pad by replication far enough that every point's disc lies inside
    beyond = max(0, -int(u.min(initial=0)), int(u.max(initial=0)) - (w - 1))
    beyond = max(beyond, -int(v.min(initial=0)), int(v.max(initial=0)) - (h - 1))
    pad = radius + beyond
    padded = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_REPLICATE).astype(np.int32)
    width = padded.shape[1]
    # int32 sums are exact while sum x I < 2^31 (numpy's int32 cumsum is much faster than its int64 one)
    dtype = np.int32 if width * width * 255 // 2 < 2**31 - 1 else np.int64
    x = np.arange(-pad, w + pad, dtype=dtype)
    p0 = np.zeros((padded.shape[0], width + 1), dtype)
    p1 = np.zeros((padded.shape[0], width + 1), dtype)
    np.cumsum(padded, axis=1, dtype=dtype, out=p0[:, 1:])
    np.cumsum(padded * x, axis=1, dtype=dtype, out=p1[:, 1:])
    dy = np.arange(-radius, radius + 1)
    half = np.floor(np.sqrt(radius * radius - dy * dy) + 1e-9).astype(np.int64)  # the disc's half-width
    base = (v[:, None] + dy[None] + pad) * (width + 1)
    lo = base + u[:, None] - half[None] + pad
    hi = base + u[:, None] + half[None] + pad + 1
    f0, f1 = p0.ravel(), p1.ravel()
    s0 = f0[hi].astype(np.int64) - f0[lo]
    s1 = f1[hi].astype(np.int64) - f1[lo]
    m10 = (s1.sum(axis=1) - u * s0.sum(axis=1)).astype(np.float64)
    m01 = (s0 @ dy).astype(np.float64)
    return np.asarray(np.degrees(np.arctan2(m01, m10)) % 360.0, dtype=np.float64)


def _sift_levels(packed: NDArray[np.int64], scale_factor: float) -> NDArray[np.int64]:
    """SIFT's octave as a level of a ``scale_factor`` pyramid (ORB's sense of ``Features.octave``).
    OpenCV packs octave + (layer << 8) + ...: the low byte is the signed octave (-1: the upsampled one),
    octave o is a scale of 2^o, finer than the image counts as level 0."""
    octave = ((packed & 0xFF) ^ 0x80) - 0x80  # the low byte as a signed int8
    per_octave = math.log(2.0) / math.log(scale_factor)
    return np.rint(np.maximum(octave, 0) * per_octave).astype(np.int64)


def _from_keypoints(
    kps: Sequence[cv2.KeyPoint],
    desc: NDArray | None,
    dim: int,
    dtype: type,
    *,
    sift_scale: float | None = None,
) -> Features:
    if not kps or desc is None:
        return Features(
            np.zeros((0, 2)),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0, np.int64),
            np.zeros((0, dim), dtype),
        )
    uv = np.array([k.pt for k in kps], np.float64)
    size = np.array([k.size for k in kps], np.float64)
    angle = np.array([k.angle for k in kps], np.float64)
    response = np.array([k.response for k in kps], np.float64)
    packed = np.array([k.octave for k in kps], np.int64)
    octave = (
        _sift_levels(packed, sift_scale)
        if sift_scale is not None
        else np.where(packed >= 0, packed & 0xFF, 0)
    )
    return Features(uv, size, angle, response, octave, np.ascontiguousarray(desc))


class FeatureDetector:
    """Detects and describes features in uint8 images according to a :class:`DetectorConfig`."""

    def __init__(self, config: DetectorConfig | None = None) -> None:
        self.config = config or DetectorConfig()
        c = self.config
        if c.max_features < 1:
            raise FeatureError(f"max_features must be >= 1; got {c.max_features}")
        if c.grid_cols < 1 or c.grid_rows < 1:
            raise FeatureError(f"grid must be at least 1x1; got {c.grid_cols}x{c.grid_rows}")
        # Detect more than needed, then bucket down to max_features.
        oversample = 2
        self._orb = cv2.ORB.create(
            nfeatures=c.max_features * oversample,
            scaleFactor=c.orb_scale_factor,
            nlevels=c.orb_levels,
            fastThreshold=c.orb_fast_threshold,
        )
        self._orb_describer = cv2.ORB.create()
        self._sift = cv2.SIFT.create(nfeatures=c.max_features * oversample) if c.name == "sift" else None
        self._sift_describer = cv2.SIFT.create() if c.descriptor == "sift" else None

    def detect(self, image: NDArray) -> Features:
        """Detect, bucket and describe; deterministic for the same image."""
        img = _gray(image)
        c = self.config
        if c.name == "orb":
            kps, desc = self._orb.detectAndCompute(img, None)
            feats = _from_keypoints(kps, desc, 32, np.uint8)
        elif c.name == "sift":
            assert self._sift is not None
            kps, desc = self._sift.detectAndCompute(img, None)
            feats = _from_keypoints(kps, desc, 128, np.float32, sift_scale=c.orb_scale_factor)
        elif c.name in ("harris", "harris-multiscale"):
            # Bucket the corners first and describe only those kept: describing is the costly part.
            return self._describe_corners(img, self._bucketed(img, self._harris(img)))
        else:
            raise FeatureError(f"unknown detector {c.name!r}; use harris, harris-multiscale, sift or orb")
        h, w = img.shape
        keep = bucket(feats.uv, feats.response, w, h, c.grid_cols, c.grid_rows, c.max_features)
        return feats.subset(keep)

    def _bucketed(self, img: NDArray[np.uint8], corners: Corners) -> Corners:
        """The corners the descriptor can be computed at (ORB drops those within its edge threshold of
        the border, as ``KeyPointsFilter::runByImageBorder``), bucketed to ``max_features``."""
        c = self.config
        h, w = img.shape
        uv = corners.uv
        if c.descriptor == "orb":
            e = float(self._orb_describer.getEdgeThreshold())
            inside = (uv[:, 0] >= e) & (uv[:, 0] < w - e) & (uv[:, 1] >= e) & (uv[:, 1] < h - e)
            idx = np.flatnonzero(inside)
            uv, resp, scale = uv[idx], corners.response[idx], corners.scale[idx]
        else:
            resp, scale = corners.response, corners.scale
        keep = bucket(uv, resp, w, h, c.grid_cols, c.grid_rows, c.max_features)
        return Corners(uv[keep], resp[keep], scale[keep])

    def _harris(self, img: NDArray[np.uint8]) -> Corners:
        c = self.config
        n = c.max_features * 3
        if c.name == "harris":
            return harris_corners(
                img, k=c.harris_k, relative_threshold=c.harris_threshold, max_corners=n, border=16
            )
        return multiscale_harris_corners(
            img, k=c.harris_k, relative_threshold=c.harris_threshold, max_corners=n, border=16
        )

    def _describe_corners(self, img: NDArray[np.uint8], corners: Corners) -> Features:
        c = self.config
        angle = intensity_centroid_angle(img, corners.uv)
        # ORB's patch is 31 px at sigma_D = 1; larger Harris scales get proportionally larger patches.
        size = 31.0 * corners.scale
        # Python floats first (tolist): building KeyPoints from numpy scalars costs 3x as much
        rows = zip(
            corners.uv[:, 0].tolist(),
            corners.uv[:, 1].tolist(),
            size.tolist(),
            angle.tolist(),
            corners.response.tolist(),
            strict=True,
        )
        kps = [cv2.KeyPoint(u, v, s, a, r, 0, i) for i, (u, v, s, a, r) in enumerate(rows)]
        describer = self._sift_describer if c.descriptor == "sift" else self._orb_describer
        if describer is None:
            raise FeatureError(f"unknown descriptor {c.descriptor!r}; use orb or sift")
        kept, desc = describer.compute(img, kps)
        if not kept or desc is None:
            sift = c.descriptor == "sift"
            return _from_keypoints([], None, 128 if sift else 32, np.float32 if sift else np.uint8)
        idx = np.array([k.class_id for k in kept], np.int64)  # OpenCV drops points near the border
        return Features(
            corners.uv[idx],
            size[idx],
            angle[idx],
            corners.response[idx],
            np.zeros(len(idx), np.int64),
            np.ascontiguousarray(desc),
        )
