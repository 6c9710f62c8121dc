"""Loop closing, relocalisation and map reuse measured against ground truth.

python -m benchmarks.loop_closure loops RUN_DIR SEQUENCE
    every loop in RUN_DIR/report.json checked against the ground truth: the error of the relative pose
    of its two keyframes in the final keyframes.tum; a loop is false when it is over 0.10 m or 3 deg
    (a wrong place would leave metres); the run's ATE.
python -m benchmarks.loop_closure split PART1_DIR PART2_DIR SEQUENCE
    the ATE of the second part's trajectory in the first part's frame: the SE(3) alignment of the first
    part's trajectory to the ground truth, applied to the second part's, no new fit.
python -m benchmarks.loop_closure mapfile MAP SEQUENCE
    the ATE of a map file's keyframes (a merged map's), SE(3).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from slam_service.eval.alignment import align, apply_alignment
from slam_service.eval.association import associate, subset
from slam_service.geometry.lie import se3_inverse
from slam_service.io.map_file import load_map
from slam_service.io.sequence import open_sequence
from slam_service.io.trajectory_io import read_trajectory
from slam_service.messages import Trajectory

FALSE_M, FALSE_DEG = 0.10, 3.0


def _gt(sequence: Path) -> Trajectory:
    with open_sequence(sequence) as seq:
        gt = seq.ground_truth_cam0()
    if gt is None:
        raise SystemExit(f"{sequence}: no ground truth")
    return gt


def _nearest(traj: Trajectory, t_ns: int) -> np.ndarray:
    return traj.poses[int(np.argmin(np.abs(traj.t_ns - t_ns)))]


def _rmse(est: Trajectory, gt: Trajectory) -> float:
    i, j = associate(est, gt)
    d = est.poses[i, :3, 3] - gt.poses[j, :3, 3]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def _fit(est: Trajectory, gt: Trajectory):  # type: ignore[no-untyped-def]
    """The SE(3) alignment of ``est`` to the ground truth (associated by time)."""
    i, j = associate(est, gt)
    return align(subset(est, i), subset(gt, j), "se3")[1]


def ate_se3(est: Trajectory, gt: Trajectory) -> float:
    return _rmse(apply_alignment(est, _fit(est, gt)), gt)


def check_loops(run: Path, sequence: Path) -> dict[str, object]:
    report = json.loads((run / "report.json").read_text())
    gt = _gt(sequence)
    kfs = read_trajectory(run / "keyframes.tum", "tum")
    loops = report.get("loop_closing", {}).get("loops", [])
    checked = []
    for lp in loops:
        truth = se3_inverse(_nearest(gt, lp["loop_t_ns"])) @ _nearest(gt, lp["t_ns"])
        est = se3_inverse(_nearest(kfs, lp["loop_t_ns"])) @ _nearest(kfs, lp["t_ns"])
        d = se3_inverse(truth) @ est
        err_m = float(np.linalg.norm(est[:3, 3] - truth[:3, 3]))
        err_deg = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1))))
        checked.append(
            {
                "kf_id": lp["kf_id"],
                "loop_kf_id": lp["loop_kf_id"],
                "t_s": (lp["t_ns"] - int(gt.t_ns[0])) * 1e-9,
                "loop_t_s": (lp["loop_t_ns"] - int(gt.t_ns[0])) * 1e-9,
                "error_m": err_m,
                "error_deg": err_deg,
                "false": err_m > FALSE_M or err_deg > FALSE_DEG,
                "time_ms": lp["time_ms"],
            }
        )
    return {
        "ate_m": report.get("evaluation", {}).get("ate", {}).get("rmse"),
        "fps": report["fps"],
        "loops": len(loops),
        "false_loops": sum(c["false"] for c in checked),
        "relocalisations": report.get("loop_closing", {}).get("relocalisations"),
        "segments": report["segments"],
        "losses": report["losses"],
        "loop_stage_ms": report["stage_ms"].get("loop"),
        "checked": checked,
    }


def split(part1: Path, part2: Path, sequence: Path) -> dict[str, float]:
    gt = _gt(sequence)
    first = read_trajectory(part1 / "trajectory.tum", "tum")
    second = read_trajectory(part2 / "trajectory.tum", "tum")
    first_to_gt = _fit(first, gt)
    return {
        "part2_ate_in_part1_frame_m": _rmse(apply_alignment(second, first_to_gt), gt),
        "part2_ate_own_alignment_m": ate_se3(second, gt),
        "part2_poses": len(second),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("loops")
    a.add_argument("run", type=Path)
    a.add_argument("sequence", type=Path)
    b = sub.add_parser("split")
    b.add_argument("part1", type=Path)
    b.add_argument("part2", type=Path)
    b.add_argument("sequence", type=Path)
    c = sub.add_parser("mapfile")
    c.add_argument("map", type=Path)
    c.add_argument("sequence", type=Path)
    args = ap.parse_args()
    if args.cmd == "loops":
        out: object = check_loops(args.run, args.sequence)
    elif args.cmd == "split":
        out = split(args.part1, args.part2, args.sequence)
    else:
        m = load_map(args.map)
        kfs = Trajectory(m.kf_t_ns, m.keyframe_poses_c0())
        out = {"keyframes": len(kfs), "keyframes_ate_m": ate_se3(kfs, _gt(args.sequence))}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
