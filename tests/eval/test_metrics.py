"""APE / RPE / drift and association.

Oracles: evo 1.38.1 itself (metrics, filters, sync) on random trajectories and, run live, on every
command of reference_trajectories/EXPECTED.md; the figures evo printed
for the reference trajectories (every row of reference_trajectories/EXPECTED.md, one test per row,
read from the file and compared to its 6 significant digits); evo's stored Feb 2018 archives
(res_files/*.zip, full precision); closed forms for the KITTI drift.
"""

from __future__ import annotations

import functools
import io
import json
import math
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from evo.core import filters as evo_filters
from evo.core import metrics as evo_metrics
from evo.core import sync as evo_sync
from evo.core.trajectory import PosePath3D, PoseTrajectory3D
from evo.core.units import Unit
from evo.tools import file_interface as evo_file_interface
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.eval.association import (
    AssociationError,
    associate,
    associate_by_index,
    is_index_stamped,
    matching_time_indices,
    seconds,
    subset,
)
from slam_service.eval.metrics import (
    DeltaUnit,
    MetricsError,
    PoseRelation,
    Statistic,
    ape,
    default_drift_lengths,
    get_all_statistics,
    kitti_drift,
    mean_rpe_per_length,
    pairs_by_index,
    pairs_by_path,
    rpe,
)
from slam_service.io.trajectory_io import read_trajectory
from slam_service.messages import Trajectory

SETTINGS = settings(max_examples=200, deadline=None)
seeds = st.integers(0, 2**32 - 1)
REF = "reference_trajectories"
EVO_RELATION = {
    PoseRelation.translation_part: evo_metrics.PoseRelation.translation_part,
    PoseRelation.rotation_part: evo_metrics.PoseRelation.rotation_part,
    PoseRelation.rotation_angle_rad: evo_metrics.PoseRelation.rotation_angle_rad,
    PoseRelation.rotation_angle_deg: evo_metrics.PoseRelation.rotation_angle_deg,
    PoseRelation.full: evo_metrics.PoseRelation.full_transformation,
}
CLI_RELATION = {
    "trans_part": PoseRelation.translation_part,
    "angle_deg": PoseRelation.rotation_angle_deg,
    "angle_rad": PoseRelation.rotation_angle_rad,
    "full": PoseRelation.full,
    "rot_part": PoseRelation.rotation_part,
}


# ---------------------------------------------------------------------------------------- helpers
def _random_walk(rng: np.random.Generator, n: int, stationary: bool = True) -> Trajectory:
    """A car-like random walk with small rotations, and (optionally) runs of repeated poses."""
    steps = rng.normal(scale=0.5, size=(n, 3)) + np.array([1.0, 0.0, 0.0])
    if stationary:
        steps[rng.random(n) < 0.15] = 0.0
    steps[0] = 0.0
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0)).as_matrix()
    T[:, :3, 3] = np.cumsum(steps, axis=0)
    T[:, 3, 3] = 1.0
    return Trajectory(t_ns=np.arange(n, dtype=np.int64) * 50_000_000, poses=T)


def _perturbed(traj: Trajectory, rng: np.random.Generator, scale: float = 0.05) -> Trajectory:
    dR = Rotation.from_rotvec(rng.normal(scale=scale, size=(len(traj), 3))).as_matrix()
    P = traj.poses.copy()
    P[:, :3, :3] = P[:, :3, :3] @ dR
    P[:, :3, 3] += rng.normal(scale=scale * 4, size=(len(traj), 3))
    return Trajectory(t_ns=traj.t_ns, poses=P)


def _evo_path(traj: Trajectory) -> PosePath3D:
    return PosePath3D(poses_se3=list(traj.poses.copy()))


@functools.cache
def _load(path: str, fmt: str) -> Trajectory:
    return read_trajectory(path, fmt)  # type: ignore[arg-type]


