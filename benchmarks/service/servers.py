"""Service subprocesses on loopback: ``slam-service serve`` itself, or the same app with another live cap
or without workers (the ``serve`` subcommand of ``benchmarks.bench_service``)."""

from __future__ import annotations

import argparse
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from benchmarks.service.common import CPUS, READY, REPO, BenchError, Priority, ServerMode
from benchmarks.service.processes import ProcMem, children, read_mem, worker_session
from slam_service.service.worker import DEFAULT_WORKER_BACKGROUND, DEFAULT_WORKER_NICE


@dataclass
class Server:
    """A service subprocess on loopback."""

    proc: subprocess.Popen[str]
    url: str
    data_dir: Path
    mode: ServerMode
    cap: int | None  # live sessions with a worker (None: no workers at all)
    prio: Priority | None = None  # workers' niceness over the API's and class (None: the CLI's default)

    @property
    def label(self) -> str:
        n_inc, sched = self.prio or (
            DEFAULT_WORKER_NICE,
            "background" if DEFAULT_WORKER_BACKGROUND else "normal",
        )
        nice = f"workers nice +{n_inc}" + (", background" if sched == "background" else "")
        if self.mode == "cli":
            return f"`slam-service serve` (cap {self.cap}, {nice})"
        if self.mode == "max-live":
            return f"serve app, cap {self.cap}, {nice}"
        return "serve app, no workers"

    def workers(self) -> dict[int, str]:
        """Live worker processes: pid -> session id."""
        out = {}
        for pid in children(self.proc.pid):
            sid = worker_session(pid)
            if sid is not None:
                out[pid] = sid
        return out

    def api_mem(self) -> ProcMem | None:
        return read_mem(self.proc.pid)

    def stop(self, timeout_s: float = 60.0) -> None:
        """SIGTERM (uvicorn's graceful shutdown closes the store and the workers), then SIGKILL."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10.0)


def start_server(
    mode: ServerMode,
    data_dir: Path,
    log: Path,
    max_live: int,
    prio: Priority | None = None,
    timeout_s: float = 90.0,
    extra: Sequence[str] = (),
) -> Server:
    """``slam-service serve`` (mode cli), or this module's :func:`serve_main` (max-live, no-workers), on
    port 0; waits for its ``listening on URL`` line. ``prio``: the workers' niceness and scheduling
    (max-live only)."""
    base = ["--data-dir", str(data_dir), "--port", "0", "--log-level", "warning"]
    if mode == "cli":
        cmd = [sys.executable, "-m", "slam_service.cli", "serve", *base, *extra]
        cap: int | None = CPUS
    elif mode == "max-live":
        cmd = [sys.executable, "-m", "benchmarks.bench_service", "serve", *base, "--max-live", str(max_live)]
        if prio is not None:
            cmd += ["--worker-nice", str(prio[0]), "--worker-sched", prio[1]]
        cap = max_live
    else:
        cmd = [sys.executable, "-m", "benchmarks.bench_service", "serve", *base, "--no-workers"]
        cap = None
    err = open(log, "a")  # the server's stderr; Popen keeps its own copy
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=err, text=True)
    err.close()
    lines: queue.Queue[str | None] = queue.Queue()

    def drain() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=drain, name="server-stdout", daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.01))
        except queue.Empty:
            proc.kill()
            raise BenchError(f"{' '.join(cmd)}: not listening after {timeout_s:g} s (log: {log})") from None
        if line is None:
            raise BenchError(f"{' '.join(cmd)}: exited with {proc.wait()} before listening (log: {log})")
        m = READY.search(line)
        if m:
            return Server(proc, m.group(1), data_dir, mode, cap, prio if mode == "max-live" else None)


def serve_main(args: argparse.Namespace) -> int:
    """The app of ``slam-service serve`` (``_cmd_serve`` in slam_service/cli/serve.py) with a different
    live-session cap, or without a session manager at all (no worker processes: frames are only stored and
    acknowledged)."""
    from api.routes_results import results_router
    from api.routes_uploads import uploads_router
    from api.service_app import build_service_app
    from api.settings import Settings
    from slam_service.cli.serve import session_manager_factory
    from slam_service.service.server import serve
    from slam_service.service.session_errors import CapacityError

    settings = Settings(
        data_dir=args.data_dir,
        host="127.0.0.1",
        port=args.port,
        max_live_sessions=args.max_live,
        **({} if args.worker_nice is None else {"worker_nice": args.worker_nice}),
        **({} if args.worker_sched is None else {"worker_background": args.worker_sched == "background"}),
    )
    if args.no_workers:
        app = build_service_app(settings)
    else:
        manager = session_manager_factory(settings)  # exactly what `slam-service serve` runs
        app = build_service_app(
            settings,
            routers=(results_router, uploads_router),
            hooks_factory=manager,
            status_for={CapacityError: 503},
        )
    serve(
        settings,
        app,
        log_level=args.log_level,
        on_ready=lambda url: print(f"slam-service listening on {url}", flush=True),
    )
    return 0
