"""The HTTP service against its targets (issue 3, "Tests and measurements": the Benchmarks sentence).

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
import json
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

import numpy as np

from slam_service.service.worker import DEFAULT_WORKER_BACKGROUND, DEFAULT_WORKER_NICE, MAX_NICE

if TYPE_CHECKING:
    from slam_service.client import SlamClient

REPO: Final = Path(__file__).resolve().parents[1]
SHARED: Final = REPO.parent / "shared" / "data"
READY: Final = re.compile(r"slam-service listening on (\S+)")
WORKER_LOG: Final = re.compile(r"/sessions/([^/]+)/logs/")
UPLOAD_DONE: Final = re.compile(r"in session (\S+), ")
CPUS: Final = os.cpu_count() or 1
ServerMode = Literal["cli", "max-live", "no-workers"]
Priority = tuple[int, str]  # workers' niceness increment, "normal" | "background" (worker.lower_priority)


class BenchError(RuntimeError):
    """The benchmark cannot go on (a server or a command failed; the message says which and why)."""


# ------------------------------------------------------------------------------------------ processes
@dataclass(frozen=True)
class ProcMem:
    """Memory of one process [MB] from ``/proc/PID/status``: resident, resident anonymous, peak resident."""

    pid: int
    rss_mb: float
    anon_mb: float
    hwm_mb: float


def read_mem(pid: int) -> ProcMem | None:
    """VmRSS / RssAnon / VmHWM of ``pid``, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    want = ("VmRSS", "RssAnon", "VmHWM")
    kb = {k: float(v.split()[0]) for k, _, v in (ln.partition(":") for ln in text.splitlines()) if k in want}
    try:
        return ProcMem(pid, kb["VmRSS"] / 1024, kb["RssAnon"] / 1024, kb["VmHWM"] / 1024)
    except KeyError:  # a zombie has no memory lines
        return None


