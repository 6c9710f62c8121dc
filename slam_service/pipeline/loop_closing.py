"""Loop closing: place recognition, verification and correction, per keyframe (DESIGN.md, "Global map
and loops"; notes 7.4 bag of visual words, 7.2.1 PnP with RANSAC; ORB-SLAM3's ``LoopClosing.cc``).

For each new keyframe, after the backend took it:

1. Its bag of words (the vocabulary's tf-idf histogram of all its features) queries the keyframe index.
   Its covisible keyframes are left out (they are the map it is tracking), and a candidate must score at
   least as well as the worst of its ten best covisible keyframes (ORB-SLAM's ``minScore``).
2. Each of the best ``candidates`` is verified against its region (its landmarks and those of its
   ``region_keyframes`` best covisible keyframes): descriptor matches, RANSAC PnP, a search by projection
   and a refinement, each with its minimum (``Tracker.locate``). That gives the keyframe's pose in the
   older part of the map, ``T_w_loop``, and the correction ``T_w_loop T_w_kf^-1``.
3. A loop is accepted once ``confirmations`` consecutive keyframes found the same region with corrections
   that agree (ORB-SLAM3's three coincidences); one miss in between is forgiven.
   With the IMU initialised the correction keeps only its rotation about gravity (``about_gravity``).
4. The backend corrects the map (``backend/loop_correction.py``): the current keyframe and the window
   start at the loop's pose, the essential graph spreads the correction, the loop's landmark matches are
   fused. The tracker takes the corrected map; frames recorded relative to keyframes move with them.

The correction runs in the pipeline's thread at the keyframe that accepts the loop (a few tens of ms
for the graph of a few hundred keyframes; ``report()`` lists each loop's time).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam_service.backend.loop_correction import LoopEdge
from slam_service.backend.smoother import VisualBackend
from slam_service.config import LoopConfig
from slam_service.frontend.place_index import PlaceIndex, l1_score
from slam_service.frontend.tracker import FrameObservation, Located, Tracker
from slam_service.frontend.vocabulary import BowVector, Vocabulary
from slam_service.geometry.lie import se3_inverse

FloatArray = NDArray[np.float64]

# the worst of this many best covisible keyframes sets the candidates' minimum score (ORB-SLAM: 10)
_COVISIBLE_FOR_SCORE = 10


@dataclass(frozen=True)
class LoopRecord:
    """An accepted loop, as ``report.json`` and the ``loop`` event give it."""

    t_ns: int
    kf_id: int  # the keyframe that accepted it
    loop_kf_id: int  # the older keyframe it was found at
    loop_t_ns: int
    score: float
    matches: int
    inliers: int
    refined: int
    fused: int  # landmarks fused into older ones
    correction_m: float  # |translation| of the keyframe's correction
    correction_deg: float
    graph_edges: int
    graph_error_before: float
    graph_error_after: float
    time_ms: float  # detection to correction, all of it in the pipeline's thread
    phase_ms: dict[str, float]

    def as_dict(self) -> dict[str, object]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class _Pending:
    """A region found but not yet confirmed."""

    loop_kf_id: int
    region: list[int]
    correction: FloatArray
    count: int
    score: float  # of the first detection
    misses: int = 0


def rotation_deg(R: FloatArray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def about_gravity(correction: FloatArray, T_kf: FloatArray, R_w_g: FloatArray) -> FloatArray:
    """The 4-DoF part of a loop's correction with the IMU on: its rotation about gravity only (roll and
    pitch are observable by the IMU, and the window's velocities and gravity stay consistent), and the
    translation that still takes the keyframe's centre where the loop puts it (ORB-SLAM3's 4-DoF loop)."""
    g = R_w_g[:, 2]  # the gravity frame's z in W
    R = correction[:3, :3]
    # the yaw of R about g: the rotation of a vector perpendicular to g, projected on the plane
    e = np.cross(g, [1.0, 0.0, 0.0] if abs(g[0]) < 0.9 else [0.0, 1.0, 0.0])
    e /= np.linalg.norm(e)
    r = R @ e
    r -= (r @ g) * g
    yaw = np.arctan2(np.cross(e, r) @ g, e @ r)
    K = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])
    R_yaw = np.eye(3) + np.sin(yaw) * K + (1.0 - np.cos(yaw)) * (K @ K)
    out = np.eye(4)
    out[:3, :3] = R_yaw
    c = T_kf[:3, 3]
    out[:3, 3] = (correction[:3, :3] @ c + correction[:3, 3]) - R_yaw @ c
    return out


class LoopCloser:
    """The keyframe index and the loop detector of one map (module docstring)."""

    def __init__(self, vocabulary: Vocabulary, config: LoopConfig) -> None:
        self.vocabulary = vocabulary
        self.config = config
        self.index = PlaceIndex(vocabulary.n_words)
        self.loops: list[LoopRecord] = []
        self.candidates_verified = 0
        self.regions_found = 0
        self.relocalisations = 0
        self._pending: _Pending | None = None
        self._cooldown = 0

    def add_keyframe(
        self, kf_id: int, obs: FrameObservation, tracker: Tracker, backend: VisualBackend
    ) -> LoopRecord | None:
        """Detect, confirm and close a loop at keyframe ``kf_id`` (observed as ``obs``), then index it."""
        t0 = time.perf_counter()
        bow = self.vocabulary.transform(obs.features.descriptors)
        record = None
        if self._cooldown > 0:
            self._cooldown -= 1
        elif len(self.index):
            found = self._pending_region(obs, tracker) if self._pending is not None else None
            if found is None:
                found = self._detect(kf_id, obs, bow, tracker, backend)
            if found is not None:
                record = self._confirm(kf_id, obs, tracker, backend, *found, t0=t0)
        self.index.add(kf_id, bow)
        return record

    def relocalise(
        self, obs: FrameObservation, tracker: Tracker, backend: VisualBackend
    ) -> FloatArray | None:
        """The pose of a lost frame in the map: the keyframes most like it, verified as loop candidates
        are (ORB-SLAM's ``Tracking::Relocalization``); None when none verifies."""
        cfg = self.config
        if len(obs.features) < cfg.min_matches or not len(self.index):
            return None
        bow = self.vocabulary.transform(obs.features.descriptors)
        for match in self.index.query(bow, cfg.candidates):
            located = self._locate_in(obs, self._region(match.kf_id, backend), tracker)
            if located is not None:
                self.relocalisations += 1
                return located.T_w_c
        return None

    # --- detection -----------------------------------------------------------------------------------

    def _region(self, kf_id: int, backend: VisualBackend) -> list[int]:
        covisible = list(backend.global_map.covisible(kf_id))
        return [kf_id, *covisible[: self.config.region_keyframes]]

    def _locate_in(self, obs: FrameObservation, region: list[int], tracker: Tracker) -> Located | None:
        """``obs`` placed against the landmarks of the keyframes ``region`` (their minimums: ``loop.*``)."""
        cfg = self.config
        ids = tracker.map.local_ids(region)
        return tracker.locate(obs, ids, cfg.min_matches, cfg.min_inliers, cfg.min_refined)

    def _detect(
        self, kf_id: int, obs: FrameObservation, bow: BowVector, tracker: Tracker, backend: VisualBackend
    ) -> tuple[int, list[int], Located, float] | None:
        cfg = self.config
        covisible = backend.global_map.covisible(kf_id)
        # the window's keyframes are the map being tracked, whether they share landmarks with it or not
        exclude = set(covisible) | set(backend.window.keyframes) | {kf_id}
        best_covisible = [k for k in covisible if k in self.index][:_COVISIBLE_FOR_SCORE]
        min_score = min((l1_score(bow, self.index.vector(k)) for k in best_covisible), default=0.0)
        for match in self.index.query(bow, cfg.candidates, exclude=exclude):
            if match.score < min_score:
                break
            self.candidates_verified += 1
            region = self._region(match.kf_id, backend)
            located = self._locate_in(obs, region, tracker)
            if located is not None:
                self.regions_found += 1
                return match.kf_id, region, located, match.score
        return None

    def _pending_region(
        self, obs: FrameObservation, tracker: Tracker
    ) -> tuple[int, list[int], Located, float] | None:
        """The pending region verified again from this keyframe (no index query: it is known where)."""
        p = self._pending
        assert p is not None
        located = self._locate_in(obs, p.region, tracker)
        if located is None:
            p.misses += 1
            if p.misses > 1:
                self._pending = None
            return None
        return p.loop_kf_id, p.region, located, float("nan")

    # --- confirmation and correction -----------------------------------------------------------------

    def _confirm(
        self,
        kf_id: int,
        obs: FrameObservation,
        tracker: Tracker,
        backend: VisualBackend,
        loop_kf: int,
        region: list[int],
        located: Located,
        score: float,
        t0: float,
    ) -> LoopRecord | None:
        cfg = self.config
        T_kf = backend.global_map.keyframes[kf_id].T_w_c
        correction = located.T_w_c @ se3_inverse(T_kf)
        R_w_g = backend.gravity_rotation()
        if R_w_g is not None:
            correction = about_gravity(correction, T_kf, R_w_g)
        p = self._pending
        agrees = False
        if p is not None:
            d = se3_inverse(p.correction) @ correction
            moved = float(np.linalg.norm(correction[:3, 3] - p.correction[:3, 3]))
            agrees = moved <= cfg.max_disagreement_m and rotation_deg(d[:3, :3]) <= cfg.max_disagreement_deg
        if p is not None and agrees:
            p.count += 1
            p.correction = correction
        else:
            p = self._pending = _Pending(loop_kf, region, correction, 1, score)
        if p.count < cfg.confirmations:
            return None
        self._pending = None
        self._cooldown = cfg.cooldown_keyframes
        return self._correct(kf_id, obs, tracker, backend, p, located, t0)

    def _correct(
        self,
        kf_id: int,
        obs: FrameObservation,
        tracker: Tracker,
        backend: VisualBackend,
        p: _Pending,
        located: Located,
        t0: float,
    ) -> LoopRecord:
        gm = backend.global_map
        T_old = gm.keyframes[p.loop_kf_id].T_w_c
        # the keyframes the window holds start where the loop puts them, the rest where they are; each of
        # them is a loop edge to the older keyframe (ORB-SLAM's loop connections: one edge alone would
        # give way to the many edges of the path that drifted)
        initial = {k: p.correction @ gm.keyframes[k].T_w_c for k in backend.window.keyframes}
        edges = [LoopEdge(p.loop_kf_id, k, se3_inverse(T_old) @ T) for k, T in initial.items()]
        fused = self._fusions(kf_id, obs, located, tracker)
        update, graph = backend.close_loop(edges, p.loop_kf_id, initial, fused, self.config.min_covisible)
        tracker.take_loop(update, fused)
        c = p.correction
        record = LoopRecord(
            t_ns=obs.t_ns,
            kf_id=kf_id,
            loop_kf_id=p.loop_kf_id,
            loop_t_ns=tracker.map.keyframes[p.loop_kf_id].t_ns,
            score=p.score,
            matches=located.num_matches,
            inliers=located.num_inliers,
            refined=len(located.landmark_ids),
            fused=len(update.removed_landmark_ids),
            correction_m=float(np.linalg.norm(c[:3, 3])),
            correction_deg=rotation_deg(c[:3, :3]),
            graph_edges=graph.edges,
            graph_error_before=graph.error_before,
            graph_error_after=graph.error_after,
            time_ms=(time.perf_counter() - t0) * 1e3,
            phase_ms={k: round(v, 3) for k, v in graph.phase_ms.items()},
        )
        self.loops.append(record)
        return record

    @staticmethod
    def _fusions(kf_id: int, obs: FrameObservation, located: Located, tracker: Tracker) -> dict[int, int]:
        """The keyframe's landmarks that the loop matched to older ones: new id -> old id. A keyframe's
        record holds the pixels of the features it made or matched landmarks of; a feature is found by
        its pixel."""
        kf = tracker.map.keyframes[kf_id]
        own = {(float(u), float(v)): int(j) for (u, v), j in zip(kf.uv, kf.landmark_ids, strict=True)}
        old_ids = set(located.landmark_ids.tolist())
        fused: dict[int, int] = {}
        for j_old, f in zip(located.landmark_ids.tolist(), located.feature_idx.tolist(), strict=True):
            u, v = obs.features.uv[f]
            j_new = own.get((float(u), float(v)))
            if j_new is not None and j_new != j_old and j_new not in old_ids:
                fused[j_new] = j_old
        return fused

    def report(self) -> dict[str, object]:
        """What ``report.json`` says of loop closing: the index, the verifications, every accepted loop."""
        return {
            "keyframes_indexed": len(self.index),
            "candidates_verified": self.candidates_verified,
            "regions_found": self.regions_found,
            "relocalisations": self.relocalisations,
            "loops": [r.as_dict() for r in self.loops],
        }
