"""Accuracy and speed of `slam-service run` on the target sequences.

Run: ``.venv/bin/python -m benchmarks.bench_pipeline [--only NAME ...] [--out data/bench]``.

Each case runs the offline pipeline exactly as the CLI does (``run_sequence``) and prints one markdown
row: ATE RMSE (alignment as the target says), frames tracked, frames/s of the tracking loop, keyframes,
median / p95 per-stage times and peak memory. Cases whose data is absent are reported as skipped with
the command that makes the data. Nothing here is asserted: the figures go to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from slam_service.config import PipelineConfig
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import RunSensor, run_sequence
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


@dataclass(frozen=True)
class Case:
    name: str
    path: Path
    sensor: RunSensor
    target: str
    make: str = ""


def cases(data: Path) -> list[Case]:
    return [
        Case("tum_7scenes_a rgbd", SHARED / "tum_7scenes_a", "rgbd", "<= 0.035 m SE(3), >= 30 fps"),
        Case("tum_7scenes_a mono", SHARED / "tum_7scenes_a", "mono", "<= 0.04 m Sim(3), >= 30 fps"),
        Case(
            "kitti_frag_1 mono", SHARED / "kitti_frag_1", "mono", "<= 0.6 m Sim(3), >= 95% tracked, >= 10 fps"
        ),
        Case(
            "euroc_v102_rendered stereo",
            data / "euroc_v102_rendered",
            "stereo",
            "<= 0.05 m SE(3), >= 20 fps",
            "PYTHON=.venv/bin/python ../shared/tools/render_euroc_v102.sh data/euroc_v102_rendered",
        ),
        Case(
            "euroc_v102_rendered stereo-inertial",
            data / "euroc_v102_rendered",
            "stereo-inertial",
            "<= 0.012 m SE(3), >= 25 fps",
            "PYTHON=.venv/bin/python ../shared/tools/render_euroc_v102.sh data/euroc_v102_rendered",
        ),
        Case(
            "euroc_v102_rendered mono-inertial",
            data / "euroc_v102_rendered",
            "mono-inertial",
            "<= 0.030 m SE(3), scale error <= 1 %, initialised within 3 s, >= 25 fps",
            "PYTHON=.venv/bin/python ../shared/tools/render_euroc_v102.sh data/euroc_v102_rendered",
        ),
        Case(
            "simulated stereo (seed 0, 30 s)",
            data / "sim_stereo_30s",
            "stereo",
            "<= 0.05 m SE(3), >= 20 fps",
            "made by this script",
        ),
    ]


def _ensure_sim(path: Path) -> None:
    if (path / "mav0").is_dir():
        return
    cfg = SimulationConfig.model_validate(
        {"layout": "euroc", "sensor": "stereo", "duration_s": 30.0, "seed": 0}
    )
    simulate_sequence(cfg, path)


def run_case(case: Case, out: Path, detector: str | None = None) -> dict[str, Any]:
    if case.name.startswith("simulated"):
        _ensure_sim(case.path)
    if not case.path.exists():
        return {"case": case.name, "skipped": f"no data; make it with: {case.make}"}
    t0 = time.perf_counter()
    config = None
    name = case.name.replace(" ", "_").replace("(", "").replace(")", "")
    if detector is not None:  # as `slam-service run --detector NAME`
        config = PipelineConfig.model_validate({"features": {"name": detector}})
        name = f"{name}_{detector}"
    try:
        r = run_sequence(case.path, case.sensor, out / name, config=config, observe="auto")  # as the CLI
    except ValueError as e:
        return {"case": case.name, "skipped": str(e).splitlines()[0]}
    r["case"] = case.name
    r["bench_wall_s"] = time.perf_counter() - t0
    return r


def row(case: Case, r: dict[str, Any]) -> str:
    if "skipped" in r:
        return f"| {case.name} | {case.target} | not measured: {r['skipped']} | | | | | |"
    ev = r.get("evaluation") or {}
    ate = ev.get("ate", {}).get("rmse", float("nan"))
    st = r["stage_ms"]
    stages = ", ".join(f"{k} {v['median']:.1f}/{v['p95']:.1f}" for k, v in st.items())
    return (
        f"| {case.name} | {case.target} | {ate:.4f} m ({ev.get('alignment', '-')}) | "
        f"{r['frames_tracked']}/{r['frames_in']} | {r['fps']:.1f} | {r['keyframes']} | {stages} | "
        f"{r['peak_memory_mb']:.0f} MB |"
    )


def memory_table(case: Case, out: Path, fractions: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)) -> None:
    """Peak memory against the number of frames of one sequence: the first 25/50/75/100 % of its frames
    (the map grows with keyframes and landmarks; images must not accumulate)."""
    with open_sequence(case.path) as seq:
        total = len(seq.frame_list)
    print("| frames | keyframes | landmarks | peak memory | MB per 100 frames above the first row |")
    print("|---|---|---|---|---|")
    first: tuple[int, float] | None = None
    for f in fractions:
        n = max(1, round(total * f))
        # a fresh process per run: ru_maxrss is a peak over the process's whole life
        run_out = out / f"memory_{n}"
        cmd = [sys.executable, "-m", "slam_service.cli", "run", str(case.path), "--sensor", case.sensor]
        subprocess.run([*cmd, "--max-frames", str(n), "--out", str(run_out)], check=True, capture_output=True)
        r = json.loads((run_out / "report.json").read_text())
        mem = float(r["peak_memory_mb"])
        slope = "" if first is None else f"{100.0 * (mem - first[1]) / (n - first[0]):.1f}"
        first = first or (n, mem)
        print(f"| {n} | {r['keyframes']} | {r['landmarks']} | {mem:.0f} MB | {slope} |", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data", help="generated data folder")
    ap.add_argument("--out", type=Path, default=REPO / "data" / "bench", help="run outputs")
    ap.add_argument("--only", nargs="*", default=None, help="cases whose name contains one of these")
    ap.add_argument(
        "--detector",
        choices=["harris", "harris-multiscale", "sift", "orb"],
        default=None,
        help="the detector of every run (default: the configuration's, harris)",
    )
    ap.add_argument(
        "--memory", default=None, help="instead: peak memory against frame count for the case with this name"
    )
    args = ap.parse_args(argv)
    if args.memory:
        case = next(c for c in cases(args.data) if args.memory in c.name)
        memory_table(case, args.out)
        return 0
    print(
        "| sequence | target | ATE RMSE | tracked | frames/s | keyframes | stage ms median/p95 | peak memory |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for case in cases(args.data):
        if args.only and not any(o in case.name for o in args.only):
            continue
        print(row(case, run_case(case, args.out, args.detector)), flush=True)
    print(f"\ncommand: .venv/bin/python -m benchmarks.bench_pipeline {' '.join(argv or sys.argv[1:])}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
