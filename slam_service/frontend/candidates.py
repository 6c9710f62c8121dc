"""Candidate tracks becoming landmarks (notes 7.3, reconstructing the 3D map): each frame a candidate
must stay on the epipolar line of its first keyframe's ray; at a keyframe, candidates whose rays differ
by ``MonoConfig.min_parallax_deg`` are triangulated (DLT + refinement in ``geometry/triangulation.py``,
checked for parallax, cheirality and reprojection error).

A new landmark is observed by its first keyframe, by the new one, and by every keyframe in between that
its track passed, so the backend gets all of its rays (it admits a mono landmark once two of them
differ by >= 1 deg).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from slam_service.frontend.features import Features
from slam_service.frontend.local_map import KeyframeRecord, LocalMap
from slam_service.frontend.tracks import Tracks, features_at
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse
from slam_service.geometry.triangulation import TriangulationStatus, triangulate

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
# a keyframe's observations of new landmarks: (kf_id, landmark ids, uv, u_right) as KeyframeMsg holds them
EarlierObservation = tuple[int, IntArray, FloatArray, FloatArray]


@dataclass(frozen=True)
class NewLandmarks:
    """The landmarks triangulated at a keyframe: ids, pixels in that keyframe, positions, and their
    observations in the earlier keyframes the tracks passed."""

    ids: IntArray
    uv: FloatArray
    p_w: FloatArray
    earlier: tuple[EarlierObservation, ...]

    @staticmethod
    def none() -> NewLandmarks:
        return NewLandmarks(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)), ())


def _skew(t: FloatArray) -> FloatArray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def check_candidates(
    tracks: Tracks,
    T_w_c: FloatArray,
    keyframes: dict[int, KeyframeRecord],
    camera: CameraModel,
    threshold_px: float,
) -> Tracks:
    """The tracks without the candidates whose pixel left the epipolar line of their first keyframe's ray
    by ``threshold_px`` or more (a KLT drift or a track that slid onto another point), nor those whose
    first keyframe is gone."""
    cand = np.flatnonzero(tracks.lm < 0)
    if len(cand) == 0:
        return tracks
    known = np.array([int(k) in keyframes for k in tracks.kf0[cand].tolist()], bool)
    bad = np.zeros(len(tracks), bool)
    bad[cand[~known]] = True
    cand = cand[known]
    T_c1_w = se3_inverse(T_w_c)
    thr = threshold_px / camera.fu
    for k0 in np.unique(tracks.kf0[cand]).tolist():
        rows = cand[tracks.kf0[cand] == k0]
        T_c1_c0 = T_c1_w @ keyframes[k0].T_w_c
        t = T_c1_c0[:3, 3]
        if np.linalg.norm(t) < 1e-9:
            continue  # no baseline, no epipolar line
        E = _skew(t / np.linalg.norm(t)) @ T_c1_c0[:3, :3]
        r0, ok0 = camera.unproject(tracks.uv0[rows])
        r1, ok1 = camera.unproject(tracks.uv[rows])
        with np.errstate(divide="ignore", invalid="ignore"):
            x0 = r0 / r0[:, 2:3]
            x1 = r1 / r1[:, 2:3]
        line = x0 @ E.T
        d = np.abs(np.sum(line * x1, axis=1)) / np.maximum(np.linalg.norm(line[:, :2], axis=1), 1e-12)
        bad[rows] = ~(ok0 & ok1 & (d < thr))
    return tracks.take(~bad)


def triangulate_candidates(
    tracks: Tracks,
    kf: KeyframeRecord,
    local_map: LocalMap,
    camera: CameraModel,
    cand_obs: dict[int, tuple[IntArray, FloatArray]],
    features: Features,
    tree: cKDTree | None,
    *,
    frame_seq: int,
    min_parallax_deg: float,
    max_error_px: float,
    descriptor_radius_px: float,
) -> tuple[Tracks, NewLandmarks]:
    """Candidates whose rays in their first keyframe and in ``kf`` differ by ``min_parallax_deg``,
    triangulated and added to ``local_map`` (observed by ``kf``, their first keyframe and the keyframes
    in between of ``cand_obs`` where they reproject within ``max_error_px``, which get the observations).
    Returns the tracks (the new landmarks' tracks become landmark tracks, in place; a track that fails for
    another reason than its parallax is dropped) and the new landmarks."""
    tr = tracks
    cand = np.flatnonzero((tr.lm < 0) & (tr.kf0 != kf.kf_id))
    if len(cand) == 0:
        return tr, NewLandmarks.none()
    kfs = local_map.keyframes
    T_w_0 = np.stack([kfs[int(k)].T_w_c for k in tr.kf0[cand].tolist()])
    r0, ok0 = camera.unproject(tr.uv0[cand])
    r1, ok1 = camera.unproject(tr.uv[cand])
    w0 = np.einsum("nij,nj->ni", T_w_0[:, :3, :3], r0)
    w1 = r1 @ kf.T_w_c[:3, :3].T
    cos = np.sum(w0 * w1, axis=1) / np.maximum(np.linalg.norm(w0, axis=1) * np.linalg.norm(w1, axis=1), 1e-12)
    ready = ok0 & ok1 & (cos < math.cos(math.radians(min_parallax_deg)))
    cand, T_w_0 = cand[ready], T_w_0[ready]
    if len(cand) == 0:
        return tr, NewLandmarks.none()
    T_c_w = np.stack([se3_inverse(T_w_0), np.broadcast_to(se3_inverse(kf.T_w_c), T_w_0.shape)], axis=1)
    pix = np.stack([tr.uv0[cand], tr.uv[cand]], axis=1)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        tri = triangulate(
            camera,
            T_c_w,
            pix,
            min_parallax_rad=math.radians(min_parallax_deg),
            max_reprojection_error_px=max_error_px,
        )
    ok = tri.ok
    # a track that triangulates badly for any reason but its parallax slid between two points: drop it
    drop = cand[~ok & (tri.status != TriangulationStatus.LOW_PARALLAX)]
    rows = cand[ok]
    p_w = tri.points[ok]
    # landmarks take the descriptor of this frame's feature at their track (the latest appearance)
    desc = tr.desc[rows].copy()
    near = features_at(features, tr.uv[rows], descriptor_radius_px, tree)
    desc[near >= 0] = features.descriptors[near[near >= 0]]
    new_ids = local_map.add_landmarks(p_w, desc, kf.kf_id, frame_seq, None)
    # observations in earlier keyframes: the first one, and those in between where the track was seen
    # and the point reprojects within the PnP threshold
    earlier: list[EarlierObservation] = []
    k0s = tr.kf0[rows]
    uid = tr.uid[rows]
    nobs = np.ones(len(rows), np.int64)
    for k, (c_uid, c_uv) in sorted(cand_obs.items()):
        if k == kf.kf_id or k not in kfs:
            continue
        pos = {u: i for i, u in enumerate(c_uid.tolist())}
        at = np.array([pos.get(u, -1) for u in uid.tolist()], np.int64)
        sel = (at >= 0) & (k0s <= k)
        first = k0s == k
        if not sel.any():
            continue
        o_uv = c_uv[np.maximum(at, 0)]
        T_c = se3_inverse(kfs[k].T_w_c)
        proj, valid = camera.project(p_w @ T_c[:3, :3].T + T_c[:3, 3])
        err = np.linalg.norm(proj - o_uv, axis=1)
        sel &= first | (valid & (err < max_error_px))
        if not sel.any():
            continue
        o_ids, o_uv = new_ids[sel], o_uv[sel]
        earlier.append((int(k), o_ids, o_uv.copy(), np.full(len(o_ids), np.nan)))
        rec = kfs[k]
        rec.landmark_ids = np.concatenate([rec.landmark_ids, o_ids])
        rec.uv = np.concatenate([rec.uv, o_uv])
        nobs[sel] += 1
    local_map.num_obs[new_ids] = nobs
    tr.lm[rows] = new_ids
    tr.kf0[rows] = -1
    new = NewLandmarks(new_ids, tr.uv[rows].copy(), p_w, tuple(earlier))
    if len(drop):
        keep = np.ones(len(tr), bool)
        keep[drop] = False
        tr = tr.take(keep)
    return tr, new