# ----------------------------------------------------------------------- EXPECTED.md, row by row
ROW_IDS = [
    "kitti_ape_noalign",
    "kitti_ape_se3",
    "kitti_ape_sim3",
    "kitti_ape_se3_angle",
    "kitti_ape_se3_full",
    "kitti_ape_sptam_se3",
    "kitti_rpe_d1f",
    "kitti_rpe_d1f_angle",
    "kitti_rpe_d10m",
    "kitti_rpe_d100m_allp",
    "kitti_rpe_d100m_allp_ang",
    "kitti_rpe_sptam_d10m",
    "fr1xyz_rgbdslam_ape_noalign",
    "fr1xyz_rgbdslam_ape_se3",
    "fr1xyz_rgbdslam_ape_se3_dt01",
    "fr1xyz_rgbdslam_rpe_d1f",
    "fr1xyz_drift_short_ape_se3",
    "fr1xyz_ORBmono_ape_sim3",
    "fr2desk_ORBmono_ape_sim3",
    "fr2desk_ORB_ape_se3",
    "V101_openvins_ape_se3",
    "V101_openvins_rpe_d1f",
    "V102_euroc_ape_se3",
    "V102_euroc_ape_sim3",
]
STAT_COLUMNS = ["n", "rmse", "mean", "median", "std", "min", "max", "sse", "scale"]


@functools.cache
def _expected(md_path: str) -> tuple[dict[str, dict[str, Any]], dict[str, tuple[int, int]]]:
    rows: dict[str, dict[str, Any]] = {}
    matched: dict[str, tuple[int, int]] = {}
    for line in Path(md_path).read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) == 11 and cells[1].startswith("`"):
            rows[cells[0]] = {
                "command": cells[1].strip("`"),
                **dict(zip(STAT_COLUMNS, cells[2:], strict=True)),
            }
        m = re.match(r"- (\w+): (\d+) of max\. (\d+) possible timestamps matched", line)
        if m:
            matched[m.group(1)] = (int(m.group(2)), int(m.group(3)))
    return rows, matched


def _run_command(data: Path, command: str) -> tuple[Any, int, int]:
    """Our equivalent of an evo_ape / evo_rpe command line: (ErrorResult, matched, max possible)."""
    tokens = command.split()
    tool, fmt, ref_name, est_name, flags = tokens[0], tokens[1], tokens[2], tokens[3], tokens[4:]
    opts: dict[str, Any] = {"relation": "trans_part", "t_max_diff": 0.01, "align": "none", "all_pairs": False}
    k = 0
    while k < len(flags):
        f = flags[k]
        if f in ("-a", "-as"):
            opts["align"] = "se3" if f == "-a" else "sim3"
        elif f == "--all_pairs":
            opts["all_pairs"] = True
        elif f in ("-r", "--delta", "--delta_unit", "--t_max_diff"):
            opts[{"-r": "relation"}.get(f, f.lstrip("-"))] = flags[k + 1]
            k += 1
        else:
            raise AssertionError(f"unknown flag {f} in {command}")
        k += 1
    ref = _load(str(data / ref_name), "euroc" if fmt == "euroc" else fmt)
    est = _load(str(data / est_name), "tum" if fmt == "euroc" else fmt)
    if fmt == "kitti":
        i_est, i_ref = associate_by_index(est, ref)
    else:
        i_est, i_ref = associate(est, ref, float(opts["t_max_diff"]))
    e, r = subset(est, i_est), subset(ref, i_ref)
    relation = CLI_RELATION[opts["relation"]]
    if tool == "evo_ape":
        result = ape(e, r, relation, opts["align"])
    else:
        result = rpe(e, r, float(opts["delta"]), opts["delta_unit"], relation, opts["all_pairs"])
    return result, len(i_est), min(len(est), len(ref))


