"""Training of a vocabulary tree (notes 7.4.1): hierarchical k-means over descriptors, as DBoW2's
``TemplatedVocabulary::create``.

The training descriptors are split into k clusters, each cluster again into k, down to depth L; a node
whose descriptors are all equal (or that holds at most k distinct ones) stops early. Binary descriptors
are clustered in Hamming space: k-means++ seeding with probability proportional to the distance (DBoW2's
``initiateClustersKMpp``), centres are the bitwise majority of their members (DBoW2's
``FORB::meanValue``: a bit is set when at least half the members set it). Float descriptors use
OpenCV's ``cv2.kmeans`` in L2 with k-means++ centres. After clustering every descriptor is given to
its nearest centre, the rule ``Vocabulary.words_of`` descends by, so a training descriptor's word is
the leaf of its subtree. Then ``idf = log(N / N_w)`` over the N training images (a word no training
image reaches weighs 0, as in DBoW2).

Every random choice comes from a generator seeded by (seed, node), so the same descriptors and seed
give the same tree bit for bit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from slam_service.frontend.vocabulary import Metric, Vocabulary, VocabularyError, metric_of


def _distinct_rows(x: NDArray) -> NDArray[np.int64]:
    """Indices of the first occurrence of each distinct row of x, in row order."""
    rows = np.ascontiguousarray(x).view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).ravel()
    _, first = np.unique(rows, return_index=True)
    return np.sort(first).astype(np.int64)


def _hamming_to(bits: NDArray[np.float32], ones: NDArray[np.float32], centre_bits: NDArray) -> NDArray:
    """(n, m) Hamming distances of n descriptors to m centres, both as 0/1 bit rows: |a| + |c| - 2 a.c
    (exact: every term is an integer below 2^24)."""
    c = centre_bits.astype(np.float32)
    return ones[:, None] + c.sum(axis=1)[None, :] - 2.0 * (bits @ c.T)


def _kmedians_hamming(
    bits: NDArray[np.uint8], k: int, rng: np.random.Generator, max_iterations: int
) -> tuple[NDArray[np.uint8], NDArray[np.int64]]:
    """k clusters of binary descriptors given as (n, 256) bit rows: centres (m, 256) bits (m <= k) and
    each descriptor's nearest centre."""
    n = bits.shape[0]
    fbits = bits.astype(np.float32)
    ones = fbits.sum(axis=1)
    chosen = [int(rng.integers(n))]
    min_d = _hamming_to(fbits, ones, bits[chosen])[:, 0]
    while len(chosen) < k:
        total = float(min_d.sum())
        if total <= 0:  # every descriptor equals a centre already
            break
        # seeding proportional to the distance, not its square: DBoW2's rule for binary descriptors
        i = int(rng.choice(n, p=min_d / total))
        chosen.append(i)
        min_d = np.minimum(min_d, _hamming_to(fbits, ones, bits[[i]])[:, 0])
    centres = bits[chosen]
    labels = np.argmin(_hamming_to(fbits, ones, centres), axis=1)
    for _ in range(max_iterations):
        counts = np.bincount(labels, minlength=centres.shape[0])
        live = np.flatnonzero(counts > 0)
        # per-cluster bit counts as one product with the one-hot labels (exact in float32 below 2^24)
        onehot = np.zeros((centres.shape[0], n), np.float32)
        onehot[labels, np.arange(n)] = 1.0
        sums = onehot @ fbits
        centres = (2.0 * sums[live] >= counts[live, None]).astype(np.uint8)
        new = np.argmin(_hamming_to(fbits, ones, centres), axis=1)
        if new.shape == labels.shape and live.size == counts.size and np.array_equal(new, labels):
            break
        labels = new
    return centres, labels


def _kmeans_l2(
    x: NDArray[np.float32], k: int, seed: int, max_iterations: int
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """k clusters of float descriptors by ``cv2.kmeans`` (k-means++ seeding from OpenCV's RNG, seeded
    here); each descriptor then goes to its nearest centre."""
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, max_iterations, 1e-3)
    _, _, centres = cv2.kmeans(x, k, None, criteria, 1, cv2.KMEANS_PP_CENTERS)
    centres = np.asarray(centres, np.float32)
    d = (x * x).sum(axis=1)[:, None] + (centres * centres).sum(axis=1)[None, :] - 2.0 * (x @ centres.T)
    labels = np.argmin(d, axis=1)
    live = np.flatnonzero(np.bincount(labels, minlength=centres.shape[0]) > 0)
    if live.size < centres.shape[0]:  # an empty cluster is no child
        centres = centres[live]
        labels = np.searchsorted(live, labels)
    return centres, labels


def _node_seed(seed: int, node: int) -> int:
    """A seed for one node's clustering, independent of the order nodes are visited in."""
    return int(np.random.SeedSequence([seed, node]).generate_state(1)[0] & 0x7FFFFFFF)


