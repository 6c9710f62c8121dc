"""``slam-service eval``: the accuracy of an estimated trajectory against ground truth (ATE, RPE, drift)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="accuracy of an estimated trajectory against ground truth (ATE, RPE, drift)",
        description="ATE after SE(3)/Sim(3) Umeyama alignment, RPE and KITTI-style drift. "
        "Formats: TUM (.txt/.tum, 8 columns), KITTI (12 columns; --est-times/--ref-times for "
        "timestamps, otherwise poses are matched by index) and EuRoC/ASL csv.",
    )
    p.add_argument("estimate", type=Path, help="estimated trajectory file")
    p.add_argument("ground_truth", type=Path, help="ground-truth trajectory file")
    p.add_argument("--align", choices=["se3", "sim3", "none"], default="se3", help="alignment (default se3)")
    p.add_argument("--est-format", choices=["auto", "tum", "kitti", "euroc"], default="auto")
    p.add_argument("--ref-format", choices=["auto", "tum", "kitti", "euroc"], default="auto")
    p.add_argument("--est-times", type=Path, default=None, help="KITTI times.txt of the estimate")
    p.add_argument("--ref-times", type=Path, default=None, help="KITTI times.txt of the ground truth")
    p.add_argument("--max-dt", type=float, default=0.01, help="timestamp association tolerance [s]")
    p.add_argument("--rpe-delta", type=float, default=1.0, help="RPE delta (default 1)")
    p.add_argument("--rpe-unit", choices=["f", "m"], default="f", help="RPE delta unit: frames or metres")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG plot (top view, error over time)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    from slam_service.eval import evaluate
    from slam_service.io.trajectory_io import read_trajectory

    for path in (args.estimate, args.ground_truth):
        if not path.is_file():
            raise CliError(f"{path}: no such file")
    est = read_trajectory(args.estimate, args.est_format, times_path=args.est_times)
    ref = read_trajectory(args.ground_truth, args.ref_format, times_path=args.ref_times)
    report = evaluate(
        est,
        ref,
        align=args.align,
        max_dt_s=args.max_dt,
        rpe_delta=args.rpe_delta,
        rpe_unit=args.rpe_unit,
        plot_path=args.plot,
    )
    d = report.to_dict()
    if args.json:
        json.dump(d, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        ate = d["ate"]
        print(
            f"matched poses : {d['matched']} (estimate {d['estimate_poses']}, reference {d['reference_poses']})"
        )
        print(f"alignment     : {d['alignment']} (scale {d['scale']:.6f})")
        print(
            f"ATE [m]       : rmse {ate['rmse']:.6f}  mean {ate['mean']:.6f}  "
            f"median {ate['median']:.6f}  max {ate['max']:.6f}"
        )
        rpe = d["rpe"]
        print(
            f"RPE [m]       : rmse {rpe['trans']['rmse']:.6f} per {rpe['delta']:g} {rpe['unit']}  "
            f"[deg] rmse {rpe['rot_deg']['rmse']:.6f}"
        )
        if d.get("drift"):
            print(
                f"drift         : {d['drift']['mean_trans_pct']:.3f} %  {d['drift']['mean_rot_deg_per_m']:.5f} deg/m "
                f"over {d['drift']['n_segments']} segments of {d['drift']['lengths_m']} m"
            )
        if args.plot:
            print(f"plot          : {args.plot}")
    return EXIT_OK
