"""An inverted index over keyframes' bags of words (notes 7.4.1: "compute histogram similarity score for
each location in the database").

The histogram similarity is DBoW2's L1 score, ``s(v1, v2) = 1 - 0.5 |v1/|v1| - v2/|v2||_1`` in [0, 1].
For L1-normalised non-negative vectors ``|a - b| = a + b - 2 min(a, b)``, so the score is
``sum_w min(v1_w, v2_w)`` over the words both vectors have: a query only visits the inverted file's
lists of its own words (keyframes that share no word with it score 0 and are not returned).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from slam_service.frontend.vocabulary import BowVector


class PlaceIndexError(ValueError):
    """A keyframe added twice, removed without being there, or an invalid query."""


@dataclass(frozen=True)
class PlaceMatch:
    """A keyframe found by a query and its L1 score (1: the same bag of words)."""

    kf_id: int
    score: float


class _Postings:
    """One word's list of (keyframe slot, weight), in arrays that grow by doubling."""

    __slots__ = ("n", "slots", "weights")

    def __init__(self) -> None:
        self.n = 0
        self.slots = np.zeros(4, np.int64)
        self.weights = np.zeros(4)

    def append(self, slot: int, weight: float) -> None:
        if self.n == self.slots.shape[0]:
            self.slots = np.concatenate([self.slots, np.zeros_like(self.slots)])
            self.weights = np.concatenate([self.weights, np.zeros_like(self.weights)])
        self.slots[self.n] = slot
        self.weights[self.n] = weight
        self.n += 1

    def discard(self, slot: int) -> None:
        # the last entry takes the removed one's place: order within a list does not matter
        i = int(np.flatnonzero(self.slots[: self.n] == slot)[0])
        self.n -= 1
        self.slots[i] = self.slots[self.n]
        self.weights[i] = self.weights[self.n]


class PlaceIndex:
    """Keyframes' bags of words in an inverted file, queried by L1 score (module docstring)."""

    def __init__(self, n_words: int) -> None:
        if n_words < 1:
            raise PlaceIndexError(f"n_words must be >= 1, got {n_words}")
        self.n_words = n_words
        self._postings: dict[int, _Postings] = {}
        self._slot_of: dict[int, int] = {}  # keyframe id -> dense slot of the score array
        self._kf_of_slot: list[int] = []  # -1 for a freed slot
        self._free: list[int] = []
        self._vectors: dict[int, BowVector] = {}

    def __len__(self) -> int:
        return len(self._slot_of)

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._slot_of

    def add(self, kf_id: int, vector: BowVector) -> None:
        """Index keyframe ``kf_id`` by its bag of words (normalised to unit L1 norm here if it is not)."""
        if kf_id in self._slot_of:
            raise PlaceIndexError(f"keyframe {kf_id} is already in the index")
        vector = self._normalised(vector)
        if self._free:
            slot = self._free.pop()
            self._kf_of_slot[slot] = kf_id
        else:
            slot = len(self._kf_of_slot)
            self._kf_of_slot.append(kf_id)
        self._slot_of[kf_id] = slot
        self._vectors[kf_id] = vector
        for w, x in zip(vector.words.tolist(), vector.weights.tolist(), strict=True):
            p = self._postings.get(w)
            if p is None:
                p = self._postings[w] = _Postings()
            p.append(slot, x)

    def remove(self, kf_id: int) -> None:
        """Take keyframe ``kf_id`` out of the index."""
        slot = self._slot_of.pop(kf_id, None)
        if slot is None:
            raise PlaceIndexError(f"keyframe {kf_id} is not in the index")
        for w in self._vectors.pop(kf_id).words.tolist():
            self._postings[w].discard(slot)
        self._kf_of_slot[slot] = -1
        self._free.append(slot)

    def query(self, vector: BowVector, k: int, exclude: Collection[int] = ()) -> list[PlaceMatch]:
        """The ``k`` best keyframes by L1 score with ``vector``, best first (equal scores: lower
        keyframe id first), leaving out the ids in ``exclude`` and keyframes sharing no word."""
        if k < 1:
            raise PlaceIndexError(f"k must be >= 1, got {k}")
        vector = self._normalised(vector)
        lists = [self._postings.get(w) for w in vector.words.tolist()]
        used = [(p, x) for p, x in zip(lists, vector.weights.tolist(), strict=True) if p is not None and p.n]
        if not used:
            return []
        slots = np.concatenate([p.slots[: p.n] for p, _ in used])
        weights = np.concatenate([p.weights[: p.n] for p, _ in used])
        q = np.repeat([x for _, x in used], [p.n for p, _ in used])
        scores = np.bincount(slots, weights=np.minimum(q, weights), minlength=len(self._kf_of_slot))
        for kf in exclude:
            s = self._slot_of.get(kf)
            if s is not None:
                scores[s] = 0.0
        hit = np.flatnonzero(scores > 0)
        if hit.size > k:
            # the k-th best score; every slot at least that good is a candidate, ties resolved below
            kth = np.partition(scores[hit], hit.size - k)[hit.size - k]
            hit = hit[scores[hit] >= kth]
        kf_ids = np.array([self._kf_of_slot[s] for s in hit.tolist()], np.int64)
        order = np.lexsort((kf_ids, -scores[hit]))[:k]
        return [PlaceMatch(int(kf_ids[i]), float(scores[hit[i]])) for i in order]

    def vector(self, kf_id: int) -> BowVector:
        """The bag of words keyframe ``kf_id`` was added with."""
        try:
            return self._vectors[kf_id]
        except KeyError:
            raise PlaceIndexError(f"keyframe {kf_id} is not in the index") from None

    def _normalised(self, vector: BowVector) -> BowVector:
        """``vector`` checked and scaled to unit L1 norm (the min form of the score needs it)."""
        w = vector.words
        if w.shape != vector.weights.shape or w.ndim != 1:
            raise PlaceIndexError("a bag of words needs one weight per word")
        if w.size and (int(w.min()) < 0 or int(w.max()) >= self.n_words or (np.diff(w) <= 0).any()):
            raise PlaceIndexError(f"word ids must increase strictly within 0 .. {self.n_words - 1}")
        if w.size and not (vector.weights > 0).all():
            raise PlaceIndexError("bag-of-words weights must be positive")
        if not w.size:
            return vector
        return BowVector(w, vector.weights / vector.weights.sum())


def l1_score(a: BowVector, b: BowVector) -> float:
    """DBoW2's L1 score of two bags of words, ``1 - 0.5 |a/|a| - b/|b||_1`` (the same as the index's)."""
    if not len(a) or not len(b):
        return 0.0
    common, ia, ib = np.intersect1d(a.words, b.words, assume_unique=True, return_indices=True)
    if not common.size:
        return 0.0
    return float(np.minimum(a.weights[ia] / a.weights.sum(), b.weights[ib] / b.weights.sum()).sum())
