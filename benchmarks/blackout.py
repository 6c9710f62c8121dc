"""A camera blackout bridged by the IMU: the rendered V1_02 with frames 800-819 black (1 s at 20 Hz).

Run: ``.venv/bin/python -m benchmarks.blackout [--data data] [--out data/bench/blackout] [--sensor ...]``.

The copy (``DATA/euroc_v102_blackout``) links every file of ``DATA/euroc_v102_rendered`` except the
images of frames ``--first`` .. ``--first + --count - 1`` of both cameras, which become black PNGs of the
same size; the csv and yaml files are copied. The run is ``slam-service run`` on the copy, as the CLI
runs it (``run_sequence``), and prints ATE, segments, losses and the frames the IMU alone placed. Nothing
here is asserted: the figures go to benchmarks/RESULTS.md (issue target: ATE <= 0.02 m SE(3), one
segment).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from benchmarks.bench_pipeline import REPO
from slam_service.pipeline.run import run_sequence

CAMERAS = ("cam0", "cam1")


def frame_names(cam_dir: Path) -> list[str]:
    """The image file names of a EuRoC camera, in the order of its data.csv."""
    rows = [ln.split(",") for ln in (cam_dir / "data.csv").read_text().splitlines() if ln and ln[0] != "#"]
    return [r[1].strip() for r in rows]


def make_blackout(src: Path, dst: Path, first: int, count: int) -> list[str]:
    """Build the copy of the EuRoC sequence ``src`` at ``dst`` with frames [first, first + count) black in
    both cameras; returns the blackened file names of cam0. An existing ``dst`` is rebuilt."""
    if not (src / "mav0" / "cam0" / "data.csv").is_file():
        raise SystemExit(f"{src}: not a EuRoC sequence (no mav0/cam0/data.csv)")
    if dst.exists():
        shutil.rmtree(dst)
    blackened: list[str] = []
    for root, _dirs, files in os.walk(src):
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        for f in files:
            if f.endswith((".csv", ".yaml", ".md", ".txt", ".json")):
                shutil.copy2(Path(root) / f, dst / rel / f)
            elif not f.endswith(".png"):
                (dst / rel / f).symlink_to((Path(root) / f).resolve())
    for cam in CAMERAS:
        names = frame_names(src / "mav0" / cam)
        if first < 0 or first + count > len(names):
            raise SystemExit(
                f"{cam}: frames {first}..{first + count - 1} are outside its {len(names)} frames"
            )
        black = set(range(first, first + count))
        for i, name in enumerate(names):
            s, d = src / "mav0" / cam / "data" / name, dst / "mav0" / cam / "data" / name
            if i in black:
                image = cv2.imread(str(s), cv2.IMREAD_UNCHANGED)
                if image is None:
                    raise SystemExit(f"{s}: cannot read the image")
                cv2.imwrite(str(d), np.zeros_like(image))
                if cam == "cam0":
                    blackened.append(name)
            else:
                d.symlink_to(s.resolve())
    (dst / "BLACKOUT.txt").write_text(
        f"A copy of {src} (benchmarks/blackout.py): frames {first}..{first + count - 1} of "
        f"{', '.join(CAMERAS)} are black; every other image is a link to the original.\n"
    )
    return blackened


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data", help="generated data folder")
    ap.add_argument("--source", type=Path, default=None, help="default: DATA/euroc_v102_rendered")
    ap.add_argument("--out", type=Path, default=REPO / "data" / "bench" / "blackout", help="run outputs")
    ap.add_argument("--first", type=int, default=800, help="first black frame")
    ap.add_argument("--count", type=int, default=20, help="black frames (20 = 1 s at 20 Hz)")
    ap.add_argument("--sensor", choices=("stereo-inertial", "stereo"), default="stereo-inertial")
    args = ap.parse_args(argv)
    src = args.source or args.data / "euroc_v102_rendered"
    if not src.is_dir():
        print(
            f"{src}: no data; make it with: PYTHON=.venv/bin/python ../shared/tools/render_euroc_v102.sh {src}"
        )
        return 2
    dst = REPO / "data" / "euroc_v102_blackout"
    black = make_blackout(src, dst, args.first, args.count)
    sensor: Literal["stereo-inertial", "stereo"] = args.sensor
    report = run_sequence(dst, sensor, args.out, observe="auto")
    ev = report.get("evaluation", {})
    summary: dict[str, Any] = {
        "sequence": str(dst),
        "sensor": sensor,
        "black_frames": f"{args.first}..{args.first + args.count - 1} ({len(black)} per camera)",
        "ate_rmse_m": ev.get("ate", {}).get("rmse"),
        "alignment": ev.get("alignment"),
        "matched": ev.get("matched"),
        "frames_in": report["frames_in"],
        "frames_tracked": report["frames_tracked"],
        "frames_inertial": report["frames_inertial"],
        "losses": report["losses"],
        "segments": report["segments"],
        "keyframes": report["keyframes"],
        "fps": report["fps"],
    }
    json.dump(summary, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
