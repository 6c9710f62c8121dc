"""A small sequence-like tree of random files, for the sequence-source tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def random_tree(root: Path, seed: int = 0, big: int = 0) -> dict[str, bytes]:
    """A small sequence-like tree of random files; ``big`` adds an incompressible file of that size."""
    rng = np.random.default_rng(seed)
    files = {
        "rgb.txt": b"# colour\n0.0 rgb/0.png\n0.1 rgb/1.png\n",
        "rgb/0.png": rng.bytes(3000),
        "rgb/1.png": rng.bytes(5000),
        "depth/a/b/0.png": rng.bytes(100),
        "empty.txt": b"",
    }
    if big:
        files["big.bin"] = rng.bytes(big)
    for name, data in files.items():
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)
    return files
