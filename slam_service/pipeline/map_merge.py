"""Two maps of the same place made one (``slam-service map merge A B --out C``; DESIGN.md, "Global map
and loops"; notes 7.4 bag of words, 6.2 Levenberg-Marquardt).

1. Place recognition between them: each keyframe of B queries an index of A's keyframes by its bag of
   words (both maps' bags are of the same vocabulary).
2. Verification: the landmarks B's keyframe observes are matched by descriptor to those of the A
   keyframe's region (it and its best covisible keyframes), and RANSAC over 3-point Umeyama fits finds the
   rigid motion ``T_a_b`` of the matches in 3D (stereo and RGB-D measure scale, so SE(3)); the inliers'
   fit refines it. A pair counts with ``min_inliers`` inliers.
3. Consistency: the pairs' motions must agree (``max_disagreement_m``, ``_deg``) with the one of the
   pair with most inliers; at least ``confirmations`` pairs must, as a loop needs three keyframes.
4. The merge: B's keyframes and landmarks are moved by ``T_a_b`` and numbered after A's; every inlier
   landmark of B is fused into its A landmark (its observations go to it); then a global bundle
   adjustment of the merged map (the backend's LM) with A's first keyframe as the gauge.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from slam_service.backend.bundle_adjustment import MapProblem, bundle_adjust
from slam_service.config import LoopConfig, PipelineConfig
from slam_service.eval.alignment import AlignmentError, umeyama
from slam_service.frontend.matching import match_descriptors_bf
from slam_service.frontend.place_index import PlaceIndex
from slam_service.frontend.vocabulary import BowVector
from slam_service.geometry.lie import se3_inverse
from slam_service.io.map_file import SlamMap
from slam_service.pipeline.slam import PipelineError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_RANSAC_ITERATIONS = 200
_INLIER_M = 0.05  # a 3D match is an inlier within this distance after the motion [m]
_DESCRIPTOR_BOUND = 80.0  # Hamming (x4 for SIFT's L2, as tracking)


@dataclass(frozen=True)
class MergeReport:
    """How the maps were joined."""

    T_a_b: FloatArray
    pairs_verified: int  # keyframe pairs with a verified motion
    pairs_agreeing: int
    fused: int  # B's landmarks fused into A's
    keyframes: int
    landmarks: int
    ba_cost_before: float
    ba_cost_after: float
    ba_rms_px_after: float

    def as_dict(self) -> dict[str, object]:
        d = dataclasses.asdict(self)
        d["T_a_b"] = self.T_a_b.tolist()
        return d


def _check_compatible(a: SlamMap, b: SlamMap) -> None:
    if a.mode != b.mode:
        raise PipelineError(f"map merge: a {a.mode} map and a {b.mode} map")
    if a.mode == "mono":
        raise PipelineError("map merge: mono maps need a Sim(3) alignment, which is not built")
    if a.rig != b.rig or a.features != b.features:
        raise PipelineError("map merge: the maps were made with other cameras or features")
    if a.vocabulary is None or b.vocabulary is None:
        raise PipelineError("map merge: both maps need their bags of words (saved with a place index)")
    if a.vocabulary.digest != b.vocabulary.digest:
        raise PipelineError("map merge: the maps' bags of words are of different vocabularies")


def _observations(m: SlamMap) -> tuple[dict[int, IntArray], scipy.sparse.csr_matrix, dict[int, int]]:
    """Each keyframe's landmarks, and the keyframe x landmark incidence (for covisibility)."""
    row = {k: i for i, k in enumerate(m.kf_ids.tolist())}
    col = np.searchsorted(m.lm_ids, m.obs_lm_ids)
    inc = scipy.sparse.csr_matrix(
        (np.ones(len(col)), ([row[k] for k in m.obs_kf_ids.tolist()], col)), shape=(len(row), len(m.lm_ids))
    )
    seen = {k: m.lm_ids[inc[i].indices] for k, i in row.items()}
    return seen, inc, row


