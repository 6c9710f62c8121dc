"""A loop's correction of the whole map (DESIGN.md, "Global map and loops"; notes 6.2 Levenberg-Marquardt;
ORB-SLAM's ``LoopClosing::CorrectLoop`` and ``Optimizer::OptimizeEssentialGraph``).

A verified loop says where the current keyframe is in the older part of the map (``T_w_loop``). The
essential graph spreads that correction over the path that drifted: one relative-pose factor per
consecutive pair of keyframes (the spanning tree of a run in keyframe order), per pair sharing at least
``min_covisible`` landmarks, and per loop, solved by LM with the older loop keyframe held fixed. SE(3):
the modes that close loops (stereo, RGB-D) measure scale; with the IMU the loop's correction is 4-DoF
(``pipeline/loop_closing.about_gravity``) and the window's velocities turn with it (``close_loop``).

Everything of the backend that holds a pose or a point then moves with its keyframe's correction
``dT_k = T_new T_old^-1``: the keyframes, each landmark with the keyframe that first observed it, the
window's anchors and the priors on keyframes and landmarks. The loop's matched landmarks are fused: the
newer landmark's observations go to the older one, which re-enters the window where the window's
keyframes see it, so that tracking and the smoother go on in the older map.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.sparse
from gtsam.symbol_shorthand import X
from numpy.typing import NDArray

from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import GraphPriors
from slam_service.backend.window import Window
from slam_service.geometry.gtsam_interop import pose_from_gtsam, pose_to_gtsam
from slam_service.geometry.lie import se3_inverse

FloatArray = NDArray[np.float64]

# rotation [rad] then translation [m] sigmas of every essential-graph edge: ORB-SLAM weighs them all alike
_EDGE_SIGMAS = np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
_FIXED_SIGMAS = np.full(6, 1e-6)


@dataclass(frozen=True)
class LoopEdge:
    """A verified loop: keyframe ``kf_new`` seen from the older ``kf_old`` at ``T_old_new``."""

    kf_old: int
    kf_new: int
    T_old_new: FloatArray


@dataclass(frozen=True)
class EssentialGraphResult:
    """The corrected poses of every keyframe and what the optimisation did."""

    T_w_c: dict[int, FloatArray]
    edges: int  # chain + covisibility + loop edges
    covisibility_edges: int
    error_before: float
    error_after: float
    iterations: int
    phase_ms: dict[str, float] = field(default_factory=dict)  # the correction's phases (``close_loop``)


def covisibility_pairs(global_map: GlobalMap, min_shared: int) -> list[tuple[int, int]]:
    """Pairs (a, b), a < b in keyframe order, of keyframes sharing at least ``min_shared`` map landmarks."""
    kf_row = {k: i for i, k in enumerate(global_map.keyframes)}
    rows: list[int] = []
    cols: list[int] = []
    for col, lm in enumerate(global_map.landmarks.values()):
        if lm.state in ("active", "dormant"):
            rows.extend(kf_row[k] for k in lm.obs)
            cols.extend([col] * len(lm.obs))
    A = scipy.sparse.csr_matrix(
        (np.ones(len(rows)), (rows, cols)), shape=(len(kf_row), max(len(global_map.landmarks), 1))
    )
    shared = scipy.sparse.triu(A @ A.T, k=1).tocoo()
    keep = shared.data >= min_shared
    kfs = list(global_map.keyframes)
    order = np.lexsort((shared.col[keep], shared.row[keep]))
    return [
        (kfs[int(a)], kfs[int(b)])
        for a, b in zip(shared.row[keep][order], shared.col[keep][order], strict=True)
    ]


def optimise_essential_graph(
    global_map: GlobalMap,
    loops: list[LoopEdge],
    fixed_kf: int,
    initial: dict[int, FloatArray],
    min_covisible: int,
) -> EssentialGraphResult:
    """The essential graph (module docstring) over every keyframe of the map: its edges measured at the
    current estimate, the loops at theirs; ``initial`` overrides the start of some keyframes (the current
    one and its window, already moved to the loop's pose); ``fixed_kf`` is held."""
    kfs = global_map.keyframes
    T = {k: kf.T_w_c for k, kf in kfs.items()}
    noise = gtsam.noiseModel.Diagonal.Sigmas(_EDGE_SIGMAS)
    graph = gtsam.NonlinearFactorGraph()
    ids = list(kfs)
    pairs = list(itertools.pairwise(ids))
    chain = set(pairs)
    covis = [p for p in covisibility_pairs(global_map, min_covisible) if p not in chain]
    for a, b in pairs + covis:
        graph.add(gtsam.BetweenFactorPose3(X(a), X(b), pose_to_gtsam(se3_inverse(T[a]) @ T[b]), noise))
    for e in loops:
        graph.add(gtsam.BetweenFactorPose3(X(e.kf_old), X(e.kf_new), pose_to_gtsam(e.T_old_new), noise))
    graph.add(
        gtsam.PriorFactorPose3(
            X(fixed_kf), pose_to_gtsam(T[fixed_kf]), gtsam.noiseModel.Diagonal.Sigmas(_FIXED_SIGMAS)
        )
    )
    values = gtsam.Values()
    for k in ids:
        values.insert(X(k), pose_to_gtsam(initial.get(k, T[k])))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(50)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    before = graph.error(values)
    result = optimizer.optimize()
    return EssentialGraphResult(
        {k: pose_from_gtsam(result.atPose3(X(k))) for k in ids},
        edges=len(pairs) + len(covis) + len(loops),
        covisibility_edges=len(covis),
        error_before=float(before),
        error_after=float(graph.error(result)),
        iterations=int(optimizer.iterations()),
    )


def moved_point(dT: FloatArray, p: FloatArray) -> FloatArray:
    return dT[:3, :3] @ p + dT[:3, 3]


def correct_map(
    corrected: dict[int, FloatArray], global_map: GlobalMap, window: Window, priors: GraphPriors
) -> None:
    """Move every pose and point of the backend with its keyframe's correction (module docstring)."""
    kfs = global_map.keyframes
    dT = {k: corrected[k] @ se3_inverse(kf.T_w_c) for k, kf in kfs.items() if k in corrected}
    # every landmark at once: its first observer's correction applied to its point
    row = {k: i for i, k in enumerate(dT)}
    moved = [lm for lm in global_map.landmarks.values() if next(iter(lm.obs), None) in row]
    if moved:
        D = np.stack(list(dT.values()))[[row[next(iter(lm.obs))] for lm in moved]]
        P = np.array([lm.p_w for lm in moved], dtype=np.float64)
        for lm, p in zip(moved, np.einsum("nij,nj->ni", D[:, :3, :3], P) + D[:, :3, 3], strict=True):
            lm.p_w = p
    for k in dT:
        kfs[k].T_w_c = corrected[k].copy()
    window.anchors = {k: dT[k] @ A if k in dT else A for k, A in window.anchors.items()}
    priors.keyframes = {k: (dT[k] @ P if k in dT else P, s) for k, (P, s) in priors.keyframes.items()}
    for j, ps in priors.landmarks.items():
        ref = next(iter(global_map.landmarks[j].obs), None)
        if ref is not None and ref in dT:
            priors.landmarks[j] = [(moved_point(dT[ref], p), s) for p, s in ps]


def fuse_landmarks(
    pairs: dict[int, int], global_map: GlobalMap, window: Window, priors: GraphPriors
) -> list[int]:
    """Fuse each newer landmark into the older one it is (``pairs``: new id -> old id): the observations
    move to the older landmark, which enters the window where the window's keyframes observe it; the newer
    ones are removed (returned)."""
    lms, kfs = global_map.landmarks, global_map.keyframes
    removed: list[int] = []
    for new, old in pairs.items():
        a, b = lms[new], lms[old]
        if a.state == "removed" or b.state == "removed" or new == old:
            continue
        for k, o in a.obs.items():
            kfs[k].observed.pop(new, None)
            if k not in b.obs:
                b.obs[k] = o
                kfs[k].observed[old] = None
        a.obs = {}
        a.state = "removed"
        window.drop_landmark(new)
        priors.landmarks.pop(new, None)
        removed.append(new)
        seen_in_window = [k for k in window.keyframes if k in b.obs]
        if seen_in_window:
            if old not in window.landmarks:
                window.enter(old)
            for k in seen_in_window:
                window.add_observation(k, old)
            b.state = "active"
    return removed
