"""Small TUM RGB-D sequences for the upload tests: random PNG frames, ground truth, a camera.yaml."""

from __future__ import annotations

import zipfile
from pathlib import Path

import cv2
import numpy as np

W, H = 64, 48
CAMERA_YAML = f"""model: pinhole
width: {W}
height: {H}
fu: 50.0
fv: 51.0
cu: 31.5
cv: 23.5
distortion: {{model: radtan, k1: 0.01, k2: 0.0, p1: 0.0, p2: 0.0}}
depth_scale: 1000.0
depth_invalid: [0]
"""


def png(seed: int, depth: bool = False) -> bytes:
    rng = np.random.default_rng(seed)
    img = (
        rng.integers(500, 4000, (H, W), dtype=np.uint16)
        if depth
        else rng.integers(0, 255, (H, W, 3), np.uint8)
    )
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def tum_folder(root: Path, n: int, *, camera: bool = True, size: tuple[int, int] = (W, H)) -> Path:
    """A TUM RGB-D sequence of ``n`` random frames (PNG colour + 16-bit depth) with ground truth."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb, depth, gt = ["# rgb"], ["# depth"], ["# gt"]
    for i in range(n):
        t = f"{1.0 + i / 30:.6f}"
        img = (
            png(i)
            if size == (W, H)
            else cv2.imencode(".png", np.zeros((size[1], size[0]), np.uint8))[1].tobytes()
        )
        (root / f"rgb/{i:04d}.png").write_bytes(img)
        (root / f"depth/{i:04d}.png").write_bytes(png(1000 + i, depth=True))
        rgb.append(f"{t} rgb/{i:04d}.png")
        depth.append(f"{t} depth/{i:04d}.png")
        gt.append(f"{t} {i * 0.01} 0 0 0 0 0 1")
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (root / name).write_text("\n".join(lines) + "\n")
    if camera:
        (root / "camera.yaml").write_text(CAMERA_YAML)
    return root


def zip_folder(folder: Path, dest: Path) -> Path:
    with zipfile.ZipFile(dest, "w") as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                z.write(p, f"{folder.name}/{p.relative_to(folder).as_posix()}")
    return dest
