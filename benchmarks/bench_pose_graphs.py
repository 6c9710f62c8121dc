"""Pose-graph benchmark: every graph in ../shared/data/pose_graphs with every
batch method (lm, gn, dogleg) and initialisation that applies, plus iSAM2 (odometry: poses arrive in
key order, as an online system sees them), printed as markdown tables with gtsam 4.3.0's reference
(EXPECTED.md) beside our LM results, and iSAM2 against batch LM.

    .venv/bin/python benchmarks/bench_pose_graphs.py [--data DIR] [--only NAME ...] [--methods lm,isam2]

Progress goes to stderr, the tables to stdout. Runs are sequential (gtsam holds the GIL; the machine
has 2 shared cores): the full run takes several minutes.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import math
import platform
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from slam_service.backend.g2o import PoseGraphError, load_pose_graph
from slam_service.backend.pose_graph import Init, Method, Status, applicable_inits, optimize_pose_graph

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "pose_graphs"
GRAPH_SUFFIXES = (".g2o", ".txt", ".graph")
_EXPECTED_INIT = {"odometry": "odometry", "chordal": "chordal", "LAGO": "lago"}
LOCAL_MINIMUM = 1e-3  # a run this far (relative) above the file's best final error is flagged


@dataclass
class Row:
    file: str
    dim: str
    poses: int
    edges: int
    method: str
    init: str
    initial_error: float
    final_error: float
    iterations: int
    time_s: float
    init_time_s: float
    status: str
    message: str


def expected_lm(path: Path) -> dict[tuple[str, str], float]:
    """(file, init) -> gtsam's final error from EXPECTED.md's batch LM table (rows that ran)."""
    out: dict[tuple[str, str], float] = {}
    if not path.is_file():
        return out
    text = path.read_text()
    table = text.split("## Batch LM", 1)[-1].split("Notes on individual files", 1)[0]
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 11 and cells[4] in _EXPECTED_INIT and cells[6]:
            out[(cells[0], _EXPECTED_INIT[cells[4]])] = float(cells[6])
    # Supplementary: sphere_smallnoise.graph parsed by hand with unit noise (as our reader does).
    for m in re.finditer(
        r"sphere_smallnoise_unitnoise_(odom|chordal): initial error \S+, final error ([^,\s]+)", text
    ):
        out[("gtsam/sphere_smallnoise.graph", "odometry" if m[1] == "odom" else "chordal")] = float(m[2])
    return out


def ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) else math.nan


def g(x: float) -> str:
    return "" if math.isnan(x) else f"{x:.6g}"


def run_file(
    path: Path, name: str, methods: list[Method], isam2_time_limit: float
) -> tuple[list[Row], list[str]]:
    print(f"[{time.strftime('%H:%M:%S')}] {name}", file=sys.stderr, flush=True)
    try:
        pg = load_pose_graph(path)
    except PoseGraphError as e:
        return [Row(name, "", 0, 0, "", "", math.nan, math.nan, 0, 0.0, 0.0, "unreadable", str(e))], []
    rows = []
    for method in methods:
        inits = (Init.ODOMETRY,) if method is Method.ISAM2 else applicable_inits(pg.is3d)
        for init in inits:
            limit = isam2_time_limit if method is Method.ISAM2 else None
            r = optimize_pose_graph(pg, method, init, time_limit_s=limit)
            print(
                f"    {method:6s} {init:8s} final {g(r.final_error):>12s} iters {r.iterations:5d} "
                f"time {r.time_s:8.3f}s {r.status}",
                file=sys.stderr,
                flush=True,
            )
            rows.append(
                Row(
                    name,
                    "3D" if pg.is3d else "2D",
                    pg.num_poses,
                    pg.num_edges,
                    str(method),
                    str(init),
                    r.initial_error,
                    r.final_error,
                    r.iterations,
                    r.time_s,
                    r.init_time_s,
                    str(r.status),
                    r.message,
                )
            )
    return rows, list(pg.notes)


def flag_local_minima(rows: list[Row]) -> None:
    """Like EXPECTED.md: a run whose final error is > 0.1 % above the file's best is a local minimum."""
    best: dict[str, float] = {}
    for r in rows:
        if math.isfinite(r.final_error):
            best[r.file] = min(best.get(r.file, math.inf), r.final_error)
    for r in rows:
        b = best.get(r.file, math.nan)
        if math.isfinite(r.final_error) and r.final_error > b * (1 + LOCAL_MINIMUM) + 1e-12:
            r.status += f"; local minimum ({r.final_error / b:.4g}x best)"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder of pose graphs (recursive)")
    ap.add_argument("--only", nargs="*", default=None, help="run only files whose path contains one of these")
    ap.add_argument(
        "--methods", default="lm,gn,dogleg,isam2", help="comma-separated subset of lm,gn,dogleg,isam2"
    )
    ap.add_argument(
        "--isam2-time-limit",
        type=float,
        default=180.0,
        help="seconds per iSAM2 run before it stops adding poses",
    )
    args = ap.parse_args(argv)
    methods = [Method(m) for m in args.methods.split(",")]
    files = sorted(p for p in args.data.rglob("*") if p.suffix in GRAPH_SUFFIXES and p.is_file())
    if args.only:
        files = [p for p in files if any(s in str(p) for s in args.only)]
    expected = expected_lm(args.data / "EXPECTED.md")

    t0 = time.perf_counter()
    rows: list[Row] = []
    notes: dict[str, list[str]] = {}
    for p in files:
        name = p.relative_to(args.data).as_posix()
        file_rows, file_notes = run_file(p, name, methods, args.isam2_time_limit)
        rows += file_rows
        if file_notes:
            notes[name] = file_notes
    flag_local_minima(rows)
    wall = time.perf_counter() - t0

    print(
        f"Pose graphs: gtsam {importlib.metadata.version('gtsam')}, Python {platform.python_version()}, "
        f"{platform.machine()}; total wall time {wall:.0f} s. Errors are graph.error with the gauge prior; "
        "time is optimize() only (iSAM2: all updates); 'EXPECTED' is gtsam's LM final error from EXPECTED.md.\n"
    )
    print(
        "| file | dim | poses | edges | method | init | initial error | final error | iterations | time [s] "
        "| init time [s] | EXPECTED | status |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        exp = expected.get((r.file, r.init), math.nan) if r.method == "lm" else math.nan
        if not math.isnan(exp) and math.isfinite(r.final_error):
            match = "=" if abs(r.final_error - exp) <= 1e-4 * abs(exp) + 1e-10 else "DIFFERS"
            exp_cell = f"{g(exp)} {match}"
        else:
            exp_cell = ""
        status = r.status + (f": {r.message[:120]}" if r.message and r.status != "ok" else "")
        print(
            f"| {r.file} | {r.dim} | {r.poses} | {r.edges} | {r.method} | {r.init} | {g(r.initial_error)} "
            f"| {g(r.final_error)} | {r.iterations} | {r.time_s:.3g} | {r.init_time_s:.3g} | {exp_cell} | {status} |"
        )

    lm = {r.file: r for r in rows if r.method == "lm" and r.init == "odometry"}
    isam = {r.file: r for r in rows if r.method == "isam2"}
    best: dict[str, Row] = {}
    for r in rows:
        if r.method != "isam2" and math.isfinite(r.final_error):
            if r.file not in best or r.final_error < best[r.file].final_error:
                best[r.file] = r
    if isam:
        print(
            f"\niSAM2 (poses in key order, relinearizeThreshold 0.1, relinearizeSkip 1, 5 extra updates, "
            f"stopped at {args.isam2_time_limit:.0f} s) vs batch LM from odometry, and vs the best batch run:\n"
        )
        print(
            "| file | poses | LM final error | iSAM2 final error | ratio iSAM2/LM | agree (0.1 %) "
            "| best batch (method/init) | ratio iSAM2/best | LM time [s] | iSAM2 time [s] | iSAM2 status |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for name, ri in isam.items():
            rl = lm.get(name)
            if rl is None:
                continue
            rb = best.get(name)
            both = rl.status.startswith(str(Status.OK)) and ri.status.startswith(str(Status.OK))
            close = abs(ri.final_error - rl.final_error) <= 1e-3 * rl.final_error + 1e-9
            agree = ("yes" if close else "NO") if both else "n/a (not both ok)"
            best_cell = f"{g(rb.final_error)} ({rb.method}/{rb.init})" if rb else ""
            print(
                f"| {name} | {rl.poses} | {g(rl.final_error)} | {g(ri.final_error)} "
                f"| {g(ratio(ri.final_error, rl.final_error))} | {agree} | {best_cell} "
                f"| {g(ratio(ri.final_error, rb.final_error) if rb else math.nan)} "
                f"| {rl.time_s:.3g} | {ri.time_s:.3g} | {ri.status} |"
            )
    if notes:
        print("\nReader notes:\n")
        for name, ns in notes.items():
            print(f"- {name}: " + "; ".join(ns))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
