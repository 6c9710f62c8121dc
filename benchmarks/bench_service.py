"""The HTTP service against its targets (the parts are in benchmarks/service/).

Run: ``.venv/bin/python -m benchmarks.bench_service [--sessions 1 2 4] [--frames 200] [--reps 2] ...``.

Everything runs against real server subprocesses on loopback, never in this process:

1. Live ingest: ``PUT /v1/sessions/{id}/frames/{seq}`` acknowledgement latency (request sent to 202
   received, p50 / p99 / max) for 1, 2 and 4 sessions streaming at once, one thread per stream pacing at
   20 Hz on an absolute schedule (streams phase-staggered by ``1 / (n * rate)``, as independent cameras),
   with the real RGB-D frames of ``tum_7scenes_a`` (JPEG colour, 16-bit PNG depth; the session setup from
   its camera.yaml, as an upload builds it). Three servers: ``slam-service serve`` itself (a SLAM worker
   per live session on the same cores, capped at ``os.cpu_count()`` live sessions); the same app with the
   cap raised (``--max-live``) for the session counts above the CLI's cap; and the same app without a
   session manager (``build_service_app`` without hooks: frames stored and acknowledged, no worker), which
   isolates the API and the durable store.
2. Memory: RSS (``/proc/PID/status``: VmRSS, RssAnon, VmHWM; psutil is not installed) of every worker
   process and of the API process after the live streams, once the workers processed every frame (when
   all sessions are live), and the distinct worker processes seen while streaming (evictions and restores
   above the cap spawn new ones).
3. Batch throughput: ``slam-service upload`` through a ``slam-service serve`` against the offline
   ``slam-service run`` on the same sequence, both as the CLI subprocesses a user runs, in ``--reps``
   interleaved pairs (the two commands back to back, alternating which goes first); the overhead is the
   median over pairs of service / offline - 1, with its spread (DESIGN.md, "Tests and benchmarks":
   compare as a ratio measured in one run; a pair shares the machine's load).

Timings are not asserted anywhere: the tables go to the lead for ``benchmarks/RESULTS.md``. The machine is
shared, so each row carries the 1-minute load average when it started and ended.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path

from benchmarks.service.batch import BatchRun, run_batch
from benchmarks.service.common import CPUS, REPO, SHARED, Priority, ServerMode
from benchmarks.service.live import LiveResult, load_live_frames, run_live
from benchmarks.service.servers import serve_main
from benchmarks.service.tables import batch_tables, latency_table, memory_table, phase_table
from slam_service.service.worker import DEFAULT_WORKER_BACKGROUND, DEFAULT_WORKER_NICE, MAX_NICE


# ----------------------------------------------------------------------------------------------- main
def bench_main(args: argparse.Namespace, argv: Sequence[str]) -> int:
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    root = Path(args.work_dir)
    root.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench-service-", dir=root))
    live: list[LiveResult] = []
    batch: list[BatchRun] = []
    try:
        if "live" in args.only:
            setup, frames = load_live_frames(Path(args.live_sequence), args.frames)
            plan: list[tuple[ServerMode, int, int, Priority | None]] = [
                ("cli", n, CPUS, None) for n in args.sessions
            ]
            if args.max_live > 0:
                plan += [
                    ("max-live", n, args.max_live, None) for n in args.sessions if CPUS < n <= args.max_live
                ]
            for prio in args.compare_priority:
                plan += [
                    ("max-live", n, max(n, CPUS), prio)
                    for n in args.sessions
                    if n <= max(CPUS, args.max_live)
                ]
            plan += [("no-workers", n, 0, None) for n in args.sessions]
            plan = [p for p in plan if p[0] in args.modes]
            for mode, n, cap, prio in plan:
                what = "" if prio is None else f", workers nice +{prio[0]} {prio[1]}"
                print(f"live: {mode}, {n} session(s){what} ...", file=sys.stderr, flush=True)
                live.append(run_live(mode, n, cap, prio, setup, frames, args, work))
        if "batch" in args.only:
            print("batch ...", file=sys.stderr, flush=True)
            batch = run_batch(args, work)
    finally:
        if args.keep:
            print(f"kept {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)
    load_end = os.getloadavg()
    print(
        f"\nslam-service benchmarks, {datetime.now().astimezone():%Y-%m-%d %H:%M %Z}, {CPUS} cores; load "
        f"average (1/5/15 min) {'/'.join(f'{x:.1f}' for x in load_start)} at the start, "
        f"{'/'.join(f'{x:.1f}' for x in load_end)} at the end; {time.perf_counter() - t_start:.0f} s in all"
    )
    if live:
        print(
            f"\n### Acknowledgement latency of PUT frames: {args.rate:g} Hz per stream, {args.frames} frames "
            f"per stream ({Path(args.live_sequence).name}, rgbd)\n"
        )
        print(latency_table(live, 1.0 / args.rate))
        print("\n### Where the acknowledgement time goes (Server-Timing of the answers)\n")
        print(phase_table(live))
        print("\n### Memory per live session (after the streams)\n")
        print(
            memory_table(
                [r for r in live if r.mode != "no-workers"] + [r for r in live if r.mode == "no-workers"]
            )
        )
        for r in live:
            if r.mode != "no-workers":
                how = "all processed" if r.settled else "not all processed"
                print(
                    f"- {r.server}, {r.sessions} session(s): waited {r.settle_s:.0f} s for the workers ({how})"
                )
            for e in r.errors:
                print(f"- {r.server}, {r.sessions} session(s): {e}")
    if batch:
        print(
            f"\n### Batch throughput, rgbd: `slam-service upload` via `slam-service serve` vs `slam-service run` ({args.reps} repetitions, alternating)\n"
        )
        print(batch_tables(batch))
        print(
            "\n- command: the CLI subprocess from start to exit (`run`: read, track, write the outputs, evaluate; "
            "`upload`: zip, POST, poll, download, ground truth and metrics); the server was already running.\n"
            "- inside: `run`'s own wall_time_s (report.json: after interpreter start and imports) and, for the "
            "service, the operation from created to finished (unpack, worker spawn, tracking).\n"
            "- overhead per pair = service time / offline time - 1 of the two commands run back to back "
            "(the order alternates between pairs); the target is judged on the median pair. The mean-wall "
            "figure (mean service / mean offline - 1) is shown for comparison with earlier runs."
        )
    print(f"\ncommand: .venv/bin/python -m benchmarks.bench_service {' '.join(argv)}".rstrip())
    return 0


def _priority(text: str) -> Priority:
    """``NICE:normal|background`` (a --compare-priority value)."""
    nice, _, sched = text.partition(":")
    if not nice.isdigit() or not 0 <= int(nice) <= MAX_NICE or sched not in ("normal", "background"):
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected NICE:normal or NICE:background, NICE 0..{MAX_NICE}"
        )
    return int(nice), sched


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    sub = ap.add_subparsers(dest="command")
    ap.add_argument("--only", nargs="+", choices=["live", "batch"], default=["live", "batch"])
    ap.add_argument("--sessions", nargs="+", type=int, default=[1, 2, 4], help="live streams at once")
    ap.add_argument(
        "--modes",
        nargs="+",
        choices=["cli", "max-live", "no-workers"],
        default=["cli", "max-live", "no-workers"],
        help="live servers to run (module docstring, 1)",
    )
    ap.add_argument("--frames", type=int, default=200, help="frames per live stream")
    ap.add_argument("--rate", type=float, default=20.0, help="frames/s per live stream")
    ap.add_argument("--live-sequence", default=str(SHARED / "tum_7scenes_a"), help="rgbd TUM sequence")
    ap.add_argument(
        "--max-live",
        type=int,
        default=4,
        help="also run the session counts above the CLI's cap (the number of cores) on the same app with "
        "this cap; 0: do not",
    )
    ap.add_argument(
        "--compare-priority",
        nargs="*",
        type=_priority,
        default=[(0, "normal")],
        help="also run every session count (up to the caps) with the workers at these priorities, "
        "NICE:normal|background (0:normal: the API's priority), beside the default "
        f"+{DEFAULT_WORKER_NICE}:{'background' if DEFAULT_WORKER_BACKGROUND else 'normal'}",
    )
    ap.add_argument(
        "--settle-timeout", type=float, default=120.0, help="wait at most this for the workers [s]"
    )
    ap.add_argument(
        "--stall-s", type=float, default=15.0, help="stop waiting after no progress this long [s]"
    )
    ap.add_argument(
        "--batch",
        nargs="*",
        default=[f"tum_7scenes_a={SHARED / 'tum_7scenes_a'}", f"sample={REPO / 'data' / 'sample'}"],
        help="NAME=PATH of rgbd sequences for the batch comparison",
    )
    ap.add_argument(
        "--reps", type=int, default=5, help="interleaved (offline, service) pairs per batch sequence"
    )
    ap.add_argument(
        "--batch-worker-nice",
        type=int,
        help="the server's --batch-worker-nice for the batch comparison (default: serve's, 0)",
    )
    ap.add_argument("--command-timeout", type=float, default=900.0, help="per batch command [s]")
    ap.add_argument("--work-dir", default=str(REPO / "data" / "bench"), help="data dirs and outputs go here")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (server logs)")
    s = sub.add_parser("serve", help="(internal) the serve app with another cap, or without workers")
    s.add_argument("--data-dir", type=Path, required=True)
    s.add_argument("--port", type=int, default=0)
    s.add_argument("--log-level", default="warning")
    g = s.add_mutually_exclusive_group(required=True)
    g.add_argument("--max-live", type=int, help="live-session cap")
    g.add_argument("--no-workers", action="store_true", help="no session manager")
    s.add_argument("--worker-nice", type=int, help="workers' niceness increment (default: the settings')")
    s.add_argument(
        "--worker-sched", choices=["normal", "background"], help="workers' scheduling (worker.lower_priority)"
    )
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.command == "serve":
        return serve_main(args)
    if args.reps < 1 or args.frames < 1 or args.rate <= 0 or any(n < 1 for n in args.sessions):
        raise SystemExit("--reps, --frames, --sessions must be >= 1 and --rate > 0")
    with contextlib.suppress(KeyboardInterrupt):
        return bench_main(args, argv)
    return 130


if __name__ == "__main__":
    sys.exit(main())
