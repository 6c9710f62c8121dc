"""Ground robot with a forward mono camera, wheel odometry and GPS: the factor graph against the EKF.

Run: ``.venv/bin/python -m benchmarks.fusion_ground [--seeds 0 1 2 3 4] [--duration 20] [--sensors default]``

Each seed's sequence is simulated once (``slam-service simulate --vehicle ground --sensor mono --layout
tum``, 376 x 240 at 20 Hz; ``--sensors default``: the simulator's odometry at 50 Hz with sigmas 0.02 m/s
and 0.01 rad/s and GPS at 5 Hz with sigma 0.3 m; ``demo``: those of ``make demo``'s EKF robot, 0.1 m/s,
0.1 rad/s, 1 Hz, 0.5 m) and run as ``slam-service run`` runs it
(``run_sequence``) three ways: mono (visual only, scored after a Sim(3) fit), mono + odometry (metric:
scored after an SE(3) fit, and the scale a Sim(3) fit still finds), mono + odometry + GPS (scored with no
alignment: the output is in the fixes' frame, the simulator's world). The EKF of ``make demo``
(``filters/ground_robot``, ``demo.ekf_on_sequence``) fuses the same odometry and fixes, started at the true first pose (which only
favours it), and is scored the same way on the camera (its planar body pose through T_b_c, at z = 0).
Beside them, a bound no estimate of the absolute frame beats by much: the exact ground truth moved
rigidly (Umeyama, SE(3)) onto all the fixes, as if the trajectory's shape were perfect and only the
alignment came from GPS. Figures are measured in this run; frames/s compare only with each other.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from slam_service.demo import ekf_on_sequence
from slam_service.eval import evaluate
from slam_service.eval.alignment import umeyama
from slam_service.geometry.lie import se3_inverse
from slam_service.io.sequence import open_sequence
from slam_service.io.trajectory_io import parse_tum
from slam_service.messages import Trajectory
from slam_service.pipeline.run import run_sequence
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

REPO = Path(__file__).resolve().parents[1]


# the sensors: the simulator's defaults, or those of make demo's EKF robot (the notes' example)
SENSORS: dict[str, dict[str, Any]] = {
    "default": {},
    "demo": {"odometry": {"sigma_v": 0.1, "sigma_omega": 0.1}, "gps": {"rate_hz": 1.0, "sigma": 0.5}},
}


def simulated(path: Path, duration_s: float, seed: int, sensors: str) -> Path:
    """The benchmark's sequence at ``path`` (simulated when absent)."""
    if not (path / "rgb.txt").is_file():
        config = SimulationConfig.model_validate(
            {
                "layout": "tum",
                "sensor": "mono",
                "vehicle": "ground",
                "duration_s": duration_s,
                "seed": seed,
                "camera": {"width": 376, "height": 240},
                **SENSORS[sensors],
            }
        )
        simulate_sequence(config, path)
    return path


def rigid_fit_bound(seq_path: Path) -> float:
    """ATE [m] of the ground truth moved by the SE(3) that fits its antenna positions to all the fixes."""
    with open_sequence(seq_path) as seq:
        gt = seq.ground_truth_cam0()
        assert gt is not None
        T_c_b = se3_inverse(np.asarray(seq.T_b_c[0]))
        at = {t: i for i, t in enumerate(gt.t_ns.tolist())}
        fixes = [f for f in seq.gps() if f.t_ns in at]  # the simulator's fixes fall on ground-truth stamps
        src = np.array([(gt.poses[at[f.t_ns]] @ T_c_b)[:3, 3] for f in fixes])
        R, t, _ = umeyama(src, np.array([f.p_w for f in fixes]), with_scale=False)
        frames = np.array([at[t] for t in seq.frame_t_ns.tolist()])
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, t
    est = Trajectory(gt.t_ns[frames], A @ gt.poses[frames])
    return float(evaluate(est, gt, align="none", max_dt_s=0.003).to_dict()["ate"]["rmse"])


MODES: dict[str, tuple[dict[str, bool], str]] = {
    "mono": ({}, "sim3"),
    "mono+odometry": ({"odometry": True}, "se3"),
    "mono+odometry+gps": ({"odometry": True, "gps": True}, "none"),
}


def bench_sequence(seq: Path, out_dir: Path, modes: list[str]) -> dict[str, Any]:
    """Every mode of ``modes``, the EKF and the bound on one sequence (module docstring)."""
    ekf, gt, n_fixes = ekf_on_sequence(seq)
    results: dict[str, Any] = {}
    for name in modes:
        flags, align = MODES[name]
        out = out_dir / name.replace("+", "_")
        report = run_sequence(seq, "mono", out, observe="thread", **flags)
        est = parse_tum((out / "trajectory.tum").read_text(), str(out / "trajectory.tum"))
        ev = evaluate(est, gt, align=align, max_dt_s=0.003).to_dict()  # type: ignore[arg-type]
        sim3 = evaluate(est, gt, align="sim3", max_dt_s=0.003).to_dict()
        results[name] = {
            "ate_rmse_m": ev["ate"]["rmse"],
            "alignment": align,
            "sim3_scale": sim3["scale"],
            "fps": report["fps"],
            "frames": report["frames_in"],
            "aiding": report.get("aiding"),
        }
    e = evaluate(ekf, gt, align="none", max_dt_s=0.003).to_dict()
    results["ekf"] = {"ate_rmse_m": e["ate"]["rmse"], "alignment": "none", "fixes_used": n_fixes}
    results["rigid fit bound"] = {"ate_rmse_m": rigid_fit_bound(seq), "alignment": "none"}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--data", type=Path, default=REPO / "data" / "fusion_ground", help="sequences (one per seed)"
    )
    ap.add_argument("--out", type=Path, default=REPO / "data" / "fusion_ground_runs", help="run outputs")
    ap.add_argument("--duration", type=float, default=20.0, help="sequence length [s] when simulating")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--sensors", choices=sorted(SENSORS), default="default")
    ap.add_argument("--modes", nargs="*", choices=list(MODES), default=list(MODES))
    args = ap.parse_args(argv)
    ratios = []
    for seed in args.seeds:
        name = f"{args.sensors}_{args.duration:g}s_seed{seed}"
        seq = simulated(args.data / name, args.duration, seed, args.sensors)
        results = bench_sequence(seq, args.out / name, args.modes)
        print(f"sequence {seq}")
        for mode, r in results.items():
            extra = f"  {r['fps']:.1f} frames/s" if "fps" in r else ""
            if mode == "mono+odometry":
                extra += f"  scale error {abs(r['sim3_scale'] - 1.0) * 100:.2f} %"
            print(f"  {mode:18s} ATE rmse {r['ate_rmse_m']:.4f} m ({r['alignment']}){extra}")
        if "mono+odometry+gps" in results:
            ratios.append(results["mono+odometry+gps"]["ate_rmse_m"] / results["ekf"]["ate_rmse_m"])
            print(f"  factor graph / EKF ATE {ratios[-1]:.2f}")
    if ratios:
        print(
            f"factor graph / EKF ATE over {len(ratios)} seeds: mean {np.mean(ratios):.2f}, max {np.max(ratios):.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