def train_vocabulary(
    images: Sequence[NDArray],
    *,
    k: int = 10,
    depth: int = 4,
    seed: int = 0,
    max_descriptors: int = 200_000,
    max_iterations: int = 10,
    meta: dict[str, Any] | None = None,
) -> Vocabulary:
    """A vocabulary tree trained on the descriptors of ``images`` (one array per training image, all
    ORB or all SIFT): at most ``max_descriptors`` of them, drawn uniformly with ``seed``, are
    clustered; idf counts every image (module docstring)."""
    if k < 2 or depth < 1:
        raise VocabularyError(f"need k >= 2 and depth >= 1; got k = {k}, depth = {depth}")
    if max_descriptors < k or max_iterations < 1:
        raise VocabularyError(f"need max_descriptors >= k and max_iterations >= 1; got {max_descriptors}")
    nonempty = [d for d in images if d.shape[0] > 0]
    if not nonempty:
        raise VocabularyError("no training descriptors: every training image is empty")
    metric: Metric = metric_of(nonempty[0])
    for i, d in enumerate(images):
        if d.shape[0] and metric_of(d) != metric:
            raise VocabularyError(f"training image {i} has {metric_of(d)} descriptors, image 0 {metric}")
    data = np.concatenate(nonempty)
    if data.shape[0] > max_descriptors:
        pick = np.sort(np.random.default_rng([seed, 0x5EED]).choice(data.shape[0], max_descriptors, False))
        data = data[pick]
    bits = np.unpackbits(data, axis=1) if metric == "hamming" else None

    parent: list[int] = [-1]
    centres: list[NDArray] = [np.zeros(data.shape[1], data.dtype)]
    is_leaf: list[bool] = []
    queue: deque[tuple[int, NDArray[np.int64], int]] = deque([(0, np.arange(data.shape[0]), 0)])
    while queue:  # breadth first: node ids follow levels, a node's children are contiguous
        node, idx, level = queue.popleft()
        distinct = _distinct_rows(data[idx]) if level < depth else np.zeros(1, np.int64)
        if level == depth or distinct.size <= 1:
            is_leaf.append(True)
            continue
        is_leaf.append(False)
        if distinct.size <= k:  # each distinct descriptor becomes a child
            child_centres = data[idx[distinct]]
            if metric == "hamming":
                assert bits is not None
                sub = bits[idx].astype(np.float32)
                labels = np.argmin(_hamming_to(sub, sub.sum(axis=1), bits[idx[distinct]]), axis=1)
            else:
                x, cc = data[idx], child_centres
                d = (x * x).sum(1)[:, None] + (cc * cc).sum(1)[None, :] - 2.0 * (x @ cc.T)
                labels = np.argmin(d, axis=1)
        elif metric == "hamming":
            assert bits is not None
            rng = np.random.default_rng(_node_seed(seed, node))
            centre_bits, labels = _kmedians_hamming(bits[idx], k, rng, max_iterations)
            child_centres = np.packbits(centre_bits, axis=1)
        else:
            child_centres, labels = _kmeans_l2(data[idx], k, _node_seed(seed, node), max_iterations)
        for c in range(child_centres.shape[0]):
            parent.append(node)
            centres.append(np.asarray(child_centres[c], data.dtype))
            queue.append((len(parent) - 1, idx[labels == c], level + 1))

    leaf = np.array(is_leaf)
    word = np.full(len(parent), -1, np.int32)
    word[leaf] = np.arange(int(leaf.sum()), dtype=np.int32)
    vocab = Vocabulary(
        k=k,
        depth=depth,
        metric=metric,
        parent=np.array(parent, np.int32),
        centres=np.stack(centres),
        word=word,
        idf=np.zeros(int(leaf.sum())),
        meta={},
    )
    return Vocabulary(
        k=k,
        depth=depth,
        metric=metric,
        parent=vocab.parent,
        centres=vocab.centres,
        word=word,
        idf=inverse_document_frequency(vocab, images),
        meta={
            **(meta or {}),
            "seed": seed,
            "max_iterations": max_iterations,
            "n_training_images": len(images),
            "n_training_descriptors": int(data.shape[0]),
        },
    )


def inverse_document_frequency(vocab: Vocabulary, images: Sequence[NDArray]) -> NDArray[np.float64]:
    """``idf_w = log(N / N_w)``: N images, N_w of them with word w (0 for a word no image has)."""
    seen = np.zeros(vocab.n_words, np.int64)
    for d in images:
        if d.shape[0]:
            seen[np.unique(vocab.words_of(d))] += 1
    idf = np.zeros(vocab.n_words)
    hit = seen > 0
    idf[hit] = np.log(len(images) / seen[hit])
    return idf
