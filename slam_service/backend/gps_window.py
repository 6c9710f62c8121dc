"""The GPS part of the window: the alignment of the map to the fixes' frame, and a robust fix on each
keyframe with one near its time (DESIGN.md, "Sensor fusion"; notes 1.1, 4.3, 6).

Before the alignment: each keyframe is paired with the fix closest to its time within ``max_dt_s``
(decided once fixes or keyframes past that time have arrived); once ``align_min_fixes`` pairs spread
enough that Umeyama's rotation would have a sigma below ``align_max_rot_sigma_deg``, T_e_w is estimated
from the antenna's estimated positions in W and the fixes (SE(3): the map is metric; one refit without
the pairs off by more than the outlier bound), and enters the window as the variable E(0) with a weak
prior, together with the fixes of the window's keyframes (``AlignedGpsFactor``, robust kernel). Every
later keyframe with a fix gets its factor; a keyframe without one (a dropout) gets none.

Why the alignment is a variable of the window and the map stays in W: as with gravity (``inertial``),
the map's W is the first keyframe's camera and every pose of the run lives in it (the tracker's map, its
frames recorded relative to keyframes, the window's anchors); moving W into E means moving all of them in
one step. The fixes need E only in their own factor, so E(0) is one more variable, which every fix keeps
correcting: the anchored keyframes hold W where vision and odometry left it, and the drift of W against
E goes into E(0). Hence the output in E is exported per keyframe: ``T_e_c(k) = T_e_w(k) T_w_c(k)`` with
the alignment's estimate the last time keyframe k was in the window (keyframes before the alignment: its
first estimate), so that each pose is in E as its own fixes placed it (``T_out_w``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.gps import (
    ALIGNMENT_KEY,
    AlignedGpsFactor,
    AlignmentMeasurement,
    AlignmentPrior,
    GpsFix,
    fix_near,
)
from slam_service.backend.factors.kind import pose_sigmas
from slam_service.backend.graph import Batch
from slam_service.config import GpsConfig
from slam_service.eval.alignment import AlignmentError, umeyama
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.messages import GpsSample, TimedSample

FloatArray = NDArray[np.float64]


def rotation_sigma(q_w: ArrayLike, sigma: float) -> float:
    """Umeyama's rotation sigma [rad] to first order, the worst axis: points q (N, 3) centred, fixes of
    isotropic sigma; the rotation's information is sum(|q|^2 I - q q^T) / sigma^2."""
    q = np.asarray(q_w, dtype=np.float64)
    q = q - q.mean(axis=0)
    info = (np.sum(q * q) * np.eye(3) - q.T @ q) / sigma**2
    w = np.linalg.eigvalsh(info)
    return float(np.inf if w[0] <= 0.0 else 1.0 / np.sqrt(w[0]))


