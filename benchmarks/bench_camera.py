"""Throughput of our vectorised project / unproject next to OpenCV on the same points.

Run: ``.venv/bin/python -m benchmarks.bench_camera [--points 1000000] [--repeats 5] [--seed 0]``.
Prints a markdown table (median wall time over the repeats, throughput, time relative to ours, and the
largest disagreement with our result on the same points) followed by the command that produced it.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable
from importlib.metadata import version

import cv2
import numpy as np

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan

EUROC_CAM0 = CameraModel(
    752,
    480,
    458.654,
    457.296,
    367.215,
    248.375,
    distortion=RadTan(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
)
TUMVI_CAM0 = CameraModel(
    512, 512, 190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504,
    distortion=Equidistant(0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182),
)  # fmt: skip
TIGHT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def _median_time(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    times = []
    out: object = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _scene(cam: CameraModel, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n points in front of the camera that project inside the image (and inside the fisheye's image
    circle), and their pixels."""
    pts: list[np.ndarray] = []
    count = 0
    while count < n:
        px = np.column_stack([rng.uniform(-0.5, cam.width - 0.5, n), rng.uniform(-0.5, cam.height - 0.5, n)])
        rays, ok = cam.unproject(px)
        pts.append(rays[ok] * rng.uniform(0.5, 20.0, (int(ok.sum()), 1)))
        count += int(ok.sum())
    points = np.concatenate(pts)[:n]
    pixels, valid = cam.project(points)
    assert valid.all()
    return points, pixels


def bench_model(
    name: str, cam: CameraModel, n: int, repeats: int, rng: np.random.Generator
) -> list[list[str]]:
    points, pixels = _scene(cam, n, rng)
    K, dist = cam.to_opencv()
    fisheye = isinstance(cam.distortion, Equidistant)
    obj = points.reshape(-1, 1, 3)
    img = pixels.reshape(-1, 1, 2)
    zero = np.zeros(3)

    t_proj, ours_px = _median_time(lambda: cam.project(points)[0], repeats)
    if fisheye:
        t_cv_proj, cv_px = _median_time(
            lambda: cv2.fisheye.projectPoints(obj, zero, zero, K, dist)[0], repeats
        )
    else:
        t_cv_proj, cv_px = _median_time(lambda: cv2.projectPoints(obj, zero, zero, K, dist)[0], repeats)
    t_unproj, ours_rays = _median_time(lambda: cam.unproject(pixels)[0], repeats)
    rays = np.asarray(ours_rays)
    ours_xy = rays[:, :2] / rays[:, 2:]
    if fisheye:
        t_cv_def, cv_def = _median_time(lambda: cv2.fisheye.undistortPoints(img, K, dist), repeats)
        t_cv_tight, cv_tight = _median_time(
            lambda: cv2.fisheye.undistortPoints(img, K, dist, criteria=(3, 100, 1e-14)), repeats
        )
        proj_name, und_name = "cv2.fisheye.projectPoints", "cv2.fisheye.undistortPoints"
    else:
        t_cv_def, cv_def = _median_time(lambda: cv2.undistortPoints(img, K, dist), repeats)
        t_cv_tight, cv_tight = _median_time(
            lambda: cv2.undistortPoints(img, K, dist, None, None, None, TIGHT), repeats
        )
        proj_name, und_name = "cv2.projectPoints", "cv2.undistortPoints"

    def diff(a: object, b: np.ndarray) -> str:
        return f"{np.abs(np.asarray(a).reshape(-1, 2) - b).max():.1e} px"

    def diff_xy(a: object) -> str:
        """Largest difference in normalised coordinates and as the angle between the rays."""
        xy = np.asarray(a, dtype=np.float64).reshape(-1, 2)
        theirs = np.column_stack([xy, np.ones(len(xy))])
        angle = np.arctan2(np.linalg.norm(np.cross(theirs, rays), axis=1), np.sum(theirs * rays, axis=1))
        return f"{np.abs(xy - ours_xy).max():.1e} (normalised), {angle.max():.1e} rad"

    def row(op: str, impl: str, t: float, t_ours: float, err: str) -> list[str]:
        return [name, op, impl, f"{t * 1e3:.0f}", f"{n / t / 1e6:.2f}", f"{t / t_ours:.2f}", err]

    default_iters = "default criteria" if fisheye else "default (5 iterations)"
    return [
        row("project", "ours (CameraModel.project)", t_proj, t_proj, "-"),
        row("project", proj_name, t_cv_proj, t_proj, diff(cv_px, np.asarray(ours_px))),
        row("unproject", "ours (CameraModel.unproject, Newton)", t_unproj, t_unproj, "-"),
        row("unproject", f"{und_name}, {default_iters}", t_cv_def, t_unproj, diff_xy(cv_def)),
        row("unproject", f"{und_name}, tight criteria", t_cv_tight, t_unproj, diff_xy(cv_tight)),
    ]


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    cv2.setNumThreads(1)  # compare single-threaded implementations (numpy is single-threaded here)
    rows = bench_model("EuRoC cam0 (radtan)", EUROC_CAM0, args.points, args.repeats, rng)
    rows += bench_model("TUM-VI cam0 (equidistant)", TUMVI_CAM0, args.points, args.repeats, rng)
    header = [
        "model",
        "operation",
        "implementation",
        "median ms",
        "Mpts/s",
        "time / ours",
        "max diff vs ours",
    ]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    command = "python -m benchmarks.bench_camera " + " ".join(
        f"--{k} {v}" for k, v in (("points", args.points), ("repeats", args.repeats), ("seed", args.seed))
    )
    env = (
        f"{args.points} points, median of {args.repeats} runs; Python {platform.python_version()}, "
        f"numpy {np.__version__}, OpenCV {cv2.__version__} (1 thread), slam-service {version('slam-service')}. "
        "Unproject differences: normalised coordinates and the angle between the rays."
    )
    text = "\n".join([*lines, "", env, "", f"Command: `{command}`"])
    print(text)
    return text


if __name__ == "__main__":
    main(sys.argv[1:])
