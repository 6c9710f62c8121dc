"""The frontend's map: landmarks (position, descriptor, colour, statistics) and keyframes (pose, what they
observe), stored as growable numpy arrays so that projecting the local map is one vectorised call.

The backend owns the optimised estimates; ``apply_update`` copies its corrections in (DESIGN.md, data
flow: ``frontend.apply(update)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from slam_service.messages import BackendUpdate


@dataclass
class KeyframeRecord:
    """A keyframe as the frontend sees it."""

    kf_id: int
    frame_seq: int
    t_ns: int
    T_w_c: NDArray[np.float64]
    landmark_ids: NDArray[np.int64]
    uv: NDArray[np.float64]


class LocalMap:
    """Landmarks and keyframes with ids; landmark ids are dense row indices of the arrays."""

    def __init__(
        self, descriptor_dim: int = 32, descriptor_dtype: type = np.uint8, capacity: int = 4096
    ) -> None:
        self._n = 0
        self.p_w = np.zeros((capacity, 3))
        self.descriptors: NDArray = np.zeros((capacity, descriptor_dim), descriptor_dtype)
        self.colour = np.zeros((capacity, 3), np.uint8)
        self.alive = np.zeros(capacity, bool)
        self.num_obs = np.zeros(capacity, np.int64)  # keyframe observations
        self.last_seen = np.full(capacity, -1, np.int64)  # frame seq last matched
        self.times_visible = np.zeros(capacity, np.int64)  # predicted in view
        self.times_found = np.zeros(capacity, np.int64)  # matched when in view
        self.first_kf = np.full(capacity, -1, np.int64)
        self.keyframes: dict[int, KeyframeRecord] = {}
        # (keyframe ids, landmark id per observation, keyframe row per observation) for covisible_keyframes;
        # made on first use and kept: only a map that takes no keyframes uses it (localisation)
        self._observers: tuple[list[int], NDArray[np.int64], NDArray[np.int64]] | None = None

    def __len__(self) -> int:
        return self._n

    @property
    def num_alive(self) -> int:
        return int(self.alive[: self._n].sum())

    def _grow(self, need: int) -> None:
        cap = self.p_w.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in (
            "p_w",
            "descriptors",
            "colour",
            "alive",
            "num_obs",
            "last_seen",
            "times_visible",
            "times_found",
            "first_kf",
        ):
            old = getattr(self, name)
            arr = np.zeros((new, *old.shape[1:]), old.dtype)
            if name in ("last_seen", "first_kf"):
                arr[:] = -1
            arr[:cap] = old
            setattr(self, name, arr)

    def add_landmarks(
        self, p_w: NDArray, descriptors: NDArray, kf_id: int, frame_seq: int, colour: NDArray | None = None
    ) -> NDArray[np.int64]:
        """Append landmarks; returns their ids."""
        m = p_w.shape[0]
        self._grow(self._n + m)
        ids = np.arange(self._n, self._n + m, dtype=np.int64)
        self.p_w[ids] = p_w
        self.descriptors[ids] = descriptors
        if colour is not None:
            self.colour[ids] = colour
        self.alive[ids] = True
        self.num_obs[ids] = 1
        self.last_seen[ids] = frame_seq
        self.first_kf[ids] = kf_id
        self._n += m
        return ids

    def restore(
        self,
        ids: NDArray[np.int64],
        p_w: NDArray,
        descriptors: NDArray,
        colour: NDArray,
        alive: NDArray[np.bool_],
        keyframes: list[KeyframeRecord],
    ) -> None:
        """Take a saved map's landmarks (ids need not be dense: the rows between stay dead) and keyframes
        (``pipeline/map_import.py``); the statistics start afresh."""
        if self._n or self.keyframes:
            raise ValueError("a map can be restored only into an empty one")
        n = int(ids.max()) + 1 if len(ids) else 0
        self._grow(n)
        self.p_w[ids] = p_w
        self.descriptors[ids] = descriptors
        self.colour[ids] = colour
        self.alive[ids] = alive
        self.num_obs[ids] = 1
        self._n = n
        for kf in keyframes:
            self.keyframes[kf.kf_id] = kf
            self.first_kf[kf.landmark_ids[self.first_kf[kf.landmark_ids] < 0]] = kf.kf_id
        self._observers = None

    def covisible_keyframes(self, ids: NDArray[np.int64], n: int) -> list[int]:
        """The ``n`` keyframes that observe the most of the landmarks ``ids`` (ORB-SLAM's local map: the
        keyframes sharing points with the last frame), most first."""
        if self._observers is None:
            kfs = list(self.keyframes)
            rows = (
                np.concatenate([self.keyframes[k].landmark_ids for k in kfs])
                if kfs
                else np.zeros(0, np.int64)
            )
            cols = np.repeat(np.arange(len(kfs)), [len(self.keyframes[k].landmark_ids) for k in kfs])
            self._observers = (kfs, rows, cols)
        kfs, rows, cols = self._observers
        hit = np.isin(rows, ids)
        counts = np.bincount(cols[hit], minlength=len(kfs))
        order = np.lexsort((np.arange(len(kfs)), -counts))
        return [kfs[i] for i in order[:n] if counts[i] > 0]

    def ids_alive(self) -> NDArray[np.int64]:
        return np.flatnonzero(self.alive[: self._n]).astype(np.int64)

    def local_ids(self, kf_ids: list[int]) -> NDArray[np.int64]:
        """Alive landmarks observed by the given keyframes (the local map)."""
        if not kf_ids:
            return np.zeros(0, np.int64)
        ids = np.unique(
            np.concatenate([self.keyframes[k].landmark_ids for k in kf_ids if k in self.keyframes])
        )
        return ids[self.alive[ids]]

    def remove(self, ids: NDArray) -> None:
        ids = np.asarray(ids, np.int64)
        ids = ids[(ids >= 0) & (ids < self._n)]
        self.alive[ids] = False

    def rescale(self, s: float) -> None:
        """Every landmark and keyframe position times ``s`` (BackendUpdate.scale: a mono-inertial map taken
        to metres, DESIGN.md "Sensor fusion")."""
        self.p_w[: self._n] *= s
        for kf in self.keyframes.values():
            kf.T_w_c = kf.T_w_c.copy()
            kf.T_w_c[:3, 3] *= s

    def apply_update(self, update: BackendUpdate) -> None:
        """Copy the backend's optimised keyframe poses and landmark positions in; drop its outliers."""
        for kf_id, T in zip(update.kf_ids.tolist(), update.T_w_c, strict=True):
            if kf_id in self.keyframes:
                self.keyframes[kf_id].T_w_c = np.array(T)
        ids = update.landmark_ids
        if len(ids):
            ok = (ids >= 0) & (ids < self._n)
            self.p_w[ids[ok]] = update.landmark_p_w[ok]
        self.remove(update.removed_landmark_ids)
