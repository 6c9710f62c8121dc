"""Ground robot with a forward mono camera, wheel odometry and GPS: the factor graph against the EKF.

Run: ``.venv/bin/python -m benchmarks.fusion_ground [--data data/fusion_ground] [--duration 60] [--seed 0]``

The sequence is simulated once (``slam-service simulate --vehicle ground --sensor mono --layout tum``,
376 x 240 at 20 Hz; odometry 50 Hz, GPS 5 Hz with sigma 0.3 m) and run as ``slam-service run`` runs it
(``run_sequence``) three ways: mono (visual only, scored after a Sim(3) fit), mono + odometry (metric:
scored after an SE(3) fit, and the scale a Sim(3) fit still finds), mono + odometry + GPS (scored with no
alignment: the output is in the fixes' frame, the simulator's world). The EKF of ``make demo``
(``filters/ground_robot``, ``demo.ekf_on_sequence``) fuses the same odometry and fixes, started at the true first pose (which only
favours it), and is scored the same way on the camera (its planar body pose through T_b_c, at z = 0).
Figures are measured in this run; frames/s of the runs compare only with each other.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from slam_service.demo import ekf_on_sequence
from slam_service.eval import evaluate
from slam_service.io.trajectory_io import parse_tum
from slam_service.pipeline.run import run_sequence
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

REPO = Path(__file__).resolve().parents[1]


def simulated(path: Path, duration_s: float, seed: int) -> Path:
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
            }
        )
        simulate_sequence(config, path)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data" / "fusion_ground", help="the sequence folder")
    ap.add_argument("--out", type=Path, default=REPO / "data" / "fusion_ground_runs", help="run outputs")
    ap.add_argument("--duration", type=float, default=60.0, help="sequence length [s] when simulating")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    seq = simulated(args.data, args.duration, args.seed)
    ekf, gt, n_fixes = ekf_on_sequence(seq)
    results: dict[str, Any] = {}
    modes = {
        "mono": ({}, "sim3"),
        "mono+odometry": ({"odometry": True}, "se3"),
        "mono+odometry+gps": ({"odometry": True, "gps": True}, "none"),
    }
    for name, (flags, align) in modes.items():
        out = args.out / name.replace("+", "_")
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
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    fused, ekf_ate = results["mono+odometry+gps"]["ate_rmse_m"], results["ekf"]["ate_rmse_m"]
    print(f"sequence {seq} ({results['mono']['frames']} frames)")
    for name, r in results.items():
        extra = f"  {r['fps']:.1f} frames/s" if "fps" in r else ""
        if name == "mono+odometry":
            extra += f"  scale error {abs(r['sim3_scale'] - 1.0) * 100:.2f} %"
        print(f"{name:18s} ATE rmse {r['ate_rmse_m']:.4f} m ({r['alignment']}){extra}")
    print(
        f"factor graph / EKF ATE {fused / ekf_ate:.2f} (target <= 0.5); fused frames/s / visual "
        f"{results['mono+odometry+gps']['fps'] / results['mono']['fps']:.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
