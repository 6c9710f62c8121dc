"""The wheel-odometry part of the window: one ``OdometryFactor`` between consecutive keyframes (DESIGN.md,
"Sensor fusion"; notes 3.1, 4.2).

Each keyframe brings the odometry samples of its interval (``KeyframeMsg.samples``); the interval from
the previous keyframe of the window is integrated (``integrate_odometry``: the unicycle's arc with the
first-order covariance of the per-sample sigmas, so its noise follows the sample rate) into a
``BetweenFactorPose3`` on the two camera poses. An interval the samples do not cover (a dropout longer
than ``max_gap_s``, a keyframe before the first sample) gets no factor: vision carries it alone. The
factor leaves with its older keyframe (the window removes every factor on X(k)); on a mono rig the chain
of intervals is what gives the map its metric scale (``smoother`` then puts no scale prior).
"""

from __future__ import annotations

import bisect
from collections import Counter
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.odometry import OdometryFactor, OdometryInterval, integrate_odometry
from slam_service.backend.graph import Batch
from slam_service.config import OdometryConfig
from slam_service.messages import OdometrySample, TimedSample

FloatArray = NDArray[np.float64]


class OdometryWindow:
    """Odometry samples, the intervals of the window's keyframes and their factors."""

    def __init__(self, config: OdometryConfig, T_b_c: ArrayLike, T_b_o: ArrayLike | None = None) -> None:
        self.config = config
        self.kind = OdometryFactor(T_b_c, T_b_o)
        self._t: list[int] = []  # sample times, in order
        self._samples: list[OdometrySample] = []
        self.kf_t_ns: dict[int, int] = {}
        self.intervals: dict[int, OdometryInterval] = {}  # kf_j -> the factor's interval i -> j
        self.used = 0
        self.skipped: Counter[str] = Counter()

    def record(self, kf: int, t_ns: int, samples: tuple[TimedSample, ...]) -> None:
        """Keep keyframe ``kf``'s time and the odometry samples of its interval."""
        self.kf_t_ns[kf] = t_ns
        for s in samples:
            if isinstance(s, OdometrySample) and (not self._t or s.t_ns > self._t[-1]):
                self._t.append(s.t_ns)
                self._samples.append(s)

    def samples_between(self, t_i_ns: int, t_j_ns: int) -> list[OdometrySample]:
        """The samples of [t_i, t_j], from the last one at or before t_i (``integrate_odometry``)."""
        a = max(bisect.bisect_right(self._t, t_i_ns) - 1, 0)
        b = bisect.bisect_right(self._t, t_j_ns)
        return self._samples[a:b]

    def _gap_reason(self, samples: list[OdometrySample], t_i: int, t_j: int) -> str | None:
        """Why the samples do not cover [t_i, t_j] (None when they do): none at all, or a step between the
        keyframe stamps and the samples inside longer than ``max_gap_s`` (readings held too long)."""
        if not samples:
            return "no samples"
        t = np.array([s.t_ns for s in samples], dtype=np.int64)
        nodes = np.concatenate([[t_i], t[(t > t_i) & (t < t_j)], [t_j]])
        if np.diff(nodes).max() > self.config.max_gap_s * 1e9:
            return "a gap in the samples"
        return None

    def add_keyframe(self, batch: Batch, kf: int, prev: int | None) -> None:
        """The odometry factor of ``prev`` -> ``kf`` (the previous keyframe of the window), when covered."""
        if prev is None or prev not in self.kf_t_ns:
            return
        t_i, t_j = self.kf_t_ns[prev], self.kf_t_ns[kf]
        samples = self.samples_between(t_i, t_j)
        why = self._gap_reason(samples, t_i, t_j)
        if why is not None:
            self.skipped[why] += 1
            return
        m = OdometryInterval(prev, kf, integrate_odometry(samples, t_i, t_j, self.config))
        self.intervals[kf] = m
        self.used += 1
        batch.add(self.kind, m)

    def motion_since(self, kf: int, t_ns: int) -> tuple[FloatArray, FloatArray] | None:
        """(T_ok_o(t), its 6x6 covariance): the odometry frame's motion from keyframe ``kf`` to ``t_ns`` (at
        or after it, before the next keyframe's interval ends); None when the samples do not cover it."""
        t_k = self.kf_t_ns[kf]
        if t_ns == t_k:
            return np.eye(4), np.zeros((6, 6))
        samples = self.samples_between(t_k, t_ns)
        if t_ns < t_k or self._gap_reason(samples, t_k, t_ns) is not None:
            return None
        d = integrate_odometry(samples, t_k, t_ns, self.config)
        return d.T_oi_oj, d.covariance

    def forget(self, window_kfs: set[int]) -> None:
        """Keyframes not in ``window_kfs`` left (their factors went with X(k)); drop what they need."""
        for j in [j for j, m in self.intervals.items() if m.kf_i not in window_kfs or j not in window_kfs]:
            del self.intervals[j]
        if window_kfs:
            oldest = min(self.kf_t_ns[k] for k in window_kfs)
            a = max(bisect.bisect_right(self._t, oldest) - 1, 0)
            del self._t[:a], self._samples[:a]

    def rebuild(self, batch: Batch, window_kfs: list[int]) -> None:
        """Recovery: the factors of the intervals inside the window."""
        inside = set(window_kfs)
        for j, m in self.intervals.items():
            if j in inside and m.kf_i in inside:
                batch.add(self.kind, m)

    def has_interval(self, kf: int) -> bool:
        """Whether keyframe ``kf`` has an odometry factor from its predecessor."""
        return kf in self.intervals

    def report(self) -> dict[str, Any]:
        """Intervals with a factor, and those without one by reason."""
        return {"intervals_used": self.used, "intervals_skipped": dict(self.skipped)}