def _assert_6_significant(ours: float, printed: str, what: str) -> None:
    x = float(printed)
    half_unit = 0.5 * 10.0 ** (math.floor(math.log10(abs(x))) - 5)  # half a unit of the 6th digit
    assert abs(ours - x) <= half_unit * 1.001, f"{what}: ours {ours!r}, evo {printed}"


@pytest.mark.parametrize("row_id", ROW_IDS)
def test_reproduces_evo_1_38_1_table(shared_data: Path, row_id: str) -> None:
    rows, matched = _expected(str(shared_data / REF / "EXPECTED.md"))
    row = rows[row_id]
    result, n_matched, n_possible = _run_command(shared_data / REF, row["command"])
    assert result.errors.size == int(row["n"])
    for s in Statistic:
        _assert_6_significant(result.stats[s.value], row[s.value], f"{row_id} {s.value}")
    if row["scale"]:
        assert result.alignment is not None
        _assert_6_significant(result.alignment.s, row["scale"], f"{row_id} scale")
    if row_id in matched:
        assert (n_matched, n_possible) == matched[row_id]


def test_every_table_row_is_covered(shared_data: Path) -> None:
    rows, matched = _expected(str(shared_data / REF / "EXPECTED.md"))
    assert sorted(rows) == sorted(ROW_IDS)
    assert set(matched) <= set(ROW_IDS) and len(matched) == 12


def _evo_command(data: Path, command: str) -> evo_metrics.PE:
    """The same command run through evo 1.38.1's API (its CLI's steps: load, sync, align, metric)."""
    tokens = command.split()
    tool, fmt, ref_name, est_name, flags = tokens[0], tokens[1], tokens[2], tokens[3], tokens[4:]
    ref: Any
    est: Any
    if fmt == "kitti":
        ref = evo_file_interface.read_kitti_poses_file(str(data / ref_name))
        est = evo_file_interface.read_kitti_poses_file(str(data / est_name))
    else:
        read_ref = (
            evo_file_interface.read_euroc_csv_trajectory
            if fmt == "euroc"
            else evo_file_interface.read_tum_trajectory_file
        )
        ref = read_ref(str(data / ref_name))
        est = evo_file_interface.read_tum_trajectory_file(str(data / est_name))
        max_diff = float(flags[flags.index("--t_max_diff") + 1]) if "--t_max_diff" in flags else 0.01
        ref, est = evo_sync.associate_trajectories(ref, est, max_diff=max_diff)
    relation = EVO_RELATION[
        CLI_RELATION[flags[flags.index("-r") + 1]] if "-r" in flags else PoseRelation.translation_part
    ]
    metric: evo_metrics.PE
    if tool == "evo_ape":
        if "-a" in flags or "-as" in flags:
            est.align(ref, correct_scale="-as" in flags)
        metric = evo_metrics.APE(relation)
    else:
        unit = Unit.frames if flags[flags.index("--delta_unit") + 1] == "f" else Unit.meters
        metric = evo_metrics.RPE(
            relation, float(flags[flags.index("--delta") + 1]), unit, 0.1, "--all_pairs" in flags
        )
    metric.process_data((ref, est))
    return metric


@pytest.mark.parametrize("row_id", ROW_IDS)
def test_every_error_matches_evo_run_live(shared_data: Path, row_id: str) -> None:
    """Full precision: each row's command through evo's own API, every error value compared."""
    rows, _ = _expected(str(shared_data / REF / "EXPECTED.md"))
    ours, _, _ = _run_command(shared_data / REF, rows[row_id]["command"])
    metric = _evo_command(shared_data / REF, rows[row_id]["command"])
    np.testing.assert_allclose(ours.errors, metric.error, rtol=1e-10, atol=1e-12)
    for key, value in metric.get_all_statistics().items():
        assert ours.stats[key] == pytest.approx(value, rel=1e-10), key


