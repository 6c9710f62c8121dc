"""A copy of a EuRoC-layout sequence with some frames black in every camera (the relocalisation case of
issue 12: the rendered V1_02 with frames 800-839 black). The other files are symbolic links to the
original, so the copy costs the black frames only.

    python -m benchmarks.blackout_sequence data/euroc_v102_rendered data/euroc_v102_black --frames 800:840
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import cv2
import numpy as np


def make_blackout(src: Path, dst: Path, first: int, stop: int) -> int:
    """Mirror ``src`` into ``dst`` as links, with camera frames [first, stop) black; the frames made."""
    black = 0
    for root, _dirs, files in os.walk(src):
        rel = Path(root).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        pngs = sorted(f for f in files if f.endswith(".png"))
        blacked = set(pngs[first:stop]) if rel.parts[-1:] == ("data",) and "cam" in str(rel) else set()
        for f in files:
            target = dst / rel / f
            if target.exists() or target.is_symlink():
                target.unlink()
            if f in blacked:
                image = cv2.imread(str(Path(root) / f), cv2.IMREAD_UNCHANGED)
                cv2.imwrite(str(target), np.zeros_like(image))
                black += 1
            else:
                target.symlink_to((Path(root) / f).resolve())
    return black


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--frames", default="800:840", help="first:stop of the black frames (default 800:840)")
    a = ap.parse_args()
    first, stop = (int(x) for x in a.frames.split(":"))
    n = make_blackout(a.src, a.dst, first, stop)
    print(f"{a.dst}: {n} black images (frames {first}-{stop - 1}), the rest linked to {a.src}")


if __name__ == "__main__":
    main()
