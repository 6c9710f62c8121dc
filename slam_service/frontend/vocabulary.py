"""A vocabulary of visual words (notes 7.4.1, bag of visual words): a tree of cluster centres made by
hierarchical k-means (branching factor k, depth L, as DBoW2), whose leaves are the words, with tf-idf
weights.

An image's descriptors descend the tree level by level, all of them at once as arrays: at each level a
descriptor moves to the nearest of its node's children (Hamming distance for binary ORB descriptors, L2
for float SIFT ones). Its leaf is its word. The image's bag of words is the histogram of its words
weighted by tf-idf (``tf = n_iw / n_i``, ``idf = log(N / N_w)`` over the N training images, as DBoW2's
``TF_IDF``), normalised to unit L1 norm for the L1 score of ``place_index``.

Training is in ``vocabulary_training``; the file format in ``vocabulary_file``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np
from numpy.typing import NDArray

Metric = Literal["hamming", "l2"]

BINARY_BYTES: Final = 32  # ORB: 256 bits
FLOAT_DIM: Final = 128  # SIFT

# popcount of every byte value: the Hamming distance of two packed descriptors is the sum over their bytes
# of POPCOUNT[a ^ b]
POPCOUNT: Final = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1).astype(np.int32)


class VocabularyError(ValueError):
    """An invalid vocabulary, training set or descriptor array (the message says what is wrong)."""


@dataclass(frozen=True, eq=False)
class BowVector:
    """A sparse bag-of-words vector: word ids in increasing order and their tf-idf weights (> 0, summing
    to 1, or both empty for an image without a weighted word)."""

    words: NDArray[np.int32]
    weights: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.words.shape[0])

    def dense(self, n_words: int) -> NDArray[np.float64]:
        """The vector as a dense (n_words,) array (for checks; the index never densifies)."""
        out = np.zeros(n_words)
        out[self.words] = self.weights
        return out


def metric_of(descriptors: NDArray) -> Metric:
    """hamming for (N, 32) uint8 descriptors, l2 for (N, 128) float32 ones; VocabularyError otherwise."""
    if descriptors.ndim == 2 and descriptors.dtype == np.uint8 and descriptors.shape[1] == BINARY_BYTES:
        return "hamming"
    if descriptors.ndim == 2 and descriptors.dtype == np.float32 and descriptors.shape[1] == FLOAT_DIM:
        return "l2"
    raise VocabularyError(
        f"descriptors must be (N, {BINARY_BYTES}) uint8 (ORB) or (N, {FLOAT_DIM}) float32 (SIFT); "
        f"got shape {descriptors.shape} {descriptors.dtype}"
    )


def children_table(parent: NDArray[np.int32], k: int) -> NDArray[np.int32]:
    """(n_nodes, k) children of every node (-1 where a node has fewer than k), from each node's parent
    (the root, node 0, has parent -1). Children keep their node order, which training made their
    cluster order."""
    n = parent.shape[0]
    table = np.full((n, k), -1, np.int32)
    child = np.flatnonzero(parent >= 0)
    par = parent[child].astype(np.int64)
    if child.size:
        # rank of each child among its parent's (children are listed in node order)
        order = np.lexsort((child, par))
        par_sorted = par[order]
        first = np.searchsorted(par_sorted, par_sorted, side="left")
        rank = np.arange(child.size) - first
        if rank.max() >= k:
            raise VocabularyError(f"a node has more than k = {k} children")
        table[par_sorted, rank] = child[order]
    return table


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """A vocabulary tree: node 0 is the root (no centre), ``parent[i]`` the parent of node i,
    ``centres[i]`` its cluster centre (packed bits or floats), ``word[i]`` the word of a leaf (-1 for
    inner nodes) and ``idf[w]`` the weight of word w. ``meta`` records how it was made (the features it
    expects, the training set, the seed)."""

    k: int
    depth: int
    metric: Metric
    parent: NDArray[np.int32]
    centres: NDArray
    word: NDArray[np.int32]
    idf: NDArray[np.float64]
    meta: dict[str, Any] = field(default_factory=dict)
    children: NDArray[np.int32] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "children", children_table(self.parent, self.k))

    @property
    def n_words(self) -> int:
        return int(self.idf.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.parent.shape[0])

    def words_of(self, descriptors: NDArray) -> NDArray[np.int32]:
        """The word of each descriptor (N,): every descriptor descends from the root to a leaf, all of
        them one level at a time."""
        if metric_of(descriptors) != self.metric:
            raise VocabularyError(
                f"this vocabulary is for {self.metric} descriptors; got shape {descriptors.shape} "
                f"{descriptors.dtype}"
            )
        node = np.zeros(descriptors.shape[0], np.int64)
        for _ in range(self.depth):
            kids = self.children[node]  # (N, k)
            inner = kids[:, 0] >= 0
            if not inner.any():
                break
            idx = np.flatnonzero(inner)
            kids_in = kids[idx]
            cand = self.centres[np.maximum(kids_in, 0)]  # (n, k, D)
            d = descriptors[idx][:, None, :]
            if self.metric == "hamming":
                dist = POPCOUNT[np.bitwise_xor(d, cand)].sum(axis=2)
            else:
                diff = cand - d
                dist = np.einsum("nkd,nkd->nk", diff, diff)
            # a missing child is never the nearest
            dist = np.where(kids_in >= 0, dist, np.inf)
            # argmin takes the first of equal distances: the same rule as training's assignment
            node[idx] = kids_in[np.arange(idx.size), np.argmin(dist, axis=1)]
        words = self.word[node]
        if (words < 0).any():
            raise VocabularyError("a descriptor ended at an inner node: the tree is malformed")
        return words.astype(np.int32)

    def transform(self, descriptors: NDArray) -> BowVector:
        """The tf-idf bag of words of one image's descriptors, L1-normalised (notes 7.4.1: the image's
        histogram of words)."""
        if descriptors.shape[0] == 0:
            return BowVector(np.zeros(0, np.int32), np.zeros(0))
        counts = np.bincount(self.words_of(descriptors), minlength=self.n_words)
        weights = counts / descriptors.shape[0] * self.idf
        words = np.flatnonzero(weights > 0).astype(np.int32)
        w = weights[words]
        total = w.sum()
        if total <= 0:
            return BowVector(np.zeros(0, np.int32), np.zeros(0))
        return BowVector(words, w / total)
