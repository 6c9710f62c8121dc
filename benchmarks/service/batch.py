"""Batch throughput: ``slam-service upload`` through a server against the offline ``slam-service run``,
in interleaved pairs."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Literal

from benchmarks.service.common import REPO, UPLOAD_DONE, BenchError
from benchmarks.service.processes import load1
from benchmarks.service.servers import Server, start_server


@dataclass
class BatchRun:
    sequence: str
    how: Literal["offline", "service"]
    rep: int
    position: int  # 1: ran first in its repetition, 2: second
    frames: int
    wall_s: float  # the CLI command, start to exit
    inner_s: float  # offline: run_sequence's wall_time_s; service: the operation, created -> finished
    loop_fps: float | None  # offline: the tracking loop's frames/s
    open_s: float | None  # service: operation created -> its worker opened the session (unpack, spawn)
    ate_m: float | None
    load: tuple[float, float]


def _run(cmd: list[str], timeout_s: float) -> tuple[float, str]:
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise BenchError(f"{' '.join(cmd)}: exit status {p.returncode}: {p.stderr.strip()[-800:]}")
    return wall, p.stdout


def run_offline(name: str, seq: Path, out: Path, rep: int, position: int, timeout_s: float) -> BatchRun:
    load0 = load1()
    cmd = [sys.executable, "-m", "slam_service.cli", "run", str(seq), "--sensor", "rgbd", "--out", str(out)]
    wall, _ = _run(cmd, timeout_s)
    report = json.loads((out / "report.json").read_text())
    ev = report.get("evaluation") or {}
    return BatchRun(
        name,
        "offline",
        rep,
        position,
        int(report["frames_in"]),
        wall,
        float(report["wall_time_s"]),
        float(report["fps"]),
        None,
        ev.get("ate", {}).get("rmse"),
        (load0, load1()),
    )


def _worker_opened(log: Path, sid: str) -> datetime | None:
    """When the worker logged ``session <sid> open`` (worker.py's log format, local time)."""
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return None
    for line in text.splitlines():
        if f"session {sid} open" in line:
            try:
                return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").astimezone()
            except ValueError:
                return None
    return None


def run_service(
    server: Server, name: str, seq: Path, out: Path, rep: int, position: int, timeout_s: float
) -> BatchRun:
    from slam_service.client import SlamClient

    load0 = load1()
    cmd = [sys.executable, "-m", "slam_service.cli", "upload", str(seq), "--server", server.url]
    wall, stdout = _run([*cmd, "--sensor", "rgbd", "--out", str(out)], timeout_s)
    m = UPLOAD_DONE.search(stdout)
    if m is None:
        raise BenchError(f"slam-service upload printed no session id: {stdout!r}")
    sid = m.group(1)
    opened = _worker_opened(server.data_dir / "sessions" / sid / "logs" / "worker.log", sid)
    with SlamClient(server.url, max_retries=0) as c:
        op = c.get_operation(sid)  # the session's id is its operation's (operations.py)
        c.delete_session(sid)
    md = op.metadata
    metrics = out / "metrics.json"
    ate = json.loads(metrics.read_text())["ate"]["rmse"] if metrics.is_file() else None
    return BatchRun(
        name,
        "service",
        rep,
        position,
        md.frames_done,
        wall,
        (md.update_time - md.create_time).total_seconds(),
        None,
        None if opened is None else (opened - md.create_time).total_seconds(),
        ate,
        (load0, load1()),
    )


def run_batch(args: argparse.Namespace, work: Path) -> list[BatchRun]:
    """Module docstring, 3: alternating order, ``args.reps`` repetitions of each, one server for all."""
    data = work / "batch"
    extra = [] if args.batch_worker_nice is None else ["--batch-worker-nice", str(args.batch_worker_nice)]
    server = start_server("cli", data, work / "batch.log", args.max_live, extra=extra)
    runs: list[BatchRun] = []
    try:
        for spec in args.batch:
            name, _, path = spec.rpartition("=")
            seq = Path(path)
            name = name or seq.name
            if not seq.exists():
                print(f"batch: {seq} is absent: skipped", file=sys.stderr)
                continue
            for rep in range(args.reps):
                order: list[Literal["offline", "service"]] = (
                    ["offline", "service"] if rep % 2 == 0 else ["service", "offline"]
                )
                for pos, how in enumerate(order, 1):
                    out = work / f"batch-{how}-{seq.name}-{rep}"
                    if how == "offline":
                        r = run_offline(name, seq, out, rep + 1, pos, args.command_timeout)
                    else:
                        r = run_service(server, name, seq, out, rep + 1, pos, args.command_timeout)
                    shutil.rmtree(out, ignore_errors=True)
                    runs.append(r)
                    print(
                        f"  batch {name} rep {rep + 1} {how}: {r.frames} frames, {r.wall_s:.1f} s "
                        f"(load {r.load[0]:.1f} -> {r.load[1]:.1f})",
                        file=sys.stderr,
                        flush=True,
                    )
    finally:
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    return runs
