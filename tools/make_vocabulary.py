"""Rebuild the shipped vocabulary slam_service/data/orb_k10_l4.vocab (committed, < 1 MB).

It is trained only on sequences of our own simulator (textured rooms we own, no licence restrictions):
five quadrotor and two ground-robot flights, seeds 101-105 and 201-202, 20 s each at 2 Hz, mono, 752x480
(287 images), with the pipeline's default features (Harris corners, ORB descriptors, 1000 an image); k = 10,
depth 4, 200,000 of the descriptors clustered, seed 0.

Run: ``.venv/bin/python tools/make_vocabulary.py`` (deterministic: the same bytes every time on one
machine; the sequences go to data/vocabulary_training/, git-ignored).
"""

from __future__ import annotations

import sys
from pathlib import Path

from slam_service.cli import main as cli

REPO = Path(__file__).resolve().parents[1]
WORK = REPO / "data" / "vocabulary_training"
OUT = REPO / "slam_service" / "data" / "orb_k10_l4.vocab"
FLIGHTS = [("quadrotor", s) for s in (101, 102, 103, 104, 105)] + [("ground", s) for s in (201, 202)]


def main() -> int:
    sequences = []
    for vehicle, seed in FLIGHTS:
        out = WORK / f"sim_{vehicle}_{seed}"
        if not out.exists():
            args = ["simulate", "--out", str(out), "--sensor", "mono", "--vehicle", vehicle]
            args += [
                "--duration",
                "20",
                "--rate",
                "2",
                "--width",
                "752",
                "--height",
                "480",
                "--seed",
                str(seed),
            ]
            if cli(args) != 0:
                return 1
        sequences.append(str(out))
    options = ["--features", "orb", "--detector", "harris", "--k", "10", "--depth", "4", "--seed", "0"]
    return cli(["vocabulary", "build", "--out", str(OUT), *sequences, *options])


if __name__ == "__main__":
    sys.exit(main())