# ------------------------------------------------------------------------ evo's Feb 2018 archives
@pytest.mark.parametrize(
    ("archive", "est_name", "kind"),
    [
        ("orb_ape.zip", "KITTI_00_ORB.txt", "ape"),
        ("sptam_ape.zip", "KITTI_00_SPTAM.txt", "ape"),
        ("orb_rpe.zip", "KITTI_00_ORB.txt", "rpe"),
        ("sptam_rpe.zip", "KITTI_00_SPTAM.txt", "rpe"),
    ],
)
def test_reproduces_evo_2018_archives(shared_data: Path, archive: str, est_name: str, kind: str) -> None:
    with zipfile.ZipFile(shared_data / REF / "res_files" / archive) as z:
        stats = json.loads(z.read("stats.json"))
        stored = np.load(io.BytesIO(z.read("error_array.npz")))  # an .npy despite the name
    ref = _load(str(shared_data / REF / "KITTI_00_gt.txt"), "kitti")
    est = _load(str(shared_data / REF / est_name), "kitti")
    if kind == "ape":
        result = ape(est, ref, PoseRelation.translation_part, "se3")
    else:  # "delta = 10.0 (m) using consecutive pairs", with the 2018 pairing
        result = rpe(est, ref, 10, "m", pairing="evo2018")
        current = rpe(est, ref, 10, "m")  # evo 1.38.1: one more pair, the one from pose 0
        assert current.errors.size == stored.size + 1
        np.testing.assert_allclose(current.errors[1:], stored, rtol=0, atol=1e-9)
    assert result.errors.shape == stored.shape
    np.testing.assert_allclose(result.errors, stored, rtol=0, atol=1e-9)
    for key, value in stats.items():
        assert result.stats[key] == pytest.approx(value, rel=1e-9), key


# ----------------------------------------------------------------------------- association vs evo
@SETTINGS
@given(
    seed=seeds,
    n1=st.integers(1, 60),
    n2=st.integers(1, 60),
    max_diff=st.sampled_from([0.0, 0.005, 0.01, 0.02]),
    offset=st.sampled_from([0.0, 0.003, -0.01]),
    unsorted=st.booleans(),
)
def test_associate_matches_evo(
    seed: int, n1: int, n2: int, max_diff: float, offset: float, unsorted: bool
) -> None:
    rng = np.random.default_rng(seed)
    base = 1_311_868_163_000_000_000
    # Stamps on a 5 ms grid (exact ties, duplicates) plus jitter on some of them.
    t_ref = base + np.sort(rng.integers(0, 80, n1)) * 5_000_000 + rng.choice([0, 0, 123], n1)
    t_est = base + np.sort(rng.integers(0, 80, n2)) * 5_000_000 + rng.choice([0, 0, 2_500_000], n2)
    if unsorted:
        t_ref = rng.permutation(t_ref)
    ref = Trajectory(t_ns=t_ref, poses=np.tile(np.eye(4), (n1, 1, 1)))
    est = Trajectory(t_ns=t_est, poses=np.tile(np.eye(4), (n2, 1, 1)))
    ref.poses[:, 0, 3] = np.arange(n1)
    est.poses[:, 0, 3] = np.arange(n2)
    evo_ref = PoseTrajectory3D(poses_se3=list(ref.poses), timestamps=seconds(t_ref))
    evo_est = PoseTrajectory3D(poses_se3=list(est.poses), timestamps=seconds(t_est))
    try:
        r_sync, e_sync = evo_sync.associate_trajectories(evo_ref, evo_est, max_diff=max_diff, offset_2=offset)
    except evo_sync.SyncException:
        with pytest.raises(AssociationError, match="no matching timestamps"):
            associate(est, ref, max_diff, offset)
        return
    i_est, i_ref = associate(est, ref, max_diff, offset)
    np.testing.assert_array_equal(i_ref, r_sync.positions_xyz[:, 0])
    np.testing.assert_array_equal(i_est, e_sync.positions_xyz[:, 0])