def children(pid: int) -> list[int]:
    """Direct child processes of ``pid`` (field 4 of ``/proc/*/stat``)."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            out.append(int(d.name))
    return out


def worker_session(pid: int) -> str | None:
    """The session of a worker process: its stdout is ``sessions/<id>/logs/worker.log`` (worker.py)
    after it started; None for another process (multiprocessing's resource tracker) or a worker still
    starting."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        if b"spawn_main" not in cmd:
            return None
        m = WORKER_LOG.search(os.readlink(f"/proc/{pid}/fd/1"))
    except OSError:
        return None
    return m.group(1) if m else None


def cpu_s(pid: int) -> float | None:
    """User + system CPU time of ``pid`` [s] (fields 14 and 15 of ``/proc/PID/stat``), None when gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_delay_s(pid: int) -> float | None:
    """Time the threads of ``pid`` spent runnable but waiting for a CPU [s]: the sum over its live threads
    of field 2 of ``/proc/PID/task/TID/schedstat`` (the kernel's run-queue delay), None when gone."""
    total = 0
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return None
    for t in tasks:
        try:
            total += int((t / "schedstat").read_text().split()[1])
        except (OSError, IndexError, ValueError):
            continue  # a thread that ended meanwhile
    return total / 1e9


def load1() -> float:
    return os.getloadavg()[0]


# -------------------------------------------------------------------------------------------- servers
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
    """The app of ``slam-service serve`` (cli.py ``_cmd_serve``) with a different live-session cap, or
    without a session manager at all (no worker processes: frames are only stored and acknowledged)."""
    from api.routes_results import results_router
    from api.routes_uploads import uploads_router
    from api.service_app import build_service_app
    from api.settings import Settings
    from slam_service.cli import session_manager_factory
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


# ------------------------------------------------------------------------------------------ live ingest
@dataclass(frozen=True)
class LiveFrame:
    t_ns: int
    image: bytes
    depth: bytes


def load_live_frames(sequence: Path, n: int) -> tuple[dict[str, Any], list[LiveFrame]]:
    """The rgbd session setup of ``sequence`` (``upload_input.session_setup``: what an upload creates) and
    its first ``n`` frames' encoded bytes."""
    from slam_service.io.sequence import open_sequence
    from slam_service.service.upload_input import frame_parts, session_setup

    with open_sequence(sequence) as seq:
        setup = session_setup(seq, "rgbd")
        if len(seq.frame_list) < n:
            raise BenchError(f"{sequence}: {len(seq.frame_list)} frames, fewer than --frames {n}")
        frames = []
        for fr in seq.frame_list[:n]:
            parts = frame_parts(fr, "rgbd")
            frames.append(LiveFrame(fr.t_ns, parts["image"], parts["depth"]))
    return setup, frames


@dataclass
class Ack:
    stream: int
    seq: int
    late_s: float  # send start minus its scheduled time
    latency_s: float
    status: int  # 202, an HTTP error status, or -1 for a transport error
    phases_s: dict[str, float] = field(default_factory=dict)  # the answer's Server-Timing (routes_frames)


def parse_server_timing(value: str | None) -> dict[str, float]:
    """``name;dur=ms, ...`` (W3C Server Timing) -> {name: seconds}; entries without a duration are skipped."""
    out: dict[str, float] = {}
    for item in (value or "").split(","):
        name, *params = (x.strip() for x in item.split(";"))
        for p in params:
            key, _, dur = p.partition("=")
            if key == "dur" and name:
                with contextlib.suppress(ValueError):
                    out[name] = float(dur) / 1e3
    return out


@dataclass
class LiveResult:
    server: str
    mode: ServerMode
    sessions: int
    frames: int
    acks: list[Ack]
    load: tuple[float, float]
    stream_s: float
    api_idle: ProcMem | None = None
    api_end: ProcMem | None = None
    workers_seen: int = 0
    worker_mem: list[tuple[str, ProcMem, int | None]] = field(default_factory=list)  # sid, mem, processed
    settle_s: float = 0.0
    settled: bool = False
    not_ingested: int = 0  # times a session's acknowledged frames waited without a worker (server log)
    api_cpu_s: float = 0.0  # CPU time of the API process while streaming
    worker_cpu_s: float = 0.0  # CPU time of all workers while streaming
    api_wait_s: float = 0.0  # run-queue wait of the API process's threads while streaming
    errors: list[str] = field(default_factory=list)


def stream_client(url: str) -> tuple[SlamClient, list[str | None]]:
    """A client whose answers' ``Server-Timing`` header is appended to the returned list."""
    import httpx

    from slam_service.client import SlamClient

    timings: list[str | None] = []

    def hook(response: httpx.Response) -> None:
        timings.append(response.headers.get("server-timing"))

    http = httpx.Client(base_url=url, timeout=60.0, event_hooks={"response": [hook]})
    return SlamClient(url, max_retries=0, timeout=60.0, http=http), timings


def _stream(
    client: tuple[SlamClient, list[str | None]],
    sid: str,
    k: int,
    frames: list[LiveFrame],
    t0: float,
    period: float,
    out: list[Ack],
) -> None:
    import httpx

    from slam_service.client import ClientError

    c, timings = client
    for i, fr in enumerate(frames):
        due = t0 + i * period
        wait = due - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        start = time.perf_counter()
        timings.clear()
        try:
            c.put_frame(sid, i, fr.image, t_ns=fr.t_ns, depth=fr.depth)
            status = 202
        except ClientError as e:
            status = e.status
        except httpx.HTTPError:
            status = -1
        latency = time.perf_counter() - start
        phases = parse_server_timing(timings[-1] if timings else None)
        out.append(Ack(k, i, start - due, latency, status, phases))


class _Sampler:
    """Polls the server's children every ``interval`` s: the distinct worker pids (a worker evicted and
    restored is a new one) and the latest CPU time of each, so a worker gone meanwhile still counts."""

    def __init__(self, server: Server, interval: float = 0.5) -> None:
        self.server = server
        self.interval = interval
        self.seen: dict[int, str] = {}
        self.cpu: dict[int, float] = {}
        self.api_wait = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="proc-sampler", daemon=True)

    def poll(self) -> tuple[float, float, float]:
        """Update; return the CPU seconds of the API process and of every worker seen so far, and the
        run-queue wait of the API process's threads [s]."""
        with self._lock:
            workers = self.server.workers()
            self.seen.update(workers)
            for pid in (*workers, self.server.proc.pid):
                c = cpu_s(pid)
                if c is not None:
                    self.cpu[pid] = c
            wait = run_delay_s(self.server.proc.pid)
            if wait is not None:
                self.api_wait = wait
            api = self.cpu.get(self.server.proc.pid, 0.0)
            return api, sum(c for pid, c in self.cpu.items() if pid in self.seen), self.api_wait

    def _run(self) -> None:
        while not self._stop.is_set():
            self.poll()
            self._stop.wait(self.interval)

    def __enter__(self) -> _Sampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.poll()


def _processed(client: SlamClient, sid: str) -> int | None:
    """Frames the session's engine has an estimate for (the seq of its latest pose + 1)."""
    from slam_service.client import ClientError

    try:
        pose = client.pose(sid)
    except ClientError:
        return None
    return None if pose.seq is None else pose.seq + 1


def run_live(
    mode: ServerMode,
    n: int,
    cap: int,
    prio: Priority | None,
    setup: dict[str, Any],
    frames: list[LiveFrame],
    args: argparse.Namespace,
    work: Path,
) -> LiveResult:
    """One live configuration on a fresh server (module docstring, 1 and 2)."""
    from slam_service.client import ClientError, SlamClient

    tag = f"{mode}-{n}" + ("" if prio is None else f"-nice{prio[0]}-{prio[1]}")
    data = work / f"live-{tag}"
    log = work / f"live-{tag}.log"
    server = start_server(mode, data, log, cap, prio)
    load0 = load1()
    result = LiveResult(server.label, mode, n, len(frames), [], (load0, load0), 0.0)
    try:
        result.api_idle = server.api_mem()
        admin = SlamClient(server.url, max_retries=0, timeout=120.0)
        sids = [admin.create_session({**setup, "name": f"bench live {k + 1}/{n}"}).id for k in range(n)]
        clients = [stream_client(server.url) for _ in range(n)]
        period = 1.0 / args.rate
        per_stream: list[list[Ack]] = [[] for _ in range(n)]
        with _Sampler(server) as sampler:
            cpu0 = sampler.poll()
            t0 = time.perf_counter() + 0.5
            threads = [
                threading.Thread(
                    target=_stream,
                    args=(clients[k], sids[k], k, frames, t0 + k * period / n, period, per_stream[k]),
                    name=f"stream-{k}",
                )
                for k in range(n)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            result.stream_s = time.perf_counter() - t0
            cpu1 = sampler.poll()
            result.api_cpu_s, result.worker_cpu_s = cpu1[0] - cpu0[0], cpu1[1] - cpu0[1]
            result.api_wait_s = cpu1[2] - cpu0[2]
            # Workers catch up (only when every session is live: asking an evicted one restores it).
            t_settle = time.perf_counter()
            processed: dict[str, int | None] = {}
            if server.cap is not None and n <= server.cap:
                last: dict[str, tuple[int | None, float]] = {}
                while time.perf_counter() - t_settle < args.settle_timeout:
                    processed = {sid: _processed(admin, sid) for sid in sids}
                    now = time.perf_counter()
                    for sid, p in processed.items():
                        if sid not in last or last[sid][0] != p:
                            last[sid] = (p, now)
                    if all(p == len(frames) for p in processed.values()):
                        result.settled = True
                        break
                    if all(now - t >= args.stall_s for _, t in last.values()):
                        break  # no progress anywhere (e.g. the estimate stopped at a lost frame)
                    time.sleep(1.0)
            result.settle_s = time.perf_counter() - t_settle
            workers = server.workers()
            live_sids = set(workers.values())
            for sid in sids:
                if sid in live_sids and sid not in processed:
                    processed[sid] = _processed(admin, sid)
            for pid, sid in workers.items():
                mem = read_mem(pid)
                if mem is not None:
                    result.worker_mem.append((sid, mem, processed.get(sid)))
        result.workers_seen = len(sampler.seen)
        result.api_end = server.api_mem()
        result.acks = [a for s in per_stream for a in s]
        for c, _ in clients:
            c.http.close()
        for sid in sids:
            try:
                admin.delete_session(sid)
            except ClientError as e:
                result.errors.append(f"delete {sid}: {e}")
        admin.close()
    finally:
        result.load = (load0, load1())
        server.stop()
        shutil.rmtree(data, ignore_errors=True)
    # SessionManager logs once per episode a frame it could not hand over (e.g. the cap is reached: the
    # session is evicted): the frames stay durable and are processed when the session is next live.
    result.not_ingested = log.read_text(errors="replace").count("is stored but not processed now")
    return result


# -------------------------------------------------------------------------------------------- batch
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


# ------------------------------------------------------------------------------------------- tables
def _ms(x: float) -> str:
    return f"{1e3 * x:.1f}"


def _mb(x: float) -> str:
    return f"{x:.0f}"


def _load(load: tuple[float, float]) -> str:
    return f"{load[0]:.1f} -> {load[1]:.1f}"


def latency_table(results: Sequence[LiveResult], period_s: float) -> str:
    rows = [
        "| server | sessions | frames acked / sent | errors | p50 ms | p99 ms | max ms | p99 < 50 ms | "
        "sends > 1 period late | achieved Hz per stream | API CPU ms per frame | API run-queue wait ms per "
        "frame | workers CPU (cores) | "
        "workers seen | times frames waited without a worker | load (1 min, start -> end) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        ok = [a for a in r.acks if a.status == 202]
        errs = [a.status for a in r.acks if a.status != 202]
        err = "0" if not errs else ", ".join(f"{errs.count(s)} x {s}" for s in sorted(set(errs)))
        if ok:
            lat = np.array([a.latency_s for a in ok])
            p50, p99, mx = np.percentile(lat, 50), np.percentile(lat, 99), lat.max()
            stats = f"{_ms(p50)} | {_ms(p99)} | {_ms(mx)} | {'met' if p99 < 0.05 else 'not met'}"
        else:
            stats = "- | - | - | -"
        late = sum(a.late_s > period_s for a in r.acks)
        seen = "-" if r.mode == "no-workers" else str(r.workers_seen)
        missed = "-" if r.mode == "no-workers" else str(r.not_ingested)
        hz = r.frames / r.stream_s if r.stream_s > 0 else float("nan")
        api = f"{1e3 * r.api_cpu_s / max(len(r.acks), 1):.1f}"
        api_wait = f"{1e3 * r.api_wait_s / max(len(r.acks), 1):.2f}"
        cores = "-" if r.mode == "no-workers" else f"{r.worker_cpu_s / r.stream_s:.2f}"
        rows.append(
            f"| {r.server} | {r.sessions} | {len(ok)} / {r.sessions * r.frames} | {err} | {stats} | {late} | "
            f"{hz:.1f} | {api} | {api_wait} | {cores} | {seen} | {missed} | {_load(r.load)} |"
        )
    return "\n".join(rows)


PHASES: Final = ("session", "form", "check", "store", "handoff")
STORE_STEPS: Final = ("prepare", "queue", "write", "lock", "commit")
STORE_CLOCKS: Final = ("cpu", "runqueue")


def _phase(a: Ack, name: str) -> float:
    """A Server-Timing entry of ``a`` [s]; ``store.thread`` is the store phase outside put_frame's own
    steps and the hand-over to the session manager (the crossing to a thread and back to the event loop)."""
    if name == "store.thread":
        inside = sum(a.phases_s.get(f"store.{k}", 0.0) for k in STORE_STEPS) + a.phases_s.get("handoff", 0.0)
        return a.phases_s.get("store", 0.0) - inside
    return a.phases_s.get(name, 0.0)


def phase_table(results: Sequence[LiveResult]) -> str:
    """Where an acknowledgement's time goes: the handler's phases (its Server-Timing header: session lookup,
    multipart receive + parse, header checks, the store's steps -- prepare, wait for the session's
    segment, append + flush the frame's record, wait for the database write lock, insert + commit, the hand-over to a thread
    and back, and over the whole store call the thread's CPU time and its wait for a CPU --, the hand-over
    to the session manager, inside the store phase since it runs in the same thread) and the rest (HTTP parsing, the event loop, the client), as medians over all
    acks and means over the slowest 1 %."""
    names = [
        *PHASES[:3],
        *(f"store.{k}" for k in (*STORE_STEPS, "thread", *STORE_CLOCKS)),
        *PHASES[4:],
    ]
    rows = [
        "| server | sessions | acks | which | "
        + " | ".join(f"{p} ms" for p in names)
        + " | outside the handler ms | total ms |",
        "|---|---|---|---|" + "---|" * (len(names) + 2),
    ]
    for r in results:
        ok = [a for a in r.acks if a.status == 202 and "app" in a.phases_s]
        if not ok:
            continue
        lat = np.array([a.latency_s for a in ok])
        slow = [a for a in ok if a.latency_s >= np.percentile(lat, 99)]
        for which, acks, stat in (("all (median)", ok, np.median), ("slowest 1 % (mean)", slow, np.mean)):
            cols = [_ms(float(stat([_phase(a, p) for a in acks]))) for p in names]
            outside = _ms(float(stat([a.latency_s - a.phases_s["app"] for a in acks])))
            total = _ms(float(stat([a.latency_s for a in acks])))
            rows.append(
                f"| {r.server} | {r.sessions} | {len(acks)} | {which} | {' | '.join(cols)} | {outside} | "
                f"{total} |"
            )
    return "\n".join(rows)


def memory_table(results: Sequence[LiveResult]) -> str:
    rows = [
        "| server | sessions | frames sent / session | live workers | frames processed per live worker | "
        "worker RSS MB (each) | worker RssAnon MB (each) | worker peak RSS MB (max) | API RSS MB (idle -> "
        "after) | load (1 min) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        mems = sorted(r.worker_mem, key=lambda x: x[1].pid)
        proc = ", ".join("?" if p is None else str(p) for _, _, p in mems) or "-"
        rss = ", ".join(_mb(m.rss_mb) for _, m, _ in mems) or "-"
        anon = ", ".join(_mb(m.anon_mb) for _, m, _ in mems) or "-"
        hwm = _mb(max(m.hwm_mb for _, m, _ in mems)) if mems else "-"
        api0 = _mb(r.api_idle.rss_mb) if r.api_idle else "?"
        api1 = _mb(r.api_end.rss_mb) if r.api_end else "?"
        workers = "-" if r.mode == "no-workers" else str(len(mems))
        rows.append(
            f"| {r.server} | {r.sessions} | {r.frames} | {workers} | {proc} | {rss} | {anon} | {hwm} | "
            f"{api0} -> {api1} | {_load(r.load)} |"
        )
    return "\n".join(rows)


def batch_pairs(runs: Sequence[BatchRun]) -> list[tuple[BatchRun, BatchRun]]:
    """(offline, service) of each repetition: the two commands run back to back, so a pair shares the
    machine's load and its ratio cancels most of it (DESIGN.md: compare as a ratio in one run)."""
    by_rep: dict[int, dict[str, BatchRun]] = {}
    for r in runs:
        by_rep.setdefault(r.rep, {})[r.how] = r
    return [(d["offline"], d["service"]) for _, d in sorted(by_rep.items()) if len(d) == 2]


def batch_tables(runs: Sequence[BatchRun]) -> str:
    rows = [
        "| sequence | rep | order | how | frames | command wall s | frames/s (command) | inside s | "
        "frames/s (inside) | service: until worker open s | tracking-loop frames/s | ATE RMSE m | "
        "load (1 min) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        loop = "-" if r.loop_fps is None else f"{r.loop_fps:.1f}"
        ate = "-" if r.ate_m is None else f"{r.ate_m:.4f}"
        opened = "-" if r.open_s is None else f"{r.open_s:.2f}"
        rows.append(
            f"| {r.sequence} | {r.rep} | {r.position} | {r.how} | {r.frames} | {r.wall_s:.2f} | "
            f"{r.frames / r.wall_s:.2f} | {r.inner_s:.2f} | {r.frames / r.inner_s:.2f} | {opened} | {loop} | "
            f"{ate} | {_load(r.load)} |"
        )
    rows += [
        "",
        "| sequence | frames | pairs | offline frames/s (median) | service frames/s (median) | overhead % per "
        "pair: median | min .. max | overhead % (mean wall) | inside overhead % per pair: median | "
        "min .. max | target < 10 % (median pair) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(r.sequence for r in runs):
        pairs = batch_pairs([r for r in runs if r.sequence == name])
        if not pairs:
            continue
        off = [o for o, _ in pairs]
        svc = [s for _, s in pairs]
        ratio = np.array([100.0 * (s.wall_s / o.wall_s - 1.0) for o, s in pairs])
        inner = np.array([100.0 * (s.inner_s / o.inner_s - 1.0) for o, s in pairs])
        mean = 100.0 * (np.mean([s.wall_s for s in svc]) / np.mean([o.wall_s for o in off]) - 1.0)
        med = float(np.median(ratio))
        rows.append(
            f"| {name} | {off[0].frames} | {len(pairs)} | "
            f"{np.median([o.frames / o.wall_s for o in off]):.2f} | "
            f"{np.median([s.frames / s.wall_s for s in svc]):.2f} | {med:+.1f} | "
            f"{ratio.min():+.1f} .. {ratio.max():+.1f} | {mean:+.1f} | {float(np.median(inner)):+.1f} | "
            f"{inner.min():+.1f} .. {inner.max():+.1f} | {'met' if med < 10.0 else 'not met'} |"
        )
    return "\n".join(rows)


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
