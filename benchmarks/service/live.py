"""Live ingest: paced frame streams against a server, acknowledgement latencies and their phases
(``Server-Timing``), and the workers' progress and memory while they stream."""

from __future__ import annotations

import argparse
import contextlib
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from benchmarks.service.common import BenchError, Priority, ServerMode
from benchmarks.service.processes import ProcMem, cpu_s, load1, read_mem, run_delay_s
from benchmarks.service.servers import Server, start_server

if TYPE_CHECKING:
    from slam_service.client import SlamClient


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
