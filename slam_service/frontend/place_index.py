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

# postings the flat part may hold before it is merged: a query scans them all, a merge copies the main part
# (about 50 keyframes of 1000 words between merges)
_MIN_MERGE = 50_000


class PlaceIndexError(ValueError):
    """A keyframe added twice, removed without being there, or an invalid query."""


@dataclass(frozen=True)
class PlaceMatch:
    """A keyframe found by a query and its L1 score (1: the same bag of words)."""

    kf_id: int
    score: float


class PlaceIndex:
    """Keyframes' bags of words in an inverted file, queried by L1 score (module docstring).

    The inverted file is two parts. The main part is one array of postings (keyframe slot, weight)
    sorted by word, with each word's start (a CSR layout), so that a query gathers all its words' lists
    with a few array operations instead of a loop over its words. Keyframes added since the last merge
    wait in a small flat part that a query scans whole. The flat part is merged into the main one (a
    linear merge of two word-sorted arrays) when it holds more than ``_MIN_MERGE`` postings; a removed
    keyframe's postings in the main part are dropped at the next merge and count 0 until then (its slot
    is reused only after it)."""

    def __init__(self, n_words: int) -> None:
        if n_words < 1:
            raise PlaceIndexError(f"n_words must be >= 1, got {n_words}")
        self.n_words = n_words
        self._slot_of: dict[int, int] = {}  # keyframe id -> dense slot of the score array
        self._kf_of_slot: list[int] = []  # -1 for a free or dead slot
        self._free: list[int] = []
        self._vectors: dict[int, BowVector] = {}
        # main part: postings sorted by word; word w's are [start[w], start[w + 1])
        self._words = np.zeros(0, np.int32)
        self._slots = np.zeros(0, np.int32)
        self._weights = np.zeros(0)
        self._start = np.zeros(n_words + 1, np.int64)
        self._dead: set[int] = set()  # removed slots still in the main part
        # flat part: the vectors of the keyframes added since the last merge, by slot
        self._recent: dict[int, BowVector] = {}
        self._recent_postings = 0
        self._flat: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (words, slots, weights)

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
        self._recent[slot] = vector
        self._recent_postings += len(vector)
        self._flat = None
        if self._recent_postings > _MIN_MERGE:
            self._merge()

    def remove(self, kf_id: int) -> None:
        """Take keyframe ``kf_id`` out of the index."""
        slot = self._slot_of.pop(kf_id, None)
        if slot is None:
            raise PlaceIndexError(f"keyframe {kf_id} is not in the index")
        del self._vectors[kf_id]
        self._kf_of_slot[slot] = -1
        if slot in self._recent:
            self._recent_postings -= len(self._recent.pop(slot))
            self._flat = None
            self._free.append(slot)
        else:  # in the main part until the next merge
            self._dead.add(slot)

    def query(self, vector: BowVector, k: int, exclude: Collection[int] = ()) -> list[PlaceMatch]:
        """The ``k`` best keyframes by L1 score with ``vector``, best first (equal scores: lower
        keyframe id first), leaving out the ids in ``exclude`` and keyframes sharing no word."""
        if k < 1:
            raise PlaceIndexError(f"k must be >= 1, got {k}")
        vector = self._normalised(vector)
        if not len(vector):
            return []
        n_slots = len(self._kf_of_slot)
        qw, qx = vector.words, vector.weights
        # main part: the postings of the query's words, gathered as one index array
        first = self._start[qw]
        count = self._start[qw + 1] - first
        total = int(count.sum())
        scores = np.zeros(n_slots)
        if total:
            # position of each gathered posting: its word's start plus its rank within the word
            at = np.repeat(first - (np.cumsum(count) - count), count) + np.arange(total)
            clipped = np.minimum(self._weights[at], np.repeat(qx, count))
            scores += np.bincount(self._slots[at], weights=clipped, minlength=n_slots)
        # flat part: every recent posting whose word the query has
        words, slots, weights = self._flat_part()
        if words.size:
            pos = np.minimum(np.searchsorted(qw, words), qw.size - 1)
            hit = qw[pos] == words
            clipped = np.minimum(weights[hit], qx[pos[hit]])
            scores += np.bincount(slots[hit], weights=clipped, minlength=n_slots)
        for dead in self._dead:
            scores[dead] = 0.0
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

    def _flat_part(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The recent postings as (words, slots, weights) arrays, made once after each change."""
        if self._flat is None:
            vs = list(self._recent.items())
            self._flat = (
                np.concatenate([v.words for _, v in vs]) if vs else np.zeros(0, np.int32),
                np.concatenate([np.full(len(v), s, np.int32) for s, v in vs])
                if vs
                else np.zeros(0, np.int32),
                np.concatenate([v.weights for _, v in vs]) if vs else np.zeros(0),
            )
        return self._flat

    def _merge(self) -> None:
        """The flat part merged into the main part, the dead slots' postings dropped and freed."""
        words, slots, weights = self._flat_part()
        order = np.lexsort((slots, words))  # word-sorted like the main part (then by slot: deterministic)
        words, slots, weights = words[order], slots[order], weights[order]
        if self._dead:
            keep = ~np.isin(self._slots, np.fromiter(self._dead, np.int32, len(self._dead)))
            main = (self._words[keep], self._slots[keep], self._weights[keep])
        else:
            main = (self._words, self._slots, self._weights)
        # each new posting goes after the main part's postings of the same word
        at = np.searchsorted(main[0], words, side="right")
        self._words = np.insert(main[0], at, words)
        self._slots = np.insert(main[1], at, slots)
        self._weights = np.insert(main[2], at, weights)
        self._start = np.concatenate([[0], np.cumsum(np.bincount(self._words, minlength=self.n_words))])
        self._free.extend(sorted(self._dead))
        self._dead.clear()
        self._recent.clear()
        self._recent_postings = 0
        self._flat = None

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