def _rigid_ransac(p_b: FloatArray, p_a: FloatArray, seed: int) -> tuple[FloatArray, NDArray[np.bool_]]:
    """T_a_b and inliers of 3D matches by RANSAC over 3-point Umeyama fits, refined on the inliers."""
    rng = np.random.default_rng(seed)
    best = np.zeros(len(p_b), bool)
    for _ in range(_RANSAC_ITERATIONS):
        pick = rng.choice(len(p_b), 3, replace=False)
        try:
            R, t, _ = umeyama(p_b[pick], p_a[pick], with_scale=False)
        except AlignmentError:
            continue
        inl = np.linalg.norm(p_b @ R.T + t - p_a, axis=1) < _INLIER_M
        if inl.sum() > best.sum():
            best = inl
    T = np.eye(4)
    if best.sum() >= 3:
        R, t, _ = umeyama(p_b[best], p_a[best], with_scale=False)
        T[:3, :3], T[:3, 3] = R, t
        best = np.linalg.norm(p_b @ R.T + t - p_a, axis=1) < _INLIER_M
    return T, best


def _verify_pairs(a: SlamMap, b: SlamMap, cfg: LoopConfig) -> list[tuple[FloatArray, IntArray, IntArray]]:
    """(T_a_b, B landmark ids, A landmark ids) of every verified keyframe pair, most inliers first."""
    index = PlaceIndex(a.vocabulary.n_words if a.vocabulary else 1)
    for i, k in enumerate(a.bow_kf_ids.tolist()):
        s, e = int(a.bow_start[i]), int(a.bow_start[i + 1])
        index.add(k, BowVector(a.bow_words[s:e], a.bow_weights[s:e]))
    seen_a, inc_a, row_a = _observations(a)
    seen_b, _, _ = _observations(b)
    covis = (inc_a @ inc_a.T).tocsr()
    kfs_a = a.kf_ids
    bound = _DESCRIPTOR_BOUND * (1.0 if b.lm_descriptors.dtype == np.uint8 else 4.0)
    found = []
    for i, kb in enumerate(b.bow_kf_ids.tolist()):
        s, e = int(b.bow_start[i]), int(b.bow_start[i + 1])
        ids_b = seen_b.get(kb, np.zeros(0, np.int64))
        if len(ids_b) < cfg.min_matches:
            continue
        for match in index.query(BowVector(b.bow_words[s:e], b.bow_weights[s:e]), cfg.candidates):
            r = covis[row_a[match.kf_id]]
            order = np.argsort(-r.data, kind="stable")
            region = [match.kf_id, *[int(kfs_a[c]) for c in r.indices[order] if kfs_a[c] != match.kf_id]]
            ids_a = np.unique(np.concatenate([seen_a[k] for k in region[: cfg.region_keyframes + 1]]))
            ib, ia = np.searchsorted(b.lm_ids, ids_b), np.searchsorted(a.lm_ids, ids_a)
            m = match_descriptors_bf(b.lm_descriptors[ib], a.lm_descriptors[ia], 0.8, bound)
            if len(m) < cfg.min_matches:
                continue
            T, inl = _rigid_ransac(b.lm_p_w[ib[m.query]], a.lm_p_w[ia[m.train]], seed=kb)
            if inl.sum() >= cfg.min_refined:
                found.append((T, ids_b[m.query[inl]], ids_a[m.train[inl]]))
                break
    return sorted(found, key=lambda f: -len(f[1]))


def _agreeing(found: list[tuple[FloatArray, IntArray, IntArray]], cfg: LoopConfig) -> list[int]:
    T0 = found[0][0]
    keep = []
    for i, (T, _, _) in enumerate(found):
        d = se3_inverse(T0) @ T
        angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        if (
            np.linalg.norm(T[:3, 3] - T0[:3, 3]) <= cfg.max_disagreement_m
            and angle <= cfg.max_disagreement_deg
        ):
            keep.append(i)
    return keep


