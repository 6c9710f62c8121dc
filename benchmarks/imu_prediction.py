"""How close the tracker's pose prior is to the pose tracking then finds: the IMU's prediction
(``pipeline/imu_prediction.py``) against the constant-velocity model, frame by frame, on one run.

Run: ``.venv/bin/python -m benchmarks.imu_prediction [--data data] [--max-frames N]``.

The run is the stereo-inertial pipeline on the rendered V1_02, as ``slam-service run`` routes it. For
every frame after the IMU's initialisation that the images placed, it prints the prior's error against
the tracked pose: rotation [deg], translation [cm] and the pixel shift the rotation error alone makes at
the image centre (f x angle), over all frames and over the fast turns (frames that turned more than
``--fast-deg`` since the previous one). The constant-velocity prior is rebuilt from the tracked poses as
the tracker forms it (the last pose times the last frame-to-frame motion). The priors do not change the
run (``ImuPredictor.predict`` is a pure function of its state), so the ATE printed is that of
``slam-service run``. Nothing is asserted: figures for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_pipeline import REPO
from slam_service.config import PipelineConfig
from slam_service.eval import evaluate
from slam_service.frontend.tracker import FrameObservation
from slam_service.geometry.lie import se3_inverse, so3_log
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.observe import observed
from slam_service.pipeline.run import imu_config, sensor_setup, sensor_stream
from slam_service.pipeline.slam import SlamPipeline
from slam_service.pipeline.threads import single_threaded_libraries

FloatArray = np.ndarray


def _error(T_prior: FloatArray, T: FloatArray) -> tuple[float, float]:
    """(rotation [deg], translation [cm]) of a prior against the tracked pose."""
    d = se3_inverse(T) @ T_prior
    return float(np.degrees(np.linalg.norm(so3_log(d[:3, :3])))), float(100.0 * np.linalg.norm(d[:3, 3]))


def _summary(errors: list[tuple[float, float]], focal_px: float) -> dict[str, Any]:
    e = np.array(errors).reshape(-1, 2)
    out: dict[str, Any] = {"frames": len(e)}
    if not len(e):
        return out
    for name, col in (
        ("rot_deg", e[:, 0]),
        ("trans_cm", e[:, 1]),
        ("rot_px", np.radians(e[:, 0]) * focal_px),
    ):
        out[name] = {q: float(np.percentile(col, p)) for q, p in (("p50", 50), ("p95", 95), ("max", 100))}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=REPO / "data", help="generated data folder")
    ap.add_argument("--sequence", type=Path, default=None, help="default: DATA/euroc_v102_rendered")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--fast-deg", type=float, default=3.0, help="a fast turn: degrees since the last frame")
    args = ap.parse_args(argv)
    path = args.sequence or args.data / "euroc_v102_rendered"
    if not path.is_dir():
        print(
            f"{path}: no data; make it with: PYTHON=.venv/bin/python ../shared/tools/render_euroc_v102.sh {path}"
        )
        return 2
    imu_err: list[tuple[float, float]] = []
    cv_err: list[tuple[float, float]] = []
    turn_deg: list[float] = []
    with open_sequence(path) as seq:
        cfg = imu_config(PipelineConfig(), seq)
        pipeline = SlamPipeline(sensor_setup(seq, "stereo-inertial"), cfg, inertial=True)
        predictor = pipeline.imu_predictor
        assert predictor is not None
        frames = seq.frame_list[: args.max_frames] if args.max_frames else seq.frame_list
        placed: list[FloatArray] = []  # the tracked poses, as the constant-velocity model saw them
        with single_threaded_libraries():
            for item in observed(pipeline, sensor_stream(seq, frames), "auto"):
                pred = predictor.predict(item.t_ns) if isinstance(item, FrameObservation) else None
                res = pipeline.route(item)
                if res is None:
                    continue
                if res.state in ("ok", "weak") and pred is not None and len(placed) >= 2:
                    cv = placed[-1] @ (se3_inverse(placed[-2]) @ placed[-1])
                    imu_err.append(_error(pred.state.T_w_c, res.T_w_c))
                    cv_err.append(_error(cv, res.T_w_c))
                    turn_deg.append(_error(placed[-1], res.T_w_c)[0])
                if res.state != "lost":
                    placed.append(res.T_w_c.copy())
        gt = seq.ground_truth_cam0()
        ate = evaluate(pipeline.trajectory(), gt, align="se3").ate.stats["rmse"] if gt is not None else None
    focal = float(pipeline.camera.K[0, 0])
    fast = [i for i, a in enumerate(turn_deg) if a > args.fast_deg]
    result = {
        "sequence": str(path),
        "ate_rmse_m": ate,
        "frames_tracked": pipeline.stats.frames_tracked,
        "losses": pipeline.stats.losses,
        "imu": _summary(imu_err, focal),
        "constant_velocity": _summary(cv_err, focal),
        "fast_turns": {
            "threshold_deg": args.fast_deg,
            "imu": _summary([imu_err[i] for i in fast], focal),
            "constant_velocity": _summary([cv_err[i] for i in fast], focal),
        },
        "focal_px": focal,
    }
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
