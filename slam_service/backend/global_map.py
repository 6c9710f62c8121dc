"""The global map: every keyframe and landmark of the run with all their observations, not only the
window's (DESIGN.md, "Global map and loops"; notes 7.3).

The window optimises a few keyframes; the map keeps everything they leave behind: each keyframe's pose
(the window's estimate while it is in it, then the last one it had), each landmark's state and point,
and every observation. Covisibility (which keyframes see the same landmarks, and how many) is read from
the observations of the landmarks in the map, as ORB-SLAM's covisibility graph; place recognition and
loop closure (notes 7.4) will query it.

A landmark is ``pending`` until it is constrained enough to enter the graph, ``active`` while it is in
the window, ``dormant`` once it left the window with its last observer, ``removed`` as an outlier or a
rejected guess. The map's landmarks are the active and dormant ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LandmarkState = Literal["pending", "active", "dormant", "removed"]
Observation = tuple[float, float, float]  # (u, v, u_right): left pixel, right column or NaN


@dataclass
class MapKeyframe:
    t_ns: int
    T_w_c: FloatArray  # latest estimate (the tracking guess until the first update)
    observed: dict[int, None] = field(default_factory=dict)  # every landmark it observed, in order


@dataclass
class MapLandmark:
    p_w: FloatArray  # latest estimate (the guess while pending)
    state: LandmarkState = "pending"
    obs: dict[int, Observation] = field(default_factory=dict)  # kf -> observation, in order


class GlobalMap:
    """Keyframes and landmarks by id, with their observations; updated on every keyframe."""

    def __init__(self) -> None:
        self.keyframes: dict[int, MapKeyframe] = {}
        self.landmarks: dict[int, MapLandmark] = {}

    # --- updates -----------------------------------------------------------------------------------------

    def add_keyframe(self, kf_id: int, t_ns: int, T_w_c: FloatArray) -> None:
        self.keyframes[kf_id] = MapKeyframe(t_ns=t_ns, T_w_c=T_w_c)

    def add_landmark(self, landmark_id: int, p_w: FloatArray) -> None:
        """A new, pending landmark at its guess ``p_w`` (copied)."""
        self.landmarks[landmark_id] = MapLandmark(p_w=p_w.copy())

    def observe(self, kf_id: int, landmark_id: int, obs: Observation) -> None:
        """Keyframe ``kf_id`` saw landmark ``landmark_id`` at ``obs``."""
        self.landmarks[landmark_id].obs[kf_id] = obs
        self.keyframes[kf_id].observed[landmark_id] = None

    def set_estimate(
        self, kf_ids: list[int], T_w_c: list[FloatArray], landmark_ids: list[int], p_w: FloatArray
    ) -> None:
        """The smoother's estimate of some keyframes and landmarks; only active landmarks take theirs (a
        landmark that left the window keeps the point it had)."""
        for j, p in zip(landmark_ids, p_w, strict=True):
            lm = self.landmarks[j]
            if lm.state == "active":
                lm.p_w = p.copy()
        for k, T in zip(kf_ids, T_w_c, strict=True):
            self.keyframes[k].T_w_c = T

    # --- queries -----------------------------------------------------------------------------------------

    def keyframe_poses(self) -> tuple[IntArray, FloatArray]:
        """(kf_ids (K,), T_w_c (K, 4, 4)) of every keyframe, in the order they were added."""
        ids = list(self.keyframes)
        return np.array(ids, dtype=np.int64), np.array([self.keyframes[k].T_w_c for k in ids]).reshape(
            -1, 4, 4
        )

    def map_landmarks(self) -> tuple[IntArray, FloatArray]:
        """(ids (L,), p_w (L, 3)) of the map: every landmark that entered the graph and was not removed,
        by id."""
        ids = sorted(j for j, lm in self.landmarks.items() if lm.state in ("active", "dormant"))
        return np.array(ids, dtype=np.int64), np.array([self.landmarks[j].p_w for j in ids]).reshape(-1, 3)

    def removed_landmark_ids(self) -> IntArray:
        """Every landmark removed so far, sorted."""
        return np.array(
            sorted(j for j, lm in self.landmarks.items() if lm.state == "removed"), dtype=np.int64
        )

    def in_map(self, landmark_id: int) -> bool:
        return self.landmarks[landmark_id].state in ("active", "dormant")

    def landmarks_of(self, kf_id: int) -> IntArray:
        """The map landmarks keyframe ``kf_id`` observed, in the order it observed them."""
        return np.array([j for j in self.keyframes[kf_id].observed if self.in_map(j)], dtype=np.int64)

    def covisible(self, kf_id: int) -> dict[int, int]:
        """The keyframes that observed a map landmark that ``kf_id`` observed, with the number of such
        landmarks they share, most shared first (ties by keyframe order)."""
        counts: dict[int, int] = {}
        for j in self.keyframes[kf_id].observed:
            lm = self.landmarks[j]
            if lm.state not in ("active", "dormant"):
                continue
            for k in lm.obs:
                if k != kf_id:
                    counts[k] = counts.get(k, 0) + 1
        order = {k: i for i, k in enumerate(self.keyframes)}
        return dict(sorted(counts.items(), key=lambda kv: (-kv[1], order[kv[0]])))
