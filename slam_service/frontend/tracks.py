"""The monocular tracker's track set: the feature points KLT follows from frame to frame (notes 7.1,
7.3), where each track should be in the next frame, and where new candidate tracks start.

A track is a *landmark track* (its landmark is in the map) or a *candidate track* (started at a
keyframe's feature, no landmark yet; ``frontend/candidates.py`` triangulates it). The set is a
:class:`Tracks` record of parallel arrays, one row a track; the tracker replaces it each frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from slam_service.frontend.features import Features
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class Tracks:
    """Points followed from frame to frame (one row each): pixel in the last frame, landmark id (-1 for a
    candidate), and for candidates the keyframe they started at, their pixel there and descriptor; ``uid``
    names a track for its whole life (a keyframe's candidate observations refer to it)."""

    uv: FloatArray
    lm: IntArray
    kf0: IntArray
    uv0: FloatArray
    desc: NDArray
    uid: IntArray

    @staticmethod
    def empty(dim: int, dtype: type) -> Tracks:
        z = np.zeros(0, np.int64)
        return Tracks(np.zeros((0, 2)), z, z.copy(), np.zeros((0, 2)), np.zeros((0, dim), dtype), z.copy())

    def __len__(self) -> int:
        return int(self.lm.shape[0])

    def take(self, idx: NDArray) -> Tracks:
        return Tracks(self.uv[idx], self.lm[idx], self.kf0[idx], self.uv0[idx], self.desc[idx], self.uid[idx])

    def concat(self, other: Tracks) -> Tracks:
        return Tracks(
            np.concatenate([self.uv, other.uv]),
            np.concatenate([self.lm, other.lm]),
            np.concatenate([self.kf0, other.kf0]),
            np.concatenate([self.uv0, other.uv0]),
            np.concatenate([self.desc, other.desc]),
            np.concatenate([self.uid, other.uid]),
        )

    def append(
        self, uv: FloatArray, lm: NDArray, kf0: NDArray, uv0: FloatArray, desc: NDArray, first_uid: int
    ) -> Tracks:
        """These tracks and new ones after them, numbered ``first_uid``, ``first_uid + 1``, ..."""
        n = len(uv)
        uid = np.arange(first_uid, first_uid + n, dtype=np.int64)
        new = Tracks(
            np.asarray(uv, np.float64).reshape(-1, 2), np.asarray(lm, np.int64), np.asarray(kf0, np.int64),
            np.asarray(uv0, np.float64).reshape(-1, 2), np.asarray(desc), uid,
        )  # fmt: skip
        return self.concat(new)


def features_at(
    features: Features, uv: FloatArray, radius_px: float, tree: cKDTree | None = None
) -> IntArray:
    """Index of the detected feature within ``radius_px`` of each pixel, -1 where none (``tree``: a
    KD-tree of ``features.uv`` when the caller has one)."""
    if len(uv) == 0 or len(features) == 0:
        return np.full(len(uv), -1, np.int64)
    d, i = (tree or cKDTree(features.uv)).query(uv, distance_upper_bound=radius_px)
    return np.where(np.isfinite(d), i, -1).astype(np.int64)


def free_features(features: Features, tracks: Tracks, spacing_px: float, room: int) -> IntArray:
    """At most ``room`` features farther than ``spacing_px`` from every track and from each other, greedy
    in feature order (features come strongest-per-cell first: the stronger of two close ones wins and
    the new candidates stay spread)."""
    free = np.ones(len(features), bool)
    if len(tracks):
        d, _ = cKDTree(tracks.uv).query(features.uv, distance_upper_bound=spacing_px)
        free = ~np.isfinite(d)
    idx = np.flatnonzero(free)
    # thin the free features among themselves too
    keep: list[int] = []
    if len(idx):
        pts = features.uv[idx]
        pairs = cKDTree(pts).query_pairs(spacing_px, output_type="ndarray")
        taken = np.zeros(len(idx), bool)
        blocked = np.zeros(len(idx), bool)
        nbrs: dict[int, list[int]] = {}
        for a, b in pairs.tolist():
            nbrs.setdefault(a, []).append(b)
            nbrs.setdefault(b, []).append(a)
        count = 0
        for i in range(len(idx)):
            if blocked[i]:
                continue
            taken[i] = True
            count += 1
            for j in nbrs.get(i, ()):
                blocked[j] = True
            if count >= room:
                break
        keep = np.flatnonzero(taken).tolist()
    return idx[np.asarray(keep, np.int64)]


def predict_pixels(
    tracks: Tracks,
    p_w_map: FloatArray,
    camera: CameraModel,
    median_depth: float,
    T_w_prev: FloatArray,
    T_w_pred: FloatArray,
) -> FloatArray:
    """Where the tracks should be in the new frame (KLT starts there, which keeps fast forward motion
    within the pyramid's reach): landmarks (rows of ``p_w_map``) projected with the predicted pose,
    candidates moved as points at the scene's median depth in the previous frame; elsewhere their last
    pixel."""
    guess = tracks.uv.copy()
    if len(tracks) == 0:
        return guess
    p_w = np.empty((len(tracks), 3))
    lm = tracks.lm >= 0
    p_w[lm] = p_w_map[tracks.lm[lm]]
    rays, ok = camera.unproject(tracks.uv[~lm])
    with np.errstate(divide="ignore", invalid="ignore"):
        p_prev = rays * (median_depth / rays[:, 2:3])
    p_w[~lm] = p_prev @ T_w_prev[:3, :3].T + T_w_prev[:3, 3]
    T_c_w = se3_inverse(T_w_pred)
    uv, valid = camera.project(p_w @ T_c_w[:3, :3].T + T_c_w[:3, 3])
    cand_ok = np.ones(len(tracks), bool)
    cand_ok[~lm] = ok & (rays[:, 2] > 0)
    valid = valid & cand_ok & np.all(np.isfinite(uv), axis=1)
    guess[valid] = uv[valid]
    return guess


def median_depth(p_w: FloatArray, T_w_c: FloatArray) -> float | None:
    """Median depth of the points in front of camera ``T_w_c`` (the candidates' depth for the next
    prediction); None when none is."""
    if len(p_w) == 0:
        return None
    T_c_w = se3_inverse(T_w_c)
    z = (p_w @ T_c_w[:3, :3].T + T_c_w[:3, 3])[:, 2]
    z = z[z > 0]
    if len(z):
        return float(np.median(z))
    return None
