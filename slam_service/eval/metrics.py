"""Trajectory error metrics: APE, RPE and KITTI drift.

Definitions follow evo 1.38.1 (``evo/core/metrics.py``) so that its figures are reproduced:

- APE: ``E_i = P_est,i^-1 P_ref,i``; the translation part is ``|p_est,i - p_ref,i|``.
- RPE: ``E_ij = (P_ref,i^-1 P_ref,j)^-1 (P_est,i^-1 P_est,j)`` over index pairs (i, j) chosen by a
  delta in frames (``f``) or metres of path (``m``), on the estimate's path as evo does by default
  (``pairs_from="reference"`` = evo's ``--pairs_from_reference``).
- Pose relations: translation part [m]; rotation part ``|R_E - I|_F``; rotation angle [rad, deg] of
  the nearest rotation to ``R_E`` (scipy's ``from_matrix`` projects it, too); full ``|E - I_4|_F``.
- Statistics: rmse, mean, median, population std, min, max, sse (sum of squares).

Pairings (``pairing``): ``"evo"`` (default) is evo 1.38.1. ``"evo2018"`` is evo as of Feb 2018, which
wrote the archives in ``reference_trajectories/res_files``: consecutive metre pairs start at the
first pose whose accumulated path reaches delta (1.38.1 also has the pair that starts at pose 0),
and all-pairs metre search is its bounded binary search on the path length. :func:`kitti_drift` is
the KITTI odometry devkit's segment evaluation; :func:`mean_rpe_per_length` is evo's former
``evo_rpe-for-each`` (mode path).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum, unique
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from slam_service.eval.alignment import Alignment, AlignMethod
from slam_service.eval.alignment import align as align_trajectory
from slam_service.geometry.lie import is_se3, se3_inverse, so3_log
from slam_service.geometry.rotations import project_to_so3
from slam_service.messages import Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
DeltaUnit = Literal["f", "m"]
Pairing = Literal["evo", "evo2018"]
PairsFrom = Literal["estimate", "reference"]

#: Largest accepted ``max|R^T R - I|`` of an input pose (files carry 6-9 digits).
POSE_TOL = 1e-4
# Products of a few such poses stay within this; only used to skip geometry's strict default check.
_PRODUCT_TOL = 1e-2
#: KITTI devkit: a segment starts every this many frames.
KITTI_STEP_FRAMES = 10
#: KITTI devkit lengths [m], used when the reference path is long enough.
KITTI_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)


class MetricsError(ValueError):
    """Bad input to a metric (lengths, poses, delta) or a delta that yields no pose pairs."""


@unique
class PoseRelation(Enum):
    """Which part of the error pose E is measured (evo's ``PoseRelation``)."""

    translation_part = "translation part"
    rotation_part = "rotation part"
    rotation_angle_rad = "rotation angle in radians"
    rotation_angle_deg = "rotation angle in degrees"
    full = "full transformation"

    @property
    def unit(self) -> str:
        return {
            "translation part": "m",
            "rotation angle in radians": "rad",
            "rotation angle in degrees": "deg",
        }.get(self.value, "none")


@unique
class Statistic(Enum):
    """Statistics of an error array (evo's ``StatisticsType``)."""

    rmse = "rmse"
    mean = "mean"
    median = "median"
    std = "std"
    min = "min"
    max = "max"
    sse = "sse"


def get_statistic(errors: FloatArray, statistic: Statistic) -> float:
    """One statistic of a non-empty error array; std is the population std (numpy's default)."""
    e = np.asarray(errors, dtype=np.float64)
    if e.size == 0:
        raise MetricsError("statistics of an empty error array")
    if statistic is Statistic.rmse:
        return math.sqrt(float(np.mean(e * e)))
    if statistic is Statistic.sse:
        return float(np.sum(e * e))
    if statistic is Statistic.mean:
        return float(np.mean(e))
    if statistic is Statistic.median:
        return float(np.median(e))
    if statistic is Statistic.std:
        return float(np.std(e))
    if statistic is Statistic.min:
        return float(np.min(e))
    if statistic is Statistic.max:
        return float(np.max(e))
    raise MetricsError(f"unknown statistic {statistic!r}")


def get_all_statistics(errors: FloatArray) -> dict[str, float]:
    """``{statistic name: value}`` for every :class:`Statistic`."""
    return {s.value: get_statistic(errors, s) for s in Statistic}


@dataclass(frozen=True)
class ErrorResult:
    """Errors (one per matched pose or pose pair), their statistics, and how they were obtained."""

    errors: FloatArray
    stats: dict[str, float]
    relation: PoseRelation
    pairs: IntArray | None = None  # (M, 2) index pairs (i, j) of an RPE
    alignment: Alignment | None = None

    @property
    def unit(self) -> str:
        return self.relation.unit

    def statistic(self, statistic: Statistic) -> float:
        return self.stats[statistic.value]


# ------------------------------------------------------------------------------ pose-error pieces
def _check_pair(est: Trajectory, ref: Trajectory) -> None:
    if len(est) != len(ref):
        raise MetricsError(f"est and ref must be associated first: {len(est)} vs {len(ref)} poses")
    if len(est) == 0:
        raise MetricsError("empty trajectories")
    for what, tr in (("estimate", est), ("reference", ref)):
        ok = is_se3(tr.poses, POSE_TOL)
        if not np.all(ok):
            raise MetricsError(
                f"{what} pose {int(np.flatnonzero(~ok)[0])} is not in SE(3) within {POSE_TOL} (or not finite)"
            )


def _inv(T: FloatArray) -> FloatArray:
    return se3_inverse(T, tol=_PRODUCT_TOL)


def rotation_angle(R: FloatArray) -> FloatArray:
    """Angle [rad] of the nearest rotation to each (..., 3, 3) R (evo: scipy ``from_matrix``)."""
    return np.asarray(np.linalg.norm(so3_log(project_to_so3(R), tol=_PRODUCT_TOL), axis=-1))


def pose_errors(E: FloatArray, relation: PoseRelation) -> FloatArray:
    """The scalar error of each (M, 4, 4) error pose E for a pose relation."""
    if relation is PoseRelation.translation_part:
        return np.asarray(np.linalg.norm(E[:, :3, 3], axis=1))
    if relation is PoseRelation.rotation_part:
        return np.asarray(np.linalg.norm(E[:, :3, :3] - np.eye(3), axis=(1, 2)))
    if relation is PoseRelation.full:
        return np.asarray(np.linalg.norm(E - np.eye(4), axis=(1, 2)))
    angle = rotation_angle(E[:, :3, :3])
    if relation is PoseRelation.rotation_angle_rad:
        return angle
    if relation is PoseRelation.rotation_angle_deg:
        return np.rad2deg(angle)
    raise MetricsError(f"unknown pose relation {relation!r}")


# -------------------------------------------------------------------------------------------- APE
class APE:
    """Absolute pose error of associated, already aligned trajectories (evo ``metrics.APE``)."""

    def __init__(self, relation: PoseRelation = PoseRelation.translation_part) -> None:
        self.relation = relation
        self.errors: FloatArray = np.zeros(0)

    def process_data(self, est: Trajectory, ref: Trajectory) -> None:
        _check_pair(est, ref)
        if self.relation is PoseRelation.translation_part:
            self.errors = np.asarray(np.linalg.norm(est.positions - ref.positions, axis=1))
        else:
            self.errors = pose_errors(_inv(est.poses) @ ref.poses, self.relation)

    def get_statistic(self, statistic: Statistic) -> float:
        return get_statistic(self.errors, statistic)

    def get_all_statistics(self) -> dict[str, float]:
        return get_all_statistics(self.errors)


def ape(
    est: Trajectory,
    ref: Trajectory,
    relation: PoseRelation = PoseRelation.translation_part,
    align: AlignMethod = "none",
) -> ErrorResult:
    """APE of associated est against ref after aligning est (``none``, ``se3`` or ``sim3``)."""
    _check_pair(est, ref)
    aligned, alignment = align_trajectory(est, ref, align)
    m = APE(relation)
    m.process_data(aligned, ref)
    return ErrorResult(m.errors, m.get_all_statistics(), relation, alignment=alignment)


# ------------------------------------------------------------------------------------ RPE pairs
def accumulated_distances(positions: FloatArray) -> FloatArray:
    """Path length from the first position to each position (evo ``geometry.accumulated_distances``)."""
    steps = np.linalg.norm(positions[:-1] - positions[1:], axis=1)
    return np.concatenate([np.zeros(1), np.cumsum(steps)])


def pairs_by_index(n: int, delta: int, all_pairs: bool = False) -> IntArray:
    """(i, i + delta) for every i (all pairs) or for i = 0, delta, 2 delta, ... (consecutive)."""
    if all_pairs:
        i = np.arange(max(n - delta, 0), dtype=np.int64)
        return np.stack([i, i + delta], axis=1)
    ids = np.arange(0, n, delta, dtype=np.int64)
    return np.stack([ids[:-1], ids[1:]], axis=1)


def _first_at_least(
    dist: FloatArray, rows: IntArray, lo: IntArray, hi: IntArray, value: FloatArray
) -> IntArray:
    """Per row r the smallest j in [lo_r, hi_r] with ``dist[j] - dist[rows_r] >= value_r`` (else
    hi_r + 1); a binary search run on all rows at once (``dist`` is non-decreasing)."""
    lo = lo.copy()
    end = hi + 1
    last = dist.size - 1
    while True:
        active = lo < end
        if not np.any(active):
            return lo
        mid = (lo + end) // 2
        ge = (dist[np.minimum(mid, last)] - dist[rows]) >= value
        end = np.where(active & ge, mid, end)
        lo = np.where(active & ~ge, mid + 1, lo)


def _all_pairs_by_path(dist: FloatArray, delta: float, tol: float) -> IntArray:
    """evo 1.38.1: for each i the first j > i minimising ``|(d_j - d_i) - delta|``, kept if <= tol.

    Exact with evo's ``argmin`` (same subtraction, same tie rule) without its O(N^2) scan: the path
    differences are monotone in j, so the minimum lies at the crossing of delta.
    """
    n = dist.size
    i = np.arange(n - 1, dtype=np.int64)
    if i.size == 0:
        return np.zeros((0, 2), np.int64)
    lo, hi = i + 1, np.full(i.size, n - 1, np.int64)
    c = _first_at_least(dist, i, lo, hi, np.full(i.size, delta))  # first j with d_j - d_i >= delta
    has_a = c - 1 >= lo  # a candidate below delta
    has_b = c <= n - 1  # a candidate at or above delta
    v_a = dist[np.clip(c - 1, 0, n - 1)] - dist[i]
    v_b = dist[np.clip(c, 0, n - 1)] - dist[i]
    r_a = np.abs(v_a - delta)
    r_b = np.abs(v_b - delta)
    take_a = has_a & (~has_b | (r_a <= r_b))
    # Below delta the first index of the run of equal path differences is argmin's answer.
    j_a = _first_at_least(dist, i, lo, np.maximum(c - 1, lo), v_a)
    j = np.where(take_a, j_a, c)
    r = np.where(take_a, r_a, r_b)
    keep = r <= tol
    return np.stack([i[keep], j[keep]], axis=1)


def _all_pairs_by_path_2018(dist: FloatArray, delta: float, tol: float) -> IntArray:
    """evo (Feb 2018) ``bounded_binary_search`` of ``arc_len(positions[i:x + 1])`` for every i at once.

    The arc lengths come from one cumulative sum; evo summed each slice anew, so where poses stand
    still (equal path lengths that its sums round apart in the last bit) the chosen j can differ.
    """
    n = dist.size
    rows = np.arange(n, dtype=np.int64)
    lower, upper = delta - tol, delta + tol

    def arc(x: IntArray) -> FloatArray:
        xc = np.clip(x, 0, n - 1)
        return np.where(x > rows, dist[xc] - dist, 0.0)

    start = np.zeros(n, np.int64)
    end = np.full(n, n - 1, np.int64)
    mid = np.full(n, -1, np.int64)
    found = np.zeros(n, bool)
    while True:
        active = (start <= end) & ~found
        if not np.any(active):
            break
        mid = np.where(active, (start + end) // 2, mid)
        val = arc(mid)
        inb = active & (lower <= val) & (val <= upper)
        res = np.abs(val - delta)
        go_left = inb & (np.abs(arc(mid - 1) - delta) <= res)
        go_right = inb & ~go_left & (np.abs(arc(mid + 1) - delta) < res)
        found |= inb & ~go_left & ~go_right
        miss = active & ~inb
        end = np.where(go_left | (miss & (delta < val)), mid - 1, end)
        start = np.where(go_right | (miss & ~(delta < val)), mid + 1, start)
    return np.stack([rows[found], mid[found]], axis=1)


def pairs_by_path(
    positions: FloatArray, delta: float, tol: float, all_pairs: bool = False, pairing: Pairing = "evo"
) -> IntArray:
    """Index pairs about ``delta`` metres of path apart (evo ``filters.filter_pairs_by_path``).

    Consecutive: a new pair ends where the path since the last pair's end reaches delta. All pairs:
    each i paired with the j whose path distance is nearest delta, within ``tol`` [m].
    """
    dist = accumulated_distances(positions)
    if all_pairs:
        return (
            _all_pairs_by_path_2018(dist, delta, tol)
            if pairing == "evo2018"
            else _all_pairs_by_path(dist, delta, tol)
        )
    steps = np.linalg.norm(positions[1:] - positions[:-1], axis=1).tolist()
    ids = [0] if pairing == "evo" else []
    current = 0.0
    for k, step in enumerate(steps, start=1):  # sequential: the sum restarts after each pair
        current += step
        if current >= delta:
            ids.append(k)
            current = 0.0
    a = np.asarray(ids, dtype=np.int64)
    return np.stack([a[:-1], a[1:]], axis=1) if a.size > 1 else np.zeros((0, 2), np.int64)


# -------------------------------------------------------------------------------------------- RPE
class RPE:
    """Relative pose error over index pairs (evo ``metrics.RPE``); see the module doc."""

    def __init__(
        self,
        relation: PoseRelation = PoseRelation.translation_part,
        delta: float = 1,
        delta_unit: DeltaUnit = "f",
        delta_tol: float = 0.1,
        all_pairs: bool = False,
        pairs_from: PairsFrom = "estimate",
        pairing: Pairing = "evo",
    ) -> None:
        if delta_unit == "f":
            if not (float(delta).is_integer() and delta >= 1):
                raise MetricsError(f"delta in frames must be an integer >= 1, got {delta}")
        elif delta_unit == "m":
            if not (math.isfinite(delta) and delta > 0):
                raise MetricsError(f"delta in metres must be finite and > 0, got {delta}")
        else:
            raise MetricsError(f"unknown delta unit {delta_unit!r} (f = frames, m = metres)")
        if not (math.isfinite(delta_tol) and delta_tol >= 0):
            raise MetricsError(f"delta_tol must be finite and >= 0, got {delta_tol}")
        if pairs_from not in ("estimate", "reference") or pairing not in ("evo", "evo2018"):
            raise MetricsError(f"unknown pairs_from {pairs_from!r} or pairing {pairing!r}")
        self.relation = relation
        self.delta = delta
        self.delta_unit = delta_unit
        self.delta_tol = delta_tol
        self.all_pairs = all_pairs
        self.pairs_from = pairs_from
        self.pairing = pairing
        self.errors: FloatArray = np.zeros(0)
        self.pairs: IntArray = np.zeros((0, 2), np.int64)

    def id_pairs(self, est: Trajectory, ref: Trajectory) -> IntArray:
        """The (i, j) pairs for this delta on the estimate's (or reference's) poses."""
        base = ref if self.pairs_from == "reference" else est
        if self.delta_unit == "f":
            pairs = pairs_by_index(len(base), int(self.delta), self.all_pairs)
        else:
            pairs = pairs_by_path(
                base.positions, float(self.delta), self.delta * self.delta_tol, self.all_pairs, self.pairing
            )
        if pairs.shape[0] == 0:
            raise MetricsError(
                f"delta = {self.delta} ({self.delta_unit}) gives no pose pairs among {len(base)} poses: "
                "try a smaller delta or a larger delta_tol"
            )
        return pairs

    def process_data(self, est: Trajectory, ref: Trajectory) -> None:
        _check_pair(est, ref)
        self.pairs = self.id_pairs(est, ref)
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        Q_rel = _inv(ref.poses[i]) @ ref.poses[j]
        P_rel = _inv(est.poses[i]) @ est.poses[j]
        self.errors = pose_errors(_inv(Q_rel) @ P_rel, self.relation)

    def get_statistic(self, statistic: Statistic) -> float:
        return get_statistic(self.errors, statistic)

    def get_all_statistics(self) -> dict[str, float]:
        return get_all_statistics(self.errors)


def rpe(
    est: Trajectory,
    ref: Trajectory,
    delta: float = 1,
    delta_unit: DeltaUnit = "f",
    relation: PoseRelation = PoseRelation.translation_part,
    all_pairs: bool = False,
    delta_tol: float = 0.1,
    pairs_from: PairsFrom = "estimate",
    pairing: Pairing = "evo",
) -> ErrorResult:
    """RPE of associated est against ref (``delta_tol`` is relative: the tolerance is delta * it).

    Defaults are evo 1.38.1's; ``pairing="evo2018"`` reproduces evo's Feb 2018 archives.
    """
    m = RPE(relation, delta, delta_unit, delta_tol, all_pairs, pairs_from, pairing)
    m.process_data(est, ref)
    return ErrorResult(m.errors, m.get_all_statistics(), relation, pairs=m.pairs)


def mean_rpe_per_length(
    est: Trajectory,
    ref: Trajectory,
    lengths: Sequence[float],
    rel_tol: float = 0.1,
    relation: PoseRelation = PoseRelation.translation_part,
) -> dict[float, float]:
    """Mean RPE over all pairs about L metres apart on the reference path, for each L.

    evo's former ``evo_rpe-for-each`` (mode path; Feb 2018): the pairs of its all-pairs binary
    search on the reference, tolerance ``L * rel_tol``, no alignment.
    """
    out = {}
    for L in lengths:
        r = rpe(est, ref, L, "m", relation, True, rel_tol, pairs_from="reference", pairing="evo2018")
        out[float(L)] = r.stats[Statistic.mean.value]
    return out


# ----------------------------------------------------------------------------------- KITTI drift
@dataclass(frozen=True)
class DriftResult:
    """KITTI devkit drift: mean over segments of translation error / length and rotation / length."""

    lengths: tuple[float, ...]  # the lengths that had at least one segment [m]
    trans_pct: tuple[float, ...]  # per length, percent
    rot_deg_per_m: tuple[float, ...]  # per length
    segments: tuple[int, ...]  # per length
    mean_trans_pct: float  # over all segments of all lengths (the devkit's summary)
    mean_rot_deg_per_m: float
    n_segments: int


def default_drift_lengths(path_length: float) -> tuple[float, ...]:
    """KITTI's 100..800 m; for a path under 500 m the steps 1-2-5 x 10^k with at least 5 lengths below
    it (a 60 m path gives 10, 20, 30, 40, 50 m). Empty when the path is under 5 cm."""
    if not (math.isfinite(path_length) and path_length >= 0.05):
        return ()
    unit = 100.0
    if 5 * unit > path_length:
        k0 = math.floor(math.log10(path_length / 5))
        steps = [m * 10.0**k for k in (k0 - 1, k0, k0 + 1) for m in (1, 2, 5)]
        unit = max(u for u in steps if 5 * u <= path_length)
    return tuple(float(round(unit * k, 10)) for k in range(1, 9) if unit * k < path_length)


def kitti_drift(
    est: Trajectory,
    ref: Trajectory,
    lengths: Sequence[float] | None = None,
    step_frames: int = KITTI_STEP_FRAMES,
) -> DriftResult | None:
    """KITTI odometry devkit drift of associated est against ref (no alignment: relative poses).

    Segments start every ``step_frames`` frames; a segment of length L ends at the first frame whose
    reference path length from the start exceeds L. Error pose ``(P_est,a^-1 P_est,b)^-1
    (P_ref,a^-1 P_ref,b)``; translation error / L in percent, rotation angle / L in deg/m (the angle
    from the rotation's logarithm rather than the devkit's acos, which loses digits near 0).
    ``lengths`` default: :func:`default_drift_lengths` of the reference path. None if no segment fits.
    """
    _check_pair(est, ref)
    if step_frames < 1:
        raise MetricsError(f"step_frames must be >= 1, got {step_frames}")
    dist = accumulated_distances(ref.positions)
    Ls = tuple(float(v) for v in (default_drift_lengths(float(dist[-1])) if lengths is None else lengths))
    if any(not (math.isfinite(v) and v > 0) for v in Ls):
        raise MetricsError(f"drift lengths must be finite and > 0, got {Ls}")
    first = np.arange(0, len(ref), step_frames, dtype=np.int64)
    kept, t_pct, r_dpm, counts, all_t, all_r = [], [], [], [], [], []
    for L in Ls:
        last = np.searchsorted(dist, dist[first] + L, side="right")  # first frame with d > d_a + L
        ok = last < len(ref)
        a, b = first[ok], last[ok].astype(np.int64)
        if a.size == 0:
            continue
        d_ref = _inv(ref.poses[a]) @ ref.poses[b]
        d_est = _inv(est.poses[a]) @ est.poses[b]
        E = _inv(d_est) @ d_ref
        t_err = np.linalg.norm(E[:, :3, 3], axis=1) / L
        r_err = rotation_angle(E[:, :3, :3]) / L
        kept.append(L)
        t_pct.append(100.0 * float(np.mean(t_err)))
        r_dpm.append(math.degrees(float(np.mean(r_err))))
        counts.append(int(a.size))
        all_t.append(t_err)
        all_r.append(r_err)
    if not kept:
        return None
    t_all = np.concatenate(all_t)
    r_all = np.concatenate(all_r)
    return DriftResult(
        lengths=tuple(kept),
        trans_pct=tuple(t_pct),
        rot_deg_per_m=tuple(r_dpm),
        segments=tuple(counts),
        mean_trans_pct=100.0 * float(np.mean(t_all)),
        mean_rot_deg_per_m=math.degrees(float(np.mean(r_all))),
        n_segments=int(t_all.size),
    )