def test_matching_exact_ns_and_index() -> None:
    s1 = np.array([10, 20, 30], np.int64)
    s2 = np.array([5, 15, 25, 35], np.int64)  # every stamp of s1 is a tie: the earlier one wins
    i1, i2 = matching_time_indices(s1, s2, 5)
    np.testing.assert_array_equal(i1, [0, 1, 2])
    np.testing.assert_array_equal(i2, [0, 1, 2])
    kitti = Trajectory(t_ns=np.arange(4), poses=np.tile(np.eye(4), (4, 1, 1)))
    assert is_index_stamped(kitti)
    assert not is_index_stamped(Trajectory(t_ns=np.arange(4) * 2, poses=kitti.poses))
    np.testing.assert_array_equal(associate_by_index(kitti, kitti)[0], np.arange(4))
    with pytest.raises(AssociationError, match="equally long"):
        associate_by_index(kitti, subset(kitti, np.arange(3)))
    with pytest.raises(AssociationError, match="max_dt_s"):
        associate(kitti, kitti, -1.0)
    far = Trajectory(t_ns=np.arange(4) + 10**12, poses=kitti.poses)
    with pytest.raises(AssociationError, match="no matching timestamps"):
        associate(kitti, far)
    i_est, i_ref = associate(kitti, far, offset_s=1000.0, exact_ns=True)
    np.testing.assert_array_equal(i_est, i_ref)


# ------------------------------------------------------------------------------- pairs vs evo
@SETTINGS
@given(
    seed=seeds, n=st.integers(2, 120), delta=st.sampled_from([0.5, 3.0, 10.0, 25.0]), rel=st.floats(0, 0.3)
)
def test_path_pairs_match_evo_filters(seed: int, n: int, delta: float, rel: float) -> None:
    traj = _random_walk(np.random.default_rng(seed), n)
    poses = list(traj.poses)
    for all_pairs in (False, True):
        ours = pairs_by_path(traj.positions, delta, delta * rel, all_pairs)
        evo = evo_filters.filter_pairs_by_path(poses, delta, delta * rel, all_pairs)
        assert ours.tolist() == [list(p) for p in evo]


@SETTINGS
@given(n=st.integers(0, 50), delta=st.integers(1, 12), all_pairs=st.booleans())
def test_index_pairs_match_evo_filters(n: int, delta: int, all_pairs: bool) -> None:
    ours = pairs_by_index(n, delta, all_pairs)
    evo = evo_filters.filter_pairs_by_index([np.eye(4)] * n, delta, all_pairs)
    assert ours.tolist() == [list(p) for p in evo]


def _bounded_binary_search_2018(
    gen: Any, length: int, target: float, lower: float, upper: float
) -> tuple[bool, int]:
    """evo's Feb 2018 ``filters.bounded_binary_search``, transcribed loop for loop."""
    start, mid, end, found = 0, -1, length - 1, False
    while start <= end and not found:
        mid = (start + end) // 2
        val = gen(mid)
        if lower <= val <= upper:
            residual = abs(val - target)
            if abs(gen(mid - 1) - target) <= residual:
                end = mid - 1
                continue
            elif abs(gen(mid + 1) - target) < residual:
                start = mid + 1
                continue
            else:
                found = True
        if not found:
            if target < val:
                end = mid - 1
            else:
                start = mid + 1
    return found, mid


@SETTINGS
@given(
    seed=seeds,
    n=st.integers(2, 80),
    delta=st.sampled_from([2.0, 5.0, 15.0]),
    rel=st.sampled_from([0.05, 0.1]),
)
def test_2018_all_pairs_search_matches_the_old_loop(seed: int, n: int, delta: float, rel: float) -> None:
    # Without stationary runs: there the old loop's choice hangs on the rounding of np.sum over
    # slices of different lengths (equal path lengths differ in the last bit), ours on cumsum.
    traj = _random_walk(np.random.default_rng(seed), n, stationary=False)
    p = traj.positions
    expected = []
    for i in range(n):

        def arc_len(x: int, i: int = i) -> float:  # geometry.arc_len(positions[i:x + 1])
            seg = p[i : x + 1]
            return float(np.sum(np.linalg.norm(seg[:-1] - seg[1:], axis=1)))

        found, j = _bounded_binary_search_2018(arc_len, n, delta, delta * (1 - rel), delta * (1 + rel))
        if found:
            expected.append([i, j])
    assert pairs_by_path(p, delta, delta * rel, True, "evo2018").tolist() == expected