def merge_maps(a: SlamMap, b: SlamMap, config: PipelineConfig | None = None) -> tuple[SlamMap, MergeReport]:
    """B joined to A in A's frame (module docstring); PipelineError when they do not fit or no place of B
    is found in A."""
    cfg = config or PipelineConfig()
    _check_compatible(a, b)
    same = np.intersect1d(a.kf_t_ns, b.kf_t_ns)
    if same.size:
        raise PipelineError(
            f"map merge: {same.size} keyframes of both maps have the same times (t_ns {int(same[0])}, ...): "
            "two maps of one recording must not share frames"
        )
    found = _verify_pairs(a, b, cfg.loop)
    keep = _agreeing(found, cfg.loop) if found else []
    if len(keep) < cfg.loop.confirmations:
        raise PipelineError(
            f"map merge: {len(keep)} keyframe pairs of the two maps verify the same alignment, "
            f"{cfg.loop.confirmations} are needed: the maps do not share a place"
        )
    T = found[0][0]
    # every inlier of the agreeing pairs: B's landmark -> A's (the first pair to claim it wins)
    fuse: dict[int, int] = {}
    for i in keep:
        for jb, ja in zip(found[i][1].tolist(), found[i][2].tolist(), strict=True):
            fuse.setdefault(jb, ja)
    merged = _joined(a, b, T, fuse)
    # A's first keyframe keeps its pose: the merged map is in A's frame
    gauge = int(np.flatnonzero(merged.kf_t_ns == a.kf_t_ns.min())[0])
    merged, ba = _adjusted(merged, cfg, gauge)
    report = MergeReport(
        T_a_b=T,
        pairs_verified=len(found),
        pairs_agreeing=len(keep),
        fused=len(fuse),
        keyframes=len(merged.kf_ids),
        landmarks=len(merged.lm_ids),
        ba_cost_before=ba[0],
        ba_cost_after=ba[1],
        ba_rms_px_after=ba[2],
    )
    return merged, report


def _joined(a: SlamMap, b: SlamMap, T: FloatArray, fuse: dict[int, int]) -> SlamMap:
    """A and B (moved by T, renumbered after A, its fused landmarks replaced by A's) as one map."""
    kf_off = int(a.kf_ids.max()) + 1
    lm_off = int(a.lm_ids.max()) + 1
    own = ~np.isin(b.lm_ids, np.fromiter(fuse, np.int64, len(fuse)))

    def new_lm(ids: IntArray) -> IntArray:
        return np.array([fuse[j] if j in fuse else j + lm_off for j in ids.tolist()], np.int64)

    kf_ids = np.concatenate([a.kf_ids, b.kf_ids + kf_off])
    kf_t = np.concatenate([a.kf_t_ns, b.kf_t_ns])
    order = np.argsort(kf_t, kind="stable")
    # keyframes are numbered again in time order (a map's ids increase with time)
    rank = np.empty(len(kf_ids), np.int64)
    rank[order] = np.arange(len(kf_ids))
    lm_ids = np.concatenate([a.lm_ids, b.lm_ids[own] + lm_off])
    lm_order = np.argsort(lm_ids, kind="stable")
    o_kf = np.concatenate([a.obs_kf_ids, b.obs_kf_ids + kf_off])
    o_lm = np.concatenate([a.obs_lm_ids, new_lm(b.obs_lm_ids)])
    o_uv = np.concatenate([a.obs_uv, b.obs_uv])
    o_ur = np.concatenate([a.obs_u_right, b.obs_u_right])
    # grouped by keyframe in the new order; one observation per (keyframe, landmark)
    o_kf = rank[_positions(kf_ids, o_kf)]
    o_order = np.lexsort((np.arange(len(o_kf)), o_kf))
    pair = o_kf[o_order] * (int(lm_ids.max()) + 1) + o_lm[o_order]
    _, first = np.unique(pair, return_index=True)
    o_order = o_order[np.sort(first)]
    bow_kf = rank[_positions(kf_ids, np.concatenate([a.bow_kf_ids, b.bow_kf_ids + kf_off]))]
    bow_len = np.concatenate([np.diff(a.bow_start), np.diff(b.bow_start)])
    bow_words = np.split(np.concatenate([a.bow_words, b.bow_words]), np.cumsum(bow_len)[:-1])
    bow_weights = np.split(np.concatenate([a.bow_weights, b.bow_weights]), np.cumsum(bow_len)[:-1])
    b_order = np.argsort(bow_kf, kind="stable")
    return dataclasses.replace(
        a,
        kf_ids=np.arange(len(kf_ids), dtype=np.int64),
        kf_t_ns=kf_t[order],
        kf_frame_seq=np.concatenate([a.kf_frame_seq, b.kf_frame_seq])[order],
        kf_T_w_c=np.concatenate([a.kf_T_w_c, T @ b.kf_T_w_c])[order],
        lm_ids=lm_ids[lm_order],
        lm_p_w=np.concatenate([a.lm_p_w, b.lm_p_w[own] @ T[:3, :3].T + T[:3, 3]])[lm_order],
        lm_descriptors=np.concatenate([a.lm_descriptors, b.lm_descriptors[own]])[lm_order],
        lm_colour=np.concatenate([a.lm_colour, b.lm_colour[own]])[lm_order],
        lm_state=np.concatenate([a.lm_state, b.lm_state[own]])[lm_order],
        lm_tracked=np.concatenate([a.lm_tracked, b.lm_tracked[own]])[lm_order],
        obs_kf_ids=o_kf[o_order],
        obs_lm_ids=o_lm[o_order],
        obs_uv=o_uv[o_order],
        obs_u_right=o_ur[o_order],
        bow_kf_ids=bow_kf[b_order],
        bow_start=np.concatenate([[0], np.cumsum(bow_len[b_order])]).astype(np.int64),
        bow_words=np.concatenate([bow_words[i] for i in b_order]).astype(np.int32),
        bow_weights=np.concatenate([bow_weights[i] for i in b_order]),
    )


