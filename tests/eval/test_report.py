"""``evaluate``: the JSON report, against evo's figures for the shared trajectories
(reference_trajectories/EXPECTED.md) and against a seeded synthetic case with a known Sim(3)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.eval import AssociationError, evaluate
from slam_service.eval.alignment import Alignment, apply_alignment
from slam_service.io.trajectory_io import read_trajectory
from slam_service.messages import Trajectory

REF = "reference_trajectories"
STATS = {"rmse", "mean", "median", "std", "min", "max", "sse"}


def _check_json(d: dict[str, object]) -> dict[str, object]:
    back = json.loads(json.dumps(d, allow_nan=False))  # plain floats only
    assert back == d
    return back


def test_kitti_report_reproduces_evo(shared_data: Path) -> None:
    data = shared_data / REF
    report = evaluate(read_trajectory(data / "KITTI_00_ORB.txt"), read_trajectory(data / "KITTI_00_gt.txt"))
    d = _check_json(report.to_dict())
    assert d["association"] == "index" and d["alignment"] == "se3" and d["scale"] == 1.0
    assert d["matched"] == d["reference_poses"] == d["estimate_poses"] == 4541
    ate = d["ate"]
    assert isinstance(ate, dict) and set(ate) == STATS
    # EXPECTED.md kitti_ape_se3 / kitti_rpe_d1f / kitti_rpe_d1f_angle (RPE after SE(3) alignment:
    # unchanged up to rounding).
    assert ate["rmse"] == pytest.approx(1.30345, abs=5e-6)
    assert ate["max"] == pytest.approx(3.58795, abs=5e-6)
    rpe = d["rpe"]
    assert isinstance(rpe, dict) and rpe["delta"] == 1 and rpe["unit"] == "f" and rpe["pairs"] == 4540
    assert rpe["trans"]["rmse"] == pytest.approx(0.0281204, abs=5e-8)
    assert rpe["rot_deg"]["rmse"] == pytest.approx(0.114974, abs=5e-7)
    drift = d["drift"]
    assert isinstance(drift, dict)
    assert drift["lengths_m"] == [100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0]
    assert 0.0 < drift["mean_trans_pct"] < 5.0


def test_monocular_sim3_report(shared_data: Path, tmp_path: Path) -> None:
    data = shared_data / REF
    report = evaluate(
        read_trajectory(data / "fr2_desk_ORB_kf_mono.txt"),
        read_trajectory(data / "fr2_desk_groundtruth.txt"),
        align="sim3",
        rpe_delta=0.5,
        rpe_unit="m",
        plot_path=tmp_path / "fr2.png",
    )
    d = _check_json(report.to_dict())
    # EXPECTED.md fr2desk_ORBmono_ape_sim3: 118 of 157 matched, rmse 0.00772926, scale 2.22802.
    assert (d["matched"], d["estimate_poses"], d["reference_poses"]) == (118, 157, 20957)
    assert d["association"] == "time" and d["alignment"] == "sim3"
    assert d["scale"] == pytest.approx(2.22802, abs=5e-6)
    assert d["ate"]["rmse"] == pytest.approx(0.00772926, abs=5e-9)  # type: ignore[index]
    assert d["rpe"]["unit"] == "m" and d["rpe"]["delta"] == 0.5  # type: ignore[index]
    assert (tmp_path / "fr2.png").stat().st_size > 10_000 and d["plot"] == str(tmp_path / "fr2.png")


def _synthetic(seed: int, n: int = 600) -> tuple[Trajectory, Trajectory]:
    """A 0.1 m-step walk (60 m) and an estimate = unknown Sim(3) of it plus 1 cm noise."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(scale=0.02, size=n))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("z", yaw[:, None]).as_matrix()
    T[:, 0, 3] = np.cumsum(0.1 * np.cos(yaw))
    T[:, 1, 3] = np.cumsum(0.1 * np.sin(yaw))
    ref = Trajectory(t_ns=10**9 + np.arange(n) * 50_000_000, poses=T)
    S = Alignment("sim3", Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3), 0.4)
    est = apply_alignment(ref, S)
    est.poses[:, :3, 3] += rng.normal(scale=0.01, size=(n, 3))
    est.t_ns = est.t_ns + 3_000_000  # 3 ms late: still associated within 10 ms
    return est, ref


@pytest.mark.parametrize("seed", [0, 1])
def test_synthetic_sim3_is_recovered(tmp_path: Path, seed: int) -> None:
    est, ref = _synthetic(seed)
    report = evaluate(est, ref, align="sim3", plot_path=tmp_path / "s.png")
    d = _check_json(report.to_dict())
    assert d["matched"] == 600 and d["association"] == "time"
    assert d["scale"] == pytest.approx(1 / 0.4, rel=1e-3)
    # Noise of 1 cm per axis, divided by the 0.4 scale: |e| ~ 0.025 * sqrt(3) rms.
    assert d["ate"]["rmse"] == pytest.approx(0.025 * np.sqrt(3), rel=0.1)  # type: ignore[index]
    drift = d["drift"]
    assert isinstance(drift, dict) and drift["lengths_m"] == [10.0, 20.0, 30.0, 40.0, 50.0]
    R = np.array(d["rotation"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    se3 = evaluate(est, ref, align="se3")
    assert se3.alignment.s == 1.0 and se3.ate.stats["rmse"] > 10 * report.ate.stats["rmse"]
    none = evaluate(est, ref, align="none").to_dict()
    assert none["alignment"] == "none" and none["rotation"] == np.eye(3).tolist()


def test_matching_choices() -> None:
    est, ref = _synthetic(3, 50)
    kitti_like = Trajectory(t_ns=np.arange(50), poses=est.poses)
    with pytest.raises(AssociationError, match="only pose indices"):
        evaluate(kitti_like, ref)
    by_index = evaluate(kitti_like, ref, match="index").to_dict()
    assert by_index["association"] == "index" and by_index["matched"] == 50
    with pytest.raises(AssociationError, match="no matching timestamps"):
        evaluate(est, ref, max_dt_s=0.001)
    late = evaluate(est, ref, max_dt_s=0.001, offset_s=-0.003).to_dict()
    assert late["matched"] == 50
    assert evaluate(est, ref, drift_lengths=(1000.0,)).to_dict()["drift"] is None
