"""Inverted index: its scores against a brute-force dense L1 score (1 - 0.5 |a - b|_1), the planted
duplicate found first, exclusion, removal and slot reuse, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.frontend import place_index
from slam_service.frontend.place_index import PlaceIndex, PlaceIndexError, l1_score
from slam_service.frontend.vocabulary import BowVector

N_WORDS = 500


def _random_vector(rng: np.random.Generator, n: int = 40) -> BowVector:
    words = np.sort(rng.choice(N_WORDS, n, replace=False)).astype(np.int32)
    weights = rng.random(n) + 0.01
    return BowVector(words, weights / weights.sum())


def _brute_force(q: BowVector, vectors: dict[int, BowVector]) -> dict[int, float]:
    """Dense DBoW2 L1 score of q with every vector (the definition, not the inverted file's min form)."""
    a = q.dense(N_WORDS)
    a = a / np.abs(a).sum()
    out = {}
    for kf, v in vectors.items():
        b = v.dense(N_WORDS)
        out[kf] = 1.0 - 0.5 * np.abs(a - b / np.abs(b).sum()).sum()
    return out


def _ranked(scores: dict[int, float], k: int, exclude: frozenset[int] | set[int] = frozenset()) -> list[int]:
    """The k best ids, ties (to rounding) broken by the lower id; the dense form leaves ~1e-16 for
    vectors sharing no word, which are no match."""
    kept = [(-round(s, 9), kf) for kf, s in scores.items() if kf not in exclude and s > 1e-9]
    return [kf for _, kf in sorted(kept)[:k]]


def test_scores_equal_brute_force_l1() -> None:
    rng = np.random.default_rng(0)
    vectors = {kf: _random_vector(rng) for kf in range(100, 300)}
    index = PlaceIndex(N_WORDS)
    for kf, v in vectors.items():
        index.add(kf, v)
    for _ in range(10):
        q = _random_vector(rng)
        expected = _brute_force(q, vectors)
        got = index.query(q, k=len(vectors))
        assert [m.kf_id for m in got] == _ranked(expected, len(vectors))
        for m in got:
            assert m.score == pytest.approx(expected[m.kf_id], abs=1e-12)
            assert m.score == pytest.approx(l1_score(q, vectors[m.kf_id]), abs=1e-12)


def test_planted_duplicate_comes_first_with_score_one() -> None:
    rng = np.random.default_rng(1)
    index = PlaceIndex(N_WORDS)
    for kf in range(50):
        index.add(kf, _random_vector(rng))
    q = _random_vector(rng)
    # the duplicate is stored with other weights' scale: the index normalises
    index.add(777, BowVector(q.words.copy(), q.weights * 3.0))
    best = index.query(q, k=3)
    assert best[0].kf_id == 777
    assert best[0].score == pytest.approx(1.0, abs=1e-12)
    assert best[1].score < 1.0


def test_exclude_and_k() -> None:
    rng = np.random.default_rng(2)
    vectors = {kf: _random_vector(rng) for kf in range(60)}
    index = PlaceIndex(N_WORDS)
    for kf, v in vectors.items():
        index.add(kf, v)
    q = vectors[10]
    expected = _brute_force(q, vectors)
    exclude = {10, *_ranked(expected, 3, {10})[:2], 12345}  # an id not in the index is ignored
    got = index.query(q, k=5, exclude=exclude)
    assert len(got) == 5
    assert [m.kf_id for m in got] == _ranked(expected, 5, exclude)


def test_remove_and_reuse_of_slots() -> None:
    rng = np.random.default_rng(3)
    vectors = {kf: _random_vector(rng) for kf in range(80)}
    index = PlaceIndex(N_WORDS)
    for kf, v in vectors.items():
        index.add(kf, v)
    for kf in range(0, 80, 3):
        index.remove(kf)
        del vectors[kf]
    for kf in range(1000, 1010):  # these take the freed slots
        vectors[kf] = _random_vector(rng)
        index.add(kf, vectors[kf])
    assert len(index) == len(vectors)
    q = vectors[1003]
    got = index.query(q, k=len(vectors))
    expected = _brute_force(q, vectors)
    assert [m.kf_id for m in got] == _ranked(expected, len(vectors))
    assert all(m.kf_id in vectors for m in got)
    assert got[0].kf_id == 1003


def test_adds_and_removes_across_merges(monkeypatch: pytest.MonkeyPatch) -> None:
    # a small merge bound: the flat part is merged into the main part every few keyframes
    monkeypatch.setattr(place_index, "_MIN_MERGE", 150)
    rng = np.random.default_rng(4)
    index = PlaceIndex(N_WORDS)
    vectors: dict[int, BowVector] = {}
    next_id = 0
    for step in range(300):
        if vectors and rng.random() < 0.3:
            kf = int(rng.choice(sorted(vectors)))
            index.remove(kf)
            del vectors[kf]
        else:
            vectors[next_id] = _random_vector(rng, int(rng.integers(5, 40)))
            index.add(next_id, vectors[next_id])
            next_id += 1
        if step % 10 == 0 and vectors:
            q = vectors[int(rng.choice(sorted(vectors)))] if rng.random() < 0.5 else _random_vector(rng)
            expected = _brute_force(q, vectors)
            got = index.query(q, k=len(vectors))
            assert [m.kf_id for m in got] == _ranked(expected, len(vectors))
            for m in got:
                assert m.score == pytest.approx(expected[m.kf_id], abs=1e-12)
    assert index._slots.shape[0] > 0  # merges happened
    assert len(index) == len(vectors)


def test_no_shared_word_no_match() -> None:
    index = PlaceIndex(N_WORDS)
    index.add(1, BowVector(np.array([1, 2], np.int32), np.array([0.5, 0.5])))
    assert index.query(BowVector(np.array([3], np.int32), np.array([1.0])), k=5) == []
    assert index.query(BowVector(np.zeros(0, np.int32), np.zeros(0)), k=5) == []


def test_equal_scores_lower_id_first() -> None:
    index = PlaceIndex(N_WORDS)
    v = BowVector(np.array([4, 9], np.int32), np.array([0.5, 0.5]))
    for kf in (30, 10, 20):
        index.add(kf, v)
    assert [m.kf_id for m in index.query(v, k=2)] == [10, 20]


def test_errors_name_the_problem() -> None:
    index = PlaceIndex(N_WORDS)
    v = BowVector(np.array([1, 2], np.int32), np.array([0.5, 0.5]))
    index.add(1, v)
    with pytest.raises(PlaceIndexError, match="keyframe 1 is already in the index"):
        index.add(1, v)
    with pytest.raises(PlaceIndexError, match="keyframe 2 is not in the index"):
        index.remove(2)
    with pytest.raises(PlaceIndexError, match="word ids must increase strictly"):
        index.add(2, BowVector(np.array([2, 1], np.int32), np.array([0.5, 0.5])))
    with pytest.raises(PlaceIndexError, match="word ids must increase strictly"):
        index.query(BowVector(np.array([N_WORDS], np.int32), np.array([1.0])), k=1)
    with pytest.raises(PlaceIndexError, match="weights must be positive"):
        index.add(3, BowVector(np.array([1, 2], np.int32), np.array([1.0, 0.0])))
    with pytest.raises(PlaceIndexError, match="k must be >= 1"):
        index.query(v, k=0)