def test_2018_consecutive_pairs_drop_the_first_pair() -> None:
    traj = _random_walk(np.random.default_rng(5), 200)
    new = pairs_by_path(traj.positions, 10.0, 1.0)
    old = pairs_by_path(traj.positions, 10.0, 1.0, pairing="evo2018")
    assert new[0, 0] == 0 and new[1:].tolist() == old.tolist()


# ------------------------------------------------------------------------------ APE / RPE vs evo
@SETTINGS
@given(seed=seeds, n=st.integers(5, 80), relation=st.sampled_from(list(PoseRelation)))
def test_ape_matches_evo(seed: int, n: int, relation: PoseRelation) -> None:
    rng = np.random.default_rng(seed)
    ref = _random_walk(rng, n, stationary=False)
    est = _perturbed(ref, rng)
    metric = evo_metrics.APE(EVO_RELATION[relation])
    metric.process_data((_evo_path(ref), _evo_path(est)))
    ours = ape(est, ref, relation)
    np.testing.assert_allclose(ours.errors, metric.error, rtol=1e-9, atol=1e-12)
    for key, value in metric.get_all_statistics().items():
        assert ours.stats[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key


@SETTINGS
@given(
    seed=seeds,
    n=st.integers(12, 80),
    relation=st.sampled_from(list(PoseRelation)),
    unit=st.sampled_from(["f", "m"]),
    all_pairs=st.booleans(),
    from_ref=st.booleans(),
)
def test_rpe_matches_evo(
    seed: int, n: int, relation: PoseRelation, unit: str, all_pairs: bool, from_ref: bool
) -> None:
    rng = np.random.default_rng(seed)
    ref = _random_walk(rng, n)
    est = _perturbed(ref, rng, 0.02)
    delta = 3 if unit == "f" else 4.0
    du: DeltaUnit = "f" if unit == "f" else "m"
    metric = evo_metrics.RPE(
        EVO_RELATION[relation], delta, Unit.frames if unit == "f" else Unit.meters, 0.1, all_pairs, from_ref
    )
    try:
        metric.process_data((_evo_path(ref), _evo_path(est)))
    except evo_filters.FilterException:
        with pytest.raises(MetricsError, match="no pose pairs"):
            rpe(est, ref, delta, du, relation, all_pairs, pairs_from="reference" if from_ref else "estimate")
        return
    ours = rpe(est, ref, delta, du, relation, all_pairs, pairs_from="reference" if from_ref else "estimate")
    np.testing.assert_allclose(ours.errors, metric.error, rtol=1e-9, atol=1e-12)
    assert ours.pairs is not None and ours.pairs[:, 1].tolist() == metric.delta_ids


def test_statistics_match_evo() -> None:
    e = np.random.default_rng(2).gamma(2.0, size=101)
    metric = evo_metrics.APE()
    metric.error = e
    ours = get_all_statistics(e)
    assert set(ours) == {s.value for s in Statistic}
    for key, value in metric.get_all_statistics().items():
        assert ours[key] == pytest.approx(value, rel=1e-14), key


def test_metric_input_errors() -> None:
    traj = _random_walk(np.random.default_rng(1), 20)
    with pytest.raises(MetricsError, match="integer >= 1"):
        rpe(traj, traj, 1.5, "f")
    with pytest.raises(MetricsError, match="unknown delta unit"):
        rpe(traj, traj, 1, "s")  # type: ignore[arg-type]
    with pytest.raises(MetricsError, match="no pose pairs"):
        rpe(traj, traj, 1e6, "m")
    with pytest.raises(MetricsError, match="associated first"):
        ape(traj, subset(traj, np.arange(5)))
    bad = Trajectory(t_ns=traj.t_ns, poses=traj.poses.copy())
    bad.poses[7, :3, :3] *= 1.01
    with pytest.raises(MetricsError, match="estimate pose 7 is not in SE"):
        ape(bad, traj, PoseRelation.full)


# ------------------------------------------------------------------------------------ KITTI drift
def _straight_line(n: int, step: float) -> Trajectory:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * step
    return Trajectory(t_ns=np.arange(n), poses=T)


def test_kitti_drift_closed_forms() -> None:
    ref = _straight_line(400, 1.0)
    # A 2 % scale error: a segment of L metres ends at the first frame past L, L + 1 m later.
    est = Trajectory(t_ns=ref.t_ns, poses=ref.poses.copy())
    est.poses[:, 0, 3] *= 1.02
    d = kitti_drift(est, ref, lengths=(10.0, 50.0))
    assert d is not None
    assert d.lengths == (10.0, 50.0)
    assert d.trans_pct[0] == pytest.approx(100 * 0.02 * 11 / 10, rel=1e-9)
    assert d.trans_pct[1] == pytest.approx(100 * 0.02 * 51 / 50, rel=1e-9)
    assert d.rot_deg_per_m == (0.0, 0.0)
    # Segments start every 10 frames and need a frame past L: (400 - 11) // 10 + 1 and (400 - 51) // 10 + 1.
    assert d.segments == (39, 35)
    assert d.n_segments == 74
    # A yaw-rate error of w per frame: the error rotation of a segment of k frames is k w.
    w = 1e-3
    yawed = Trajectory(t_ns=ref.t_ns, poses=ref.poses.copy())
    yawed.poses[:, :3, :3] = Rotation.from_rotvec(np.outer(np.arange(400) * w, [0, 0, 1])).as_matrix()
    d2 = kitti_drift(yawed, ref, lengths=(20.0,))
    assert d2 is not None
    assert d2.rot_deg_per_m[0] == pytest.approx(math.degrees(21 * w / 20), rel=1e-9)
    assert kitti_drift(est, ref, lengths=(1000.0,)) is None


@pytest.mark.parametrize(
    ("length", "expected"),
    [
        (3724.0, (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)),
        (650.0, (100.0, 200.0, 300.0, 400.0, 500.0, 600.0)),
        (60.0, (10.0, 20.0, 30.0, 40.0, 50.0)),
        (7.3, (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)),
        (0.3, (0.05, 0.1, 0.15, 0.2, 0.25)),
        (0.01, ()),
    ],
)
def test_default_drift_lengths(length: float, expected: tuple[float, ...]) -> None:
    assert default_drift_lengths(length) == expected


def test_mean_rpe_per_length_on_a_scaled_line() -> None:
    ref = _straight_line(300, 0.5)
    est = Trajectory(t_ns=ref.t_ns, poses=ref.poses.copy())
    est.poses[:, 0, 3] *= 1.1
    out = mean_rpe_per_length(est, ref, [5.0, 10.0])
    for L, mean in out.items():
        # On a 10 % scaled line each pair's error is 10 % of its reference length, and the old
        # search keeps pairs within L +- 10 % (mostly exactly L: 0.5 m steps).
        pairs = pairs_by_path(ref.positions, L, 0.1 * L, True, "evo2018")
        lengths = ref.positions[pairs[:, 1], 0] - ref.positions[pairs[:, 0], 0]
        assert mean == pytest.approx(0.1 * float(np.mean(lengths)), rel=1e-12)
        assert 0.1 * 0.9 * L <= mean <= 0.1 * 1.1 * L
        assert float(np.mean(lengths == L)) > 0.9
