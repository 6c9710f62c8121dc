"""Data association: descriptor matching with the ratio and mutual checks, windowed search of projected
map points, and KLT optical flow with a forward-backward check (DESIGN.md data flow: frontend.track)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray


class MatchingError(ValueError):
    """Incompatible descriptors or bad parameters."""


@dataclass(frozen=True)
class Matches:
    """Index pairs (query i, train j) with descriptor distances."""

    query: NDArray[np.int64]
    train: NDArray[np.int64]
    distance: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.query.shape[0])


def _empty() -> Matches:
    return Matches(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))


def descriptor_distances(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """All pairwise distances (Na, Nb): Hamming for uint8 (binary) descriptors, L2 for float ones."""
    if a.dtype != b.dtype or a.shape[1:] != b.shape[1:]:
        raise MatchingError(f"descriptor mismatch: {a.dtype}{a.shape[1:]} vs {b.dtype}{b.shape[1:]}")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    if a.dtype == np.uint8:
        # popcount of XOR, 64 bits at a time (numpy >= 2 has bitwise_count)
        if a.shape[1] % 8 == 0:
            a64 = np.ascontiguousarray(a).view(np.uint64)
            b64 = np.ascontiguousarray(b).view(np.uint64)
        else:
            a64, b64 = a, b
        x = np.bitwise_xor(a64[:, None, :], b64[None, :, :])
        return np.bitwise_count(x).sum(axis=2, dtype=np.int64).astype(np.float64)
    aa = (a.astype(np.float64) ** 2).sum(1)[:, None]
    bb = (b.astype(np.float64) ** 2).sum(1)[None, :]
    d2 = np.maximum(aa + bb - 2.0 * a.astype(np.float64) @ b.astype(np.float64).T, 0.0)
    return np.sqrt(d2)


def match_descriptors(
    a: NDArray,
    b: NDArray,
    ratio: float = 0.8,
    mutual: bool = True,
    max_distance: float | None = None,
    allowed: NDArray[np.bool_] | None = None,
) -> Matches:
    """Nearest-neighbour matches from a to b that pass Lowe's ratio test (best < ratio * second best),
    the mutual check (a's best in b has a as its best in a) and an optional absolute distance bound.
    ``allowed`` (Na, Nb) restricts candidates (e.g. to a search window around a prediction)."""
    if not 0.0 < ratio <= 1.0:
        raise MatchingError(f"ratio must be in (0, 1]; got {ratio}")
    D = descriptor_distances(a, b)
    if D.size == 0:
        return _empty()
    if allowed is not None:
        if allowed.shape != D.shape:
            raise MatchingError(f"allowed mask shape {allowed.shape} != {D.shape}")
        D = np.where(allowed, D, np.inf)
    qi = np.arange(D.shape[0])
    if D.shape[1] >= 2:
        two = np.argpartition(D, 1, axis=1)[:, :2]
        d2 = np.take_along_axis(D, two, axis=1)
        swap = d2[:, 1] < d2[:, 0]
        best = np.where(swap, two[:, 1], two[:, 0])
        d_best = np.minimum(d2[:, 0], d2[:, 1])
        d_second = np.maximum(d2[:, 0], d2[:, 1])
        ok = d_best < ratio * d_second
        # an infinite second best (only one candidate in the window) passes the ratio test
        ok |= np.isinf(d_second) & np.isfinite(d_best)
    else:
        best = np.zeros(D.shape[0], np.int64)
        d_best = D[:, 0]
        ok = np.isfinite(d_best)
    ok &= np.isfinite(d_best)
    if max_distance is not None:
        ok &= d_best <= max_distance
    if mutual:
        back = np.argmin(D, axis=0)
        ok &= back[best] == qi
    return Matches(qi[ok].astype(np.int64), best[ok].astype(np.int64), d_best[ok].astype(np.float64))


def match_descriptors_bf(
    a: NDArray, b: NDArray, ratio: float = 0.8, max_distance: float | None = None
) -> Matches:
    """``match_descriptors`` with the ratio and mutual checks, all pairs, by OpenCV's brute-force matcher
    (``cv2.BFMatcher``: Hamming for uint8 descriptors, L2 for float ones): the same checks in C++, for sets
    of thousands of descriptors (a keyframe against a region of the map). Ties between equally distant
    candidates may resolve otherwise than ``match_descriptors``."""
    if not 0.0 < ratio <= 1.0:
        raise MatchingError(f"ratio must be in (0, 1]; got {ratio}")
    if a.dtype != b.dtype or a.shape[1:] != b.shape[1:]:
        raise MatchingError(f"descriptor mismatch: {a.dtype}{a.shape[1:]} vs {b.dtype}{b.shape[1:]}")
    if len(a) == 0 or len(b) == 0:
        return _empty()
    norm = cv2.NORM_HAMMING if a.dtype == np.uint8 else cv2.NORM_L2
    a = np.ascontiguousarray(a if a.dtype == np.uint8 else a.astype(np.float32))
    b = np.ascontiguousarray(b if b.dtype == np.uint8 else b.astype(np.float32))
    matcher = cv2.BFMatcher(norm)
    k = 2 if len(b) >= 2 else 1
    knn = matcher.knnMatch(a, b, k=k)
    qi = np.array([m[0].queryIdx for m in knn], np.int64)
    ti = np.array([m[0].trainIdx for m in knn], np.int64)
    d1 = np.array([m[0].distance for m in knn], np.float64)
    d2 = np.array([m[1].distance if len(m) > 1 else np.inf for m in knn], np.float64)
    ok = (d1 < ratio * d2) | np.isinf(d2)
    if max_distance is not None:
        ok &= d1 <= max_distance
    back = np.full(len(b), -1, np.int64)
    for m in matcher.match(b, a):
        back[m.queryIdx] = m.trainIdx
    ok &= back[ti] == qi
    return Matches(qi[ok], ti[ok], d1[ok])


def window_mask(predicted_uv: NDArray, uv: NDArray, radius: float) -> NDArray[np.bool_]:
    """(Np, N) mask of features within ``radius`` px of each predicted position (guided search)."""
    d2 = ((predicted_uv[:, None, :] - uv[None, :, :]) ** 2).sum(-1)
    return d2 <= radius * radius


def track_klt(
    prev: NDArray[np.uint8],
    curr: NDArray[np.uint8],
    uv_prev: NDArray,
    uv_guess: NDArray | None = None,
    window: int = 21,
    levels: int = 3,
    fb_threshold: float = 1.0,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Pyramidal Lucas-Kanade flow of points from ``prev`` to ``curr`` with a forward-backward check:
    a point is kept when tracking it back lands within ``fb_threshold`` px of where it started."""
    n = uv_prev.shape[0]
    if n == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    p0 = np.ascontiguousarray(uv_prev, np.float32).reshape(-1, 1, 2)
    flags = 0
    p1_init = None
    if uv_guess is not None:
        p1_init = np.ascontiguousarray(uv_guess, np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(
        prev, curr, p0, p1_init, winSize=(window, window), maxLevel=levels, criteria=criteria, flags=flags
    )
    p0r, st_back, _ = cv2.calcOpticalFlowPyrLK(
        curr, prev, p1, None, winSize=(window, window), maxLevel=levels, criteria=criteria
    )
    fb = np.linalg.norm(p0r.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
    h, w = curr.shape[:2]
    uv1 = p1.reshape(-1, 2).astype(np.float64)
    inside = (uv1[:, 0] >= 0) & (uv1[:, 0] <= w - 1) & (uv1[:, 1] >= 0) & (uv1[:, 1] <= h - 1)
    ok = (st.reshape(-1) == 1) & (st_back.reshape(-1) == 1) & (fb < fb_threshold) & inside
    return uv1, ok
