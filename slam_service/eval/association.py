"""Matching estimated poses to reference poses: by nearest timestamp or by index.

:func:`associate` reproduces evo 1.38.1 ``sync.associate_trajectories(ref, est, max_diff, offset_2)``
(nearest time, ``SyncMethod.nearest_time``): it walks the trajectory with fewer poses (the estimate
on a tie) and, for each of its stamps, takes the nearest stamp of the other one within ``max_dt``
(the earlier one when both are equally near; the last of a run of equal stamps when it lies
before); a pose of the longer trajectory may be used twice. The offset is added to the estimate's
stamps. Like evo it compares float seconds (the doubles nearest to ``t_ns / 1e9``, which a TUM
reader would also get): at 1.3e9 s their spacing is 2.4e-7 s, so near-ties are decided by rounding
(TUM fr2/desk has such ties: its ground truth has 4 decimals, the estimate 6). ``exact_ns=True``
compares the int nanoseconds instead (DESIGN.md "Conventions"), ties going to the earlier stamp.

KITTI poses carry no time: :func:`associate_by_index` pairs pose i with pose i, and
:func:`is_index_stamped` recognises the index stamps ``t_ns[i] == i`` that ``parse_kitti`` gives
such files.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from slam_service.messages import Trajectory

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]

# Elements per block of the brute-force search used when the longer trajectory's stamps decrease.
_BLOCK_ELEMENTS = 1 << 22


class AssociationError(ValueError):
    """No or invalid association between an estimate and a reference."""


def is_index_stamped(traj: Trajectory) -> bool:
    """True when ``t_ns[i] == i`` for all i: poses without time (KITTI), matched by index."""
    return len(traj) > 0 and bool(np.array_equal(traj.t_ns, np.arange(len(traj), dtype=np.int64)))


def seconds(t_ns: IntArray) -> FloatArray:
    """Float seconds nearest to ``t_ns / 1e9`` (correctly rounded: what ``float("<s>.<9 digits>")``
    gives for a TUM stamp, so the same doubles evo compares)."""
    return np.array([n / 1_000_000_000 for n in np.asarray(t_ns, dtype=np.int64).tolist()], dtype=np.float64)


def matching_time_indices(
    stamps_1: NDArray[Any], stamps_2: NDArray[Any], max_diff: float | int
) -> tuple[IntArray, IntArray]:
    """Indices (i1, i2) pairing each stamp of ``stamps_1`` with its nearest in ``stamps_2`` within
    ``max_diff``, with evo's rules (``sync.matching_time_indices``); i1 is increasing. The stamps
    are float seconds (evo) or int nanoseconds (exact), both arrays alike."""
    s1 = np.asarray(stamps_1)
    s2 = np.asarray(stamps_2)
    if s1.size == 0 or s2.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if np.all(np.diff(s2) >= 0):
        # Binary search, as evo: the insertion point to the right, clamped, and its left neighbour.
        in_range = (s1 >= s2[0] - max_diff) & (s1 <= s2[-1] + max_diff)
        k = np.minimum(np.searchsorted(s2, s1, side="right"), s2.size - 1)
        diff_ub = s2[k] - s1
        diff_lb = s1 - s2[np.maximum(k - 1, 0)]
        has_lb = k > 0
        take_ub = (diff_ub <= max_diff) & (~has_lb | (diff_ub < diff_lb))
        take_lb = ~take_ub & has_lb & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
        ok = in_range & (take_ub | take_lb)
        best = np.where(take_ub, k, k - 1)
        i1 = np.flatnonzero(ok)
        return i1.astype(np.int64), best[ok].astype(np.int64)
    # Unsorted stamps_2: evo's linear search, the first index of the smallest |difference|.
    best_all = np.empty(s1.size, np.int64)
    diff_all = np.empty(s1.size, s2.dtype)
    block = max(1, _BLOCK_ELEMENTS // s2.size)
    for a in range(0, s1.size, block):
        d = np.abs(s2[None, :] - s1[a : a + block, None])
        j = np.argmin(d, axis=1)
        best_all[a : a + block] = j
        diff_all[a : a + block] = d[np.arange(j.size), j]
    ok = diff_all <= max_diff
    return np.flatnonzero(ok).astype(np.int64), best_all[ok]


def associate(
    est: Trajectory,
    ref: Trajectory,
    max_dt_s: float = 0.01,
    offset_s: float = 0.0,
    exact_ns: bool = False,
) -> tuple[IntArray, IntArray]:
    """(est_idx, ref_idx) of the poses matched by nearest timestamp, as evo 1.38.1 (module doc).

    ``offset_s`` is added to the estimate's timestamps. ``exact_ns`` compares integer nanoseconds
    instead of evo's float seconds. Raises AssociationError when nothing matches.
    """
    if max_dt_s < 0 or not np.isfinite(max_dt_s):
        raise AssociationError(f"max_dt_s must be finite and >= 0, got {max_dt_s}")
    if not np.isfinite(offset_s):
        raise AssociationError(f"offset_s must be finite, got {offset_s}")
    if len(est) == 0 or len(ref) == 0:
        raise AssociationError(
            f"cannot associate an empty trajectory (estimate {len(est)}, reference {len(ref)})"
        )
    # evo calls associate_trajectories(traj_ref, traj_est): the second (estimate) is "longer" only
    # if it has strictly more poses; the offset moves the estimate's stamps.
    est_longer = len(est) > len(ref)
    t_est: NDArray[Any]
    t_ref: NDArray[Any]
    max_diff: float | int
    offset: float | int
    if exact_ns:
        t_est, t_ref = est.t_ns, ref.t_ns
        max_diff, offset = round(max_dt_s * 1e9), round(offset_s * 1e9)
    else:
        t_est, t_ref = seconds(est.t_ns), seconds(ref.t_ns)
        max_diff, offset = float(max_dt_s), float(offset_s)
    if est_longer:
        i_ref, i_est = matching_time_indices(t_ref, t_est + offset, max_diff)
    else:
        i_est, i_ref = matching_time_indices(t_est, t_ref - offset, max_diff)
    if i_est.size == 0:
        raise AssociationError(
            f"no matching timestamps between the estimate ({len(est)} poses, "
            f"{est.t_s[0]:.9f}..{est.t_s[-1]:.9f} s) and the reference ({len(ref)} poses, "
            f"{ref.t_s[0]:.9f}..{ref.t_s[-1]:.9f} s) with max dt {max_dt_s} s and offset {offset_s} s"
        )
    return i_est, i_ref


def associate_by_index(est: Trajectory, ref: Trajectory) -> tuple[IntArray, IntArray]:
    """(i, i) for KITTI-style trajectories without time; both must have the same number of poses."""
    if len(est) != len(ref):
        raise AssociationError(
            f"index matching needs equally long trajectories: estimate {len(est)}, reference {len(ref)} poses"
        )
    if len(est) == 0:
        raise AssociationError("cannot associate empty trajectories")
    idx = np.arange(len(est), dtype=np.int64)
    return idx, idx.copy()


def subset(traj: Trajectory, idx: IntArray) -> Trajectory:
    """The poses ``idx`` of traj (in that order)."""
    return Trajectory(t_ns=traj.t_ns[idx], poses=traj.poses[idx])
