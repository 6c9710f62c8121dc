"""Rebuild the bundled demo sample data/sample/ (committed, < 10 MB): a 3 s simulated RGB-D sequence in
TUM layout, colour images re-encoded as JPEG (quality 92) so that the sample stays small.

Run: ``.venv/bin/python tools/make_sample.py`` (deterministic: the same bytes every time on one machine).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import cv2

from slam_service.sim.sequence import SimulationConfig, simulate_sequence

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "data" / "sample"


def main() -> int:
    if OUT.exists():
        shutil.rmtree(OUT)
    cfg = SimulationConfig.model_validate(
        {
            "layout": "tum",
            "sensor": "rgbd",
            "duration_s": 3.0,
            "seed": 7,
            "camera": {"width": 320, "height": 240},
        }
    )
    simulate_sequence(cfg, OUT)
    rgb_txt = OUT / "rgb.txt"
    lines = []
    for line in rgb_txt.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            lines.append(line)
            continue
        t, name = line.split()
        png = OUT / name
        jpg = png.with_suffix(".jpg")
        cv2.imwrite(str(jpg), cv2.imread(str(png), cv2.IMREAD_COLOR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        png.unlink()
        lines.append(f"{t} {Path(name).with_suffix('.jpg').as_posix()}")
    rgb_txt.write_text("\n".join(lines) + "\n")
    (OUT / "README.md").write_text(
        "# Demo sample\n\nA 3 s RGB-D sequence (TUM layout) made by slam-service's own simulator "
        "(`tools/make_sample.py`, seed 7, 320x240, 20 Hz, quadrotor in a textured room) with exact ground "
        "truth; colour re-encoded as JPEG. `make demo` runs the pipeline on it. Generated data, no licence "
        "restrictions.\n"
    )
    size = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"wrote {OUT} ({size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
