"""Matching against OpenCV's brute-force matcher and KLT against a known image shift."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slam_service.frontend.matching import (
    MatchingError,
    descriptor_distances,
    match_descriptors,
    match_descriptors_bf,
    track_klt,
    window_mask,
)


def test_hamming_and_l2_distances_match_opencv() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (50, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (60, 32), dtype=np.uint8)
    D = descriptor_distances(a, b)
    for m in cv2.BFMatcher(cv2.NORM_HAMMING).match(a, b):
        assert D[m.queryIdx, m.trainIdx] == m.distance
        assert D[m.queryIdx].min() == m.distance
    fa = rng.random((40, 128)).astype(np.float32)
    fb = rng.random((30, 128)).astype(np.float32)
    D = descriptor_distances(fa, fb)
    for m in cv2.BFMatcher(cv2.NORM_L2).match(fa, fb):
        assert D[m.queryIdx, m.trainIdx] == pytest.approx(m.distance, rel=1e-5)


def test_ratio_and_mutual_checks_agree_with_opencv_knn() -> None:
    rng = np.random.default_rng(1)
    b = rng.integers(0, 256, (200, 32), dtype=np.uint8)
    a = b[:120].copy()
    flip = rng.random(a.shape) < 0.05  # noisy copies of the first 120
    a[flip] ^= np.uint8(0x10)
    ours = match_descriptors(a, b, ratio=0.8, mutual=False)
    knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a, b, k=2)
    ref = {m.queryIdx: m.trainIdx for m, n in knn if m.distance < 0.8 * n.distance}
    assert dict(zip(ours.query.tolist(), ours.train.tolist(), strict=True)) == ref
    mutual = match_descriptors(a, b, ratio=0.8, mutual=True)
    cross = {m.queryIdx: m.trainIdx for m in cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(a, b)}
    for q, t in zip(mutual.query.tolist(), mutual.train.tolist(), strict=True):
        assert cross.get(q) == t
    assert np.mean(mutual.train == mutual.query) > 0.95


def test_window_restricts_candidates() -> None:
    rng = np.random.default_rng(2)
    d = rng.integers(0, 256, (10, 32), dtype=np.uint8)
    uv = rng.uniform(0, 100, (10, 2))
    pred = uv + 1.0
    allowed = window_mask(pred, uv, 2.0)
    m = match_descriptors(d, d, allowed=allowed)
    np.testing.assert_array_equal(m.query, m.train)
    far = window_mask(uv + 50.0, uv, 2.0)
    assert len(match_descriptors(d, d, allowed=far & ~np.eye(10, dtype=bool))) <= 10


def test_klt_recovers_known_shift() -> None:
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur((rng.random((200, 260)) * 255).astype(np.uint8), (0, 0), 2.0)
    shift = np.array([3.4, -2.2])
    M = np.array([[1, 0, shift[0]], [0, 1, shift[1]]], np.float64)
    moved = cv2.warpAffine(base, M, (260, 200), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    pts = rng.uniform(40, 160, (100, 2))
    uv1, ok = track_klt(base, moved, pts)
    assert ok.mean() > 0.9
    err = np.linalg.norm(uv1[ok] - (pts[ok] + shift), axis=1)
    assert np.median(err) < 0.1


def test_mismatched_descriptors_raise() -> None:
    with pytest.raises(MatchingError, match="mismatch"):
        descriptor_distances(np.zeros((2, 32), np.uint8), np.zeros((2, 128), np.float32))


@pytest.mark.parametrize("binary", [True, False])
def test_the_brute_force_matcher_equals_ours(binary: bool) -> None:
    """OpenCV's BFMatcher with the same ratio and mutual checks gives our numpy matcher's matches."""
    rng = np.random.default_rng(11)
    if binary:
        b = rng.integers(0, 256, (600, 32), dtype=np.uint8)
        a = b[rng.permutation(600)[:300]].copy()
        a ^= np.packbits(rng.random((300, 256)) < 0.05, axis=1)
        a = np.concatenate([a, rng.integers(0, 256, (100, 32), dtype=np.uint8)])
        bound = 80.0
    else:
        b = rng.normal(size=(600, 128)).astype(np.float32)
        a = (b[rng.permutation(600)[:300]] + 0.2 * rng.normal(size=(300, 128))).astype(np.float32)
        a = np.concatenate([a, rng.normal(size=(100, 128)).astype(np.float32)])
        bound = 8.0
    ours = match_descriptors(a, b, ratio=0.8, mutual=True, max_distance=bound)
    bf = match_descriptors_bf(a, b, ratio=0.8, max_distance=bound)
    assert len(ours) > 250
    np.testing.assert_array_equal(bf.query, ours.query)
    np.testing.assert_array_equal(bf.train, ours.train)
    np.testing.assert_allclose(bf.distance, ours.distance, rtol=1e-5)
    assert len(match_descriptors_bf(a[:0], b)) == 0
