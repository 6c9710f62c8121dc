"""``slam-service optimize``: a 2D/3D pose graph file optimised with GTSAM."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


def _add_optimize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize",
        help="optimise a 2D/3D pose graph (g2o, TORO or GTSAM text) with GTSAM",
        description="Batch Levenberg-Marquardt, Gauss-Newton or Dogleg, or incremental iSAM2, from odometry "
        "or chordal (3D) / LAGO (2D) initial values, with a gauge prior on the lowest pose. Prints the "
        "initial and final cost (0.5 sum of squared whitened residuals, prior included), iterations, time.",
    )
    p.add_argument("graph", type=Path, help="pose graph file")
    p.add_argument("--method", choices=["lm", "gn", "dogleg", "isam2"], default="lm")
    p.add_argument("--init", choices=["odometry", "chordal", "lago"], default="odometry")
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--out", type=Path, default=None, help="write the optimised graph as g2o")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_cmd_optimize)


def _cmd_optimize(args: argparse.Namespace) -> int:
    from slam_service.backend.g2o import load_pose_graph, write_g2o
    from slam_service.backend.pose_graph import optimize_pose_graph

    if not args.graph.is_file():
        raise CliError(f"{args.graph}: no such file")
    pg = load_pose_graph(args.graph)
    r = optimize_pose_graph(pg, method=args.method, init=args.init, max_iterations=args.max_iterations)
    if args.out is not None and r.values is not None:
        write_g2o(args.out, pg, r.values)
    d = {
        "graph": str(args.graph),
        "dim": "3D" if pg.is3d else "2D",
        "poses": pg.num_poses,
        "edges": pg.num_edges,
        "method": str(r.method),
        "init": str(r.init),
        "initial_error": r.initial_error,
        "final_error": r.final_error,
        "iterations": r.iterations,
        "time_s": r.time_s,
        "init_time_s": r.init_time_s,
        "status": str(r.status),
        "message": r.message,
    }
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(
            f"{d['graph']}: {d['dim']}, {d['poses']} poses, {d['edges']} edges; {d['method']} from {d['init']}\n"
            f"cost {d['initial_error']:.6g} -> {d['final_error']:.6g} in {d['iterations']} iterations, "
            f"{d['time_s']:.3f} s (+ {d['init_time_s']:.3f} s init); status {d['status']} {d['message']}"
        )
    return EXIT_OK