def _positions(ids: IntArray, of: IntArray) -> IntArray:
    """The position in ``ids`` (unsorted, distinct) of each of ``of``."""
    order = np.argsort(ids)
    return order[np.searchsorted(ids[order], of)]


def _adjusted(m: SlamMap, cfg: PipelineConfig, first: int) -> tuple[SlamMap, tuple[float, float, float]]:
    """The merged map after a global bundle adjustment (keyframe row ``first`` held as the gauge)."""
    P = m.lm_p_w[np.searchsorted(m.lm_ids, m.obs_lm_ids)]
    T = m.kf_T_w_c[_positions(m.kf_ids, m.obs_kf_ids)]
    depth = np.einsum("nji,nj->ni", T[:, :3, :3], P - T[:, :3, 3])[:, 2]
    keep = depth >= cfg.backend.min_depth
    problem = MapProblem(
        kf_ids=m.kf_ids,
        T_w_c=m.kf_T_w_c,
        landmark_ids=m.lm_ids,
        landmark_p_w=m.lm_p_w,
        obs_kf_ids=m.obs_kf_ids[keep],
        obs_landmark_ids=m.obs_lm_ids[keep],
        obs_uv=m.obs_uv[keep],
        obs_u_right=m.obs_u_right[keep],
        prior_kf_ids=m.kf_ids[first : first + 1],
        prior_T_w_c=m.kf_T_w_c[first : first + 1],
        prior_sigmas=np.full((1, 6), 1e-6),
        range_kf_ids=np.zeros((0, 2), np.int64),
        range_m=np.zeros(0),
        range_sigma=np.zeros(0),
        landmark_prior_ids=np.zeros(0, np.int64),
        landmark_prior_p_w=np.zeros((0, 3)),
        landmark_prior_sigma=np.zeros(0),
    )
    r = bundle_adjust(problem, m.rig, cfg.backend)
    kf_pos = _positions(m.kf_ids, r.kf_ids)
    lm_pos = np.searchsorted(m.lm_ids, r.landmark_ids)
    T_new = m.kf_T_w_c.copy()
    T_new[kf_pos] = r.T_w_c
    p_new = m.lm_p_w.copy()
    p_new[lm_pos] = r.landmark_p_w
    return dataclasses.replace(m, kf_T_w_c=T_new, lm_p_w=p_new), (r.cost_before, r.cost_after, r.rms_px_after)
