"""The Markdown tables of the service benchmark (latency, phases, memory, batch pairs)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np

from benchmarks.service.batch import BatchRun
from benchmarks.service.live import Ack, LiveResult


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
