"""The GPS part of the window: the alignment of the map to the fixes' frame, and a robust fix on each
keyframe with one near its time (DESIGN.md, "Sensor fusion"; notes 1.1, 4.3, 6).

Pairs: with odometry, every fix belongs to the keyframe before it, with the antenna moved by the odometry
from the keyframe to the fix's time (a lever arm in that keyframe's camera, the fix's sigma grown by the
motion's), decided when the next keyframe arrives; without odometry a keyframe takes the fix closest to
its time within ``max_dt_s`` (decided once the stream has passed that time). Once ``align_min_fixes``
pairs spread enough that Umeyama's rotation would have a sigma below ``align_max_rot_sigma_deg``, T_e_w
is estimated from the antenna's estimated positions in W and the fixes (SE(3): the map is metric; one
refit without the pairs off by more than the outlier bound) and enters the window as the variable E(0)
with a weak prior, together with the fixes of the window's keyframes (``AlignedGpsFactor``, robust
kernel). Every later pair gets its factor; a keyframe without a fix (a dropout) gets none. When a
keyframe leaves, its fixes stay as information on E(0) alone, its pose held where the window left it
(as the anchors hold it): they are folded, linearised with their kernel weights at the current estimate,
into the prior on E(0), which so summarises every fix that left.

Why the alignment is a variable of the window and the map stays in W: as with gravity (``inertial``),
the map's W is the first keyframe's camera and every pose of the run lives in it (the tracker's map, its
frames recorded relative to keyframes, the window's anchors); moving W into E means moving all of them in
one step. The fixes need E only in their own factor, so E(0) is one more variable, which every fix keeps
correcting, and the map is exported through it: the output in E is the map in W through the latest
estimate of E(0) (``T_out_w``). One transform for all keyframes, not each keyframe's with the alignment
of its own time: the early estimates rest on a few fixes, and a metric map's W drifts slowly (the fixes
in the window pull its poses too, and the anchors carry that on); the commit that chose it has the
figures. The limit of the design: the anchors hold the past where it left the window, so the fixes
correct the drift of W only through the window and E(0), not along the whole trajectory (a global pose
graph over all keyframes and fixes would).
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
from slam_service.backend.graph import Batch, FactorLedger
from slam_service.backend.odometry_window import OdometryWindow
from slam_service.config import GpsConfig
from slam_service.eval.alignment import AlignmentError, umeyama
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import hat
from slam_service.messages import GpsSample, TimedSample

FloatArray = NDArray[np.float64]


def rotation_sigma(q_w: ArrayLike, sigma: float) -> float:
    """Umeyama's rotation sigma [rad] to first order, the worst axis: points q (N, 3) centred, fixes of
    isotropic sigma; the rotation's information is sum(|q|^2 I - q q^T) / sigma^2."""
    q = np.asarray(q_w, dtype=np.float64)
    q = q - q.mean(axis=0)
    info = (np.sum(q * q) * np.eye(3) - q.T @ q) / sigma**2
    w = np.linalg.eigvalsh(info)
    return float(np.inf if w[0] <= 1e-12 * max(w[-1], 0.0) else 1.0 / np.sqrt(w[0]))  # collinear: free


