"""Byte-identity of the pipeline's outputs on the benchmark sequences: a refactor changes no output bit.

Run: ``.venv/bin/python -m benchmarks.check_identity [--record] [--only NAME ...] [--out data/identity]``.

Each case of ``bench_pipeline`` runs exactly as the CLI runs it (``run_sequence``); the SHA-256 of every
output that is a result (``trajectory.tum``, ``keyframes.tum``, ``map.ply``, the COLMAP model) is
compared with ``benchmarks/identity_hashes.json``. ``--record`` writes that file instead (do it on the
code before a change). The pipeline is deterministic on one machine; another CPU may round differently
(OpenCV and GTSAM dispatch on the instruction set), so record and check on the same machine.
Exit status 0 when every file matches, 1 otherwise, 2 when a sequence is missing.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from benchmarks.bench_pipeline import REPO, cases
from slam_service.pipeline.run import run_sequence

HASHES = Path(__file__).with_name("identity_hashes.json")
RESULT_FILES = ("trajectory.tum", "keyframes.tum", "map.ply")


def output_hashes(out: Path) -> dict[str, str]:
    """SHA-256 of each result file a run wrote (the report holds timings: it is not a result)."""
    files = [out / f for f in RESULT_FILES] + sorted((out / "colmap").rglob("*"))
    return {str(f.relative_to(out)): hashlib.sha256(f.read_bytes()).hexdigest() for f in files if f.is_file()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data", help="generated data folder")
    ap.add_argument("--out", type=Path, default=REPO / "data" / "identity", help="run outputs")
    ap.add_argument("--only", nargs="*", default=None, help="cases whose name contains one of these")
    ap.add_argument("--record", action="store_true", help="write the hashes instead of checking them")
    args = ap.parse_args(argv)
    recorded = json.loads(HASHES.read_text()) if HASHES.exists() else {}
    measured: dict[str, dict[str, str]] = {}
    status = 0
    for case in cases(args.data):
        if args.only and not any(o in case.name for o in args.only):
            continue
        if case.name.startswith("simulated"):
            from benchmarks.bench_pipeline import _ensure_sim

            _ensure_sim(case.path)
        if not case.path.exists():
            print(f"{case.name}: no data; make it with: {case.make}")
            return 2
        out = args.out / case.name.replace(" ", "_").replace("(", "").replace(")", "")
        run_sequence(case.path, case.sensor, out, observe="auto")
        measured[case.name] = output_hashes(out)
        want = recorded.get(case.name)
        if want is None:
            print(
                f"{case.name}: {'recorded' if args.record else 'no recorded hashes (run with --record first)'}"
            )
            status |= not args.record
            continue
        bad = sorted(
            k for k in set(want) | set(measured[case.name]) if want.get(k) != measured[case.name].get(k)
        )
        verdict = "identical" if not bad else "DIFFERENT: " + ", ".join(bad)
        # a recording says what it replaced, so that one run shows which cases an intended change moved
        print(f"{case.name}: {verdict}{' (recorded)' if args.record else ''}", flush=True)
        status |= bool(bad) and not args.record
    if args.record:
        HASHES.write_text(json.dumps({**recorded, **measured}, indent=1, sort_keys=True) + "\n")
    return status


if __name__ == "__main__":
    sys.exit(main())