class GpsWindow:
    """Fixes, the alignment E(0) and the fixes' factors on the window's keyframes (module docstring)."""

    def __init__(self, config: GpsConfig, T_b_c: ArrayLike) -> None:
        self.config = c = config
        self.kind = AlignedGpsFactor(T_b_c, c.kernel, c.huber_k, c.antenna_b)
        self.prior_kind = AlignmentPrior()
        self._fixes: list[GpsSample] = []
        self._latest_ns: int | None = None  # the newest time the stream has reached
        self.kf_t_ns: dict[int, int] = {}
        self.undecided: list[int] = []  # keyframes whose fix may still arrive
        self.pairs: dict[int, GpsFix] = {}  # kf -> its fix (before and after the alignment)
        self.in_graph: dict[int, GpsFix] = {}  # kf -> the fix with a factor in the window
        self.T_e_w: FloatArray | None = None  # the estimate of E(0)
        self.prior: AlignmentMeasurement | None = None
        self.T_e_w_at: dict[int, FloatArray] = {}  # kf -> E(0)'s estimate when it was last in the window
        self.chi2: dict[int, float] = {}  # kf -> its fix's chi2 at the last estimate it had a factor
        self.alignment: dict[str, Any] = {}
        self.without_fix = 0
        self.received = 0
        self.used = 0

    @property
    def aligned(self) -> bool:
        return self.T_e_w is not None

    def record(self, kf: int, t_ns: int, samples: tuple[TimedSample, ...]) -> None:
        """Keep keyframe ``kf``'s time and the fixes of its interval."""
        self.kf_t_ns[kf] = t_ns
        self.undecided.append(kf)
        for s in samples:
            if isinstance(s, GpsSample) and (not self._fixes or s.t_ns > self._fixes[-1].t_ns):
                self._fixes.append(s)
                self.received += 1
        self._latest_ns = max(t_ns, self._latest_ns or t_ns)

    def _decide(self, window_kfs: set[int]) -> list[int]:
        """Pair the keyframes whose time window of ``max_dt_s`` has passed with their fix; the new pairs."""
        max_dt = int(self.config.max_dt_s * 1e9)
        new: list[int] = []
        keep: list[int] = []
        for k in self.undecided:
            t = self.kf_t_ns[k]
            if self._latest_ns is not None and self._latest_ns < t + max_dt:
                keep.append(k)
                continue
            f = fix_near(self._fixes, t, max_dt)
            if f is None:
                self.without_fix += 1
            elif k in window_kfs or not self.aligned:
                self.pairs[k] = GpsFix(k, f.t_ns, np.asarray(f.p_w, dtype=np.float64), float(f.sigma))
                new.append(k)
        self.undecided = keep
        return new

    def add_keyframe(self, batch: Batch, window_kfs: set[int], T_w_c: Mapping[int, FloatArray]) -> None:
        """Factors of the fixes decided now; the alignment once the pairs are enough (module docstring).
        ``T_w_c``: the current estimates of the keyframes (at least those of the window)."""
        new = self._decide(window_kfs)
        if self.aligned:
            for k in new:
                if k in window_kfs:
                    self._add_fix(batch, k)
            return
        self._try_align(batch, window_kfs, T_w_c)

    def _add_fix(self, batch: Batch, k: int) -> None:
        self.in_graph[k] = self.pairs[k]
        self.used += 1
        batch.add(self.kind, self.pairs[k])

    def _try_align(self, batch: Batch, window_kfs: set[int], T_w_c: Mapping[int, FloatArray]) -> None:
        c = self.config
        ks = [k for k in self.pairs if k in T_w_c]
        if len(ks) < c.align_min_fixes:
            return
        a_w = np.stack([T_w_c[k][:3, :3] @ self.kind.p_c_a + T_w_c[k][:3, 3] for k in ks])
        p_e = np.stack([np.asarray(self.pairs[k].p_e) for k in ks])
        sigma = float(np.sqrt(np.mean([self.pairs[k].sigma ** 2 for k in ks])))
        rot_sigma = rotation_sigma(a_w, sigma)
        if rot_sigma > np.radians(c.align_max_rot_sigma_deg):
            return
        try:
            R, t, _ = umeyama(a_w, p_e, with_scale=False)
            # one refit without the pairs the first fit puts beyond the outlier bound (a jump, multipath)
            r2 = np.sum((a_w @ R.T + t - p_e) ** 2, axis=1) / sigma**2
            inl = r2 <= c.outlier_chi2
            if inl.sum() >= max(3, c.align_min_fixes // 2) and not inl.all():
                R, t, _ = umeyama(a_w[inl], p_e[inl], with_scale=False)
        except AlignmentError:
            return  # collinear so far: wait for more
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        self.T_e_w = T
        batch.values.insert(ALIGNMENT_KEY, pose_to_gtsam(T))
        self.prior = AlignmentMeasurement(
            T.copy(), pose_sigmas(c.align_prior_sigma_rot, c.align_prior_sigma_trans)
        )
        batch.add(self.prior_kind, self.prior)
        for k in ks:
            if k in window_kfs:
                self._add_fix(batch, k)
        first = min(self.kf_t_ns[k] for k in ks)
        self.alignment = {
            "t_ns": max(self.kf_t_ns[k] for k in ks),
            "fixes": len(ks),
            "fixes_outside_bound": int((~inl).sum()),
            "span_s": (max(self.kf_t_ns[k] for k in ks) - first) * 1e-9,
            "rotation_sigma_deg": float(np.degrees(rot_sigma)),
            "T_e_w": T.tolist(),
        }

    def set_estimate(self, values: gtsam.Values, window_kfs: list[int]) -> None:
        """Read E(0) and the fixes' chi2 from the smoother's estimate."""
        if not self.aligned or not values.exists(ALIGNMENT_KEY):
            return
        A = values.atPose3(ALIGNMENT_KEY).matrix()
        self.T_e_w = A
        for k in window_kfs:
            self.T_e_w_at[k] = A
            m = self.in_graph.get(k)
            if m is not None and values.exists(X(k)):
                e = self.kind.residual(values.atPose3(X(k)).matrix(), A, m.p_e)
                self.chi2[k] = float(e @ e) / m.sigma**2

    def forget(self, window_kfs: set[int]) -> None:
        """Keyframes not in ``window_kfs`` left (their fixes' factors went with X(k))."""
        for k in [k for k in self.in_graph if k not in window_kfs]:
            del self.in_graph[k]
        if self.aligned:  # before, every pair waits for the alignment
            for k in [k for k in self.pairs if k not in window_kfs]:
                del self.pairs[k]
        if window_kfs:
            oldest = min(self.kf_t_ns[k] for k in window_kfs) - int(self.config.max_dt_s * 1e9)
            self._fixes = [f for f in self._fixes if f.t_ns >= oldest] or self._fixes[-1:]

    def rebuild(self, batch: Batch, window_kfs: list[int]) -> None:
        """Recovery: E(0) at its estimate with its prior, and the fixes of the window's keyframes."""
        if not self.aligned or self.prior is None:
            return
        assert self.T_e_w is not None
        batch.values.insert(ALIGNMENT_KEY, pose_to_gtsam(self.T_e_w))
        batch.add(self.prior_kind, self.prior)
        for k in window_kfs:
            if k in self.in_graph:
                batch.add(self.kind, self.in_graph[k])

    def T_out_w(self, kf: int) -> FloatArray:
        """The transform that takes keyframe ``kf``'s pose from W to the output frame E (module docstring);
        identity before the alignment."""
        if self.T_e_w is None:
            return np.eye(4)
        first = np.asarray(self.alignment["T_e_w"], dtype=np.float64)
        return self.T_e_w_at.get(kf, first)

    def report(self) -> dict[str, Any]:
        """The alignment (when, from how many fixes, its first and last estimate) and the fixes used and
        rejected (chi2 over ``outlier_chi2`` at the last estimate that had them)."""
        rejected = sum(1 for v in self.chi2.values() if v > self.config.outlier_chi2)
        return {
            "aligned": self.aligned,
            "alignment": self.alignment,
            "T_e_w": self.T_e_w.tolist() if self.T_e_w is not None else None,
            "fixes_received": self.received,
            "fixes_used": self.used,
            "fixes_rejected": rejected,
            "keyframes_without_fix": self.without_fix,
        }