class GpsWindow:
    """Fixes, the alignment E(0) and the fixes' factors on the window's keyframes (module docstring)."""

    def __init__(self, config: GpsConfig, T_b_c: ArrayLike, odometry: OdometryWindow | None = None) -> None:
        self.config = c = config
        self.kind = AlignedGpsFactor(T_b_c, c.kernel, c.huber_k, c.antenna_b)
        self.prior_kind = AlignmentPrior()
        self.odometry = odometry
        self._fixes: list[GpsSample] = []
        self._latest_ns: int | None = None  # the newest time the stream has reached
        self.kf_t_ns: dict[int, int] = {}  # in arrival order
        self.undecided: list[int] = []  # keyframes whose fixes may still arrive
        self.pairs: dict[int, list[GpsFix]] = {}  # kf -> its fixes (kept until the alignment, then in window)
        self.in_graph: dict[int, list[GpsFix]] = {}  # kf -> the fixes with a factor in the window
        self.T_e_w: FloatArray | None = None  # the estimate of E(0)
        self.prior: AlignmentMeasurement | None = None
        self.chi2: dict[tuple[int, int], float] = {}  # (kf, t_ns) -> the fix's chi2 at its last estimate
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

    def _fix(self, kf: int, f: GpsSample) -> GpsFix | None:
        """Fix ``f`` on keyframe ``kf``: moved by the odometry since the keyframe when it is later (None when
        the odometry does not cover it and it is further than ``max_dt_s``)."""
        t_k = self.kf_t_ns[kf]
        p_e, sigma = np.asarray(f.p_w, dtype=np.float64), float(f.sigma)
        if abs(f.t_ns - t_k) <= self.config.max_dt_s * 1e9 and (self.odometry is None or f.t_ns == t_k):
            return GpsFix(kf, f.t_ns, p_e, sigma)
        if self.odometry is None or f.t_ns < t_k:
            return None
        motion = self.odometry.motion_since(kf, f.t_ns)
        if motion is None:
            return GpsFix(kf, f.t_ns, p_e, sigma) if f.t_ns - t_k <= self.config.max_dt_s * 1e9 else None
        dT, C = motion
        kind = self.odometry.kind
        p_o_a = kind.T_o_c[:3, :3] @ self.kind.p_c_a + kind.T_o_c[:3, 3]
        p_c_a = kind.T_c_o[:3, :3] @ (dT[:3, :3] @ p_o_a + dT[:3, 3]) + kind.T_c_o[:3, 3]
        # the fix's sigma grown by the antenna's uncertainty from the keyframe (translation, and rotation
        # through the lever arm), to first order
        var = (np.trace(C[3:, 3:]) + np.trace(C[:3, :3]) * float(p_o_a @ p_o_a)) / 3.0
        return GpsFix(kf, f.t_ns, p_e, float(np.sqrt(sigma**2 + var)), p_c_a)

    def _decide(self, window_kfs: set[int]) -> list[int]:
        """Pair the keyframes whose fixes are all known now (module docstring); those that got fixes."""
        max_dt = int(self.config.max_dt_s * 1e9)
        order = list(self.kf_t_ns)
        new: list[int] = []
        keep: list[int] = []
        for k in self.undecided:
            t = self.kf_t_ns[k]
            i = order.index(k)
            nxt = self.kf_t_ns[order[i + 1]] if i + 1 < len(order) else None
            if self.odometry is not None:
                if nxt is None:
                    keep.append(k)
                    continue
                fixes = [f for f in self._fixes if t - max_dt <= f.t_ns < nxt and (f.t_ns >= t or i == 0)]
            else:
                if self._latest_ns is None or self._latest_ns < t + max_dt:
                    keep.append(k)
                    continue
                near = fix_near(self._fixes, t, max_dt)
                fixes = [near] if near is not None else []
            ms = [m for m in (self._fix(k, f) for f in fixes) if m is not None]
            if not ms:
                self.without_fix += 1
            elif k in window_kfs or not self.aligned:
                self.pairs[k] = ms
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
                    self._add_fixes(batch, k)
            return
        self._try_align(batch, window_kfs, T_w_c)

    def _add_fixes(self, batch: Batch, k: int) -> None:
        self.in_graph[k] = self.pairs[k]
        for m in self.pairs[k]:
            self.used += 1
            batch.add(self.kind, m)

    def _try_align(self, batch: Batch, window_kfs: set[int], T_w_c: Mapping[int, FloatArray]) -> None:
        c = self.config
        ms = [m for k, fixes in self.pairs.items() if k in T_w_c for m in fixes]
        if len(ms) < c.align_min_fixes:
            return
        a_w = np.stack([self.kind.antenna_w(T_w_c[m.kf_id], m) for m in ms])
        p_e = np.stack([np.asarray(m.p_e, dtype=np.float64) for m in ms])
        sigma = float(np.sqrt(np.mean([m.sigma**2 for m in ms])))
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
        sig = pose_sigmas(c.align_prior_sigma_rot, c.align_prior_sigma_trans)
        self.prior = AlignmentMeasurement(T.copy(), np.diag(1.0 / sig**2))
        gone = [m for k, fixes in self.pairs.items() if k not in window_kfs for m in fixes]
        if gone:
            # keyframes that left before the alignment: their fixes go into the prior, as if they left now
            self.used += len(gone)
            self.prior = self._folded(gone, T_w_c)
        batch.add(self.prior_kind, self.prior)
        for k in [k for k in self.pairs if k in window_kfs]:
            self._add_fixes(batch, k)
        self.pairs = {k: v for k, v in self.pairs.items() if k in window_kfs}
        ts = [m.t_ns for m in ms]
        self.alignment = {
            "t_ns": max(self.kf_t_ns[m.kf_id] for m in ms),
            "fixes": len(ms),
            "fixes_outside_bound": int((~inl).sum()),
            "span_s": (max(ts) - min(ts)) * 1e-9,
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
            if k in self.in_graph and values.exists(X(k)):
                T = values.atPose3(X(k)).matrix()
                for m in self.in_graph[k]:
                    e = self.kind.residual(T, A, m)
                    self.chi2[(k, m.t_ns)] = float(e @ e) / m.sigma**2

    def forget(
        self, batch: Batch, ledger: FactorLedger, window_kfs: set[int], T_w_c: Mapping[int, FloatArray]
    ) -> None:
        """Keyframes not in ``window_kfs`` left (their fixes' factors went with X(k)): their fixes are folded
        into the prior on E(0), at the poses ``T_w_c`` they left with (module docstring)."""
        left = [k for k in self.in_graph if k not in window_kfs]
        if left and self.T_e_w is not None and self.prior is not None:
            self.prior = self._folded([m for k in left for m in self.in_graph[k]], T_w_c)
            i = ledger.pop((self.prior_kind.tag, 0, 0))
            if i is not None:
                batch.remove.append(i)
            batch.add(self.prior_kind, self.prior)
        for k in left:
            del self.in_graph[k]
        if self.aligned:  # before, every pair waits for the alignment
            for k in [k for k in self.pairs if k not in window_kfs]:
                del self.pairs[k]
        if window_kfs:
            oldest = min(self.kf_t_ns[k] for k in window_kfs) - int(self.config.max_dt_s * 1e9)
            self._fixes = [f for f in self._fixes if f.t_ns >= oldest] or self._fixes[-1:]

    def _folded(self, ms: list[GpsFix], T_w_c: Mapping[int, FloatArray]) -> AlignmentMeasurement:
        """The prior on E(0) with the fixes ``ms`` added, their poses fixed at ``T_w_c``: one Gauss-Newton
        step of prior plus fixes from the current estimate A, information summed (each fix weighted by its
        kernel at A)."""
        assert self.T_e_w is not None and self.prior is not None
        A = self.T_e_w
        A_g = pose_to_gtsam(A)
        P0 = pose_to_gtsam(np.asarray(self.prior.T_e_w, dtype=np.float64))
        info = np.asarray(self.prior.information, dtype=np.float64).copy()
        g = info @ gtsam.Pose3.Logmap(P0.between(A_g))  # the prior's residual at A (its Jacobian ~ I)
        Ra = A[:3, :3]
        for m in ms:
            a_w = self.kind.antenna_w(T_w_c[m.kf_id], m)
            e = Ra @ a_w + A[:3, 3] - np.asarray(m.p_e, dtype=np.float64)
            H = np.hstack([-Ra @ hat(a_w), Ra])
            w = self.kind.weight(float(np.linalg.norm(e)) / m.sigma) / m.sigma**2
            info += w * H.T @ H
            g += w * H.T @ e
        return AlignmentMeasurement(A_g.retract(-np.linalg.solve(info, g)).matrix(), info)

    def rebuild(self, batch: Batch, window_kfs: list[int]) -> None:
        """Recovery: E(0) at its estimate with its prior, and the fixes of the window's keyframes."""
        if not self.aligned or self.prior is None:
            return
        assert self.T_e_w is not None
        batch.values.insert(ALIGNMENT_KEY, pose_to_gtsam(self.T_e_w))
        batch.add(self.prior_kind, self.prior)
        for k in window_kfs:
            for m in self.in_graph.get(k, []):
                batch.add(self.kind, m)

    def T_out_w(self) -> FloatArray:
        """The transform that takes the map from W to the output frame E: the latest estimate of E(0)
        (module docstring); identity before the alignment."""
        return np.eye(4) if self.T_e_w is None else self.T_e_w.copy()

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
