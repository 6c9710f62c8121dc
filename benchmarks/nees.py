"""Consistency of the window's pose covariance: the NEES of the latest keyframe pose over seeded simulated
stereo-inertial quadrotor runs (notes 4; ``slam_service/filters/consistency.py``).

Run: ``.venv/bin/python -m benchmarks.nees [--runs 25] [--duration 8] [--lag 40] [--pixel-sigma PX]
[--data data/nees] [--out FILE.json]``.

Each run simulates (once; kept under ``--data``) a quadrotor sequence with seed 0, 1, ..., runs the
stereo-inertial pipeline over it as ``slam-service run`` does (the IMU noise the backend is told comes from
the simulator's ``imu0/sensor.yaml``: the simulator's own), and at the end takes the latest keyframe's pose
and its covariance from the iSAM2 window.

The gauge. The window's marginals are conditional on what its priors fix (``backend/covariance.py``): the
first keyframe while it is in the window, else the oldest keyframe, anchored at its estimate. So the error
compared is that of the relative pose ``T_r_k = T_w_r^-1 T_w_k`` of the latest keyframe k to that
reference keyframe r, against the same relative pose of the ground truth (W of the estimate is r's camera
or an estimate of it, W of the ground truth is the simulator's: only relative poses compare), and its
covariance is propagated from the joint marginal of (X(r), X(k)) (``relative_pose_covariance``). By default
``--lag`` is long enough that the first keyframe stays in the window for the whole run: r is then the world
frame, set exactly by the gauge prior, and the covariance is the whole uncertainty the window has. With the
backend's default lag (``--lag 0``) r is the anchored keyframe: the covariance is then conditional on the
anchor's pose, velocity and bias, which the anchor's error is not; that figure is reported, not the target.

The error, in the covariance's chart: ``e = Local(T_r_k_est, T_r_k_true)`` (gtsam Pose3, rx ry rz tx ty tz,
right perturbation), NEES = e^T C^-1 e, chi-square with 6 dof for a consistent estimate; averaged over N
runs, its 95 % band is chi2.ppf(0.025 / 0.975, 6N) / N (``chi2_bounds``). The rotation and translation
parts (3 dof each, their own marginal blocks) say which part is off.

The measurement model. A covariance is as right as the noise the factors are told: the IMU's is the
simulator's own; the image factors' is ``pixel_sigma``, which no file gives. The run's a-posteriori
variance factor of the image factors (``backend.covariance.image_variance_factor``: their whitened squares
over their redundancy) measures it: about 1 when ``pixel_sigma`` is the features' actual noise, else the ratio of the
variances, so ``pixel_sigma * sqrt(factor)`` is the actual noise, and ``--pixel-sigma`` runs the backend
with it. Nothing is asserted: the figures go to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slam_service.backend.covariance import (
    image_variance_factor,
    joint_marginal,
    position_sigma,
    relative_pose_covariance,
)
from slam_service.config import PipelineConfig
from slam_service.filters.consistency import chi2_bounds, consistency_test, nees
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_inverse
from slam_service.io.sequence import ImuNoise, open_sequence
from slam_service.messages import Frame, Trajectory
from slam_service.pipeline.run import imu_config, sensor_setup, sensor_stream
from slam_service.pipeline.slam import SlamPipeline
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

REPO = Path(__file__).resolve().parents[1]


class NeesError(RuntimeError):
    """A run that gives no NEES (no ground truth at a keyframe, the IMU never initialised...)."""


def simulated(data: Path, seed: int, duration_s: float) -> Path:
    """The seeded quadrotor sequence (simulated once, then reused)."""
    out = data / f"{duration_s:g}s" / f"seed{seed}"
    if not (out / "simulation.json").is_file():
        cfg = SimulationConfig(sensor="stereo", vehicle="quadrotor", seed=seed, duration_s=duration_s)
        simulate_sequence(cfg, out)
    return out


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """e with T_true = T_est Exp(e) in gtsam Pose3's chart (rx ry rz tx ty tz)."""
    return np.asarray(pose_to_gtsam(T_est).localCoordinates(pose_to_gtsam(T_true)), dtype=np.float64)


@dataclass
class Run:
    """A stereo-inertial run: the pipeline at its end, the ground truth of cam0, the sequence's IMU noise."""

    path: Path
    pipeline: SlamPipeline
    gt: Trajectory
    imu_noise: ImuNoise | None
    loop_s: float


def run_pipeline(path: Path, lag: int, pixel_sigma: float | None = None, inertial: bool = True) -> Run:
    """The stereo-inertial pipeline over ``path`` as ``slam-service run`` runs it (lag 0, pixel_sigma None:
    the backend's defaults; ``inertial`` False: stereo alone, to tell vision's part from the IMU's)."""
    cfg = PipelineConfig()
    update: dict[str, float] = {}
    if lag > 0:
        update["lag"] = float(lag)
    if pixel_sigma is not None:
        update["pixel_sigma"] = pixel_sigma
    cfg = cfg.model_copy(update={"backend": cfg.backend.model_copy(update=update)})
    with open_sequence(path) as seq:
        cfg = imu_config(cfg, seq)
        pipeline = SlamPipeline(sensor_setup(seq, "stereo-inertial"), cfg, inertial=inertial)
        t0 = time.perf_counter()
        stream = sensor_stream(seq, seq.frame_list) if inertial else seq.frame_list
        for item in stream:
            pipeline.route(pipeline.observe(item) if isinstance(item, Frame) else item)
        loop_s = time.perf_counter() - t0
        gt = seq.ground_truth_cam0()
        noise = seq.imu_noise
    if gt is None:
        raise NeesError(f"{path}: no ground truth")
    return Run(path, pipeline, gt, noise, loop_s)


def latest_nees(run: Run) -> dict[str, Any]:
    """The latest keyframe's error relative to the reference keyframe, its covariance and NEES."""
    path, pipeline, gt = run.path, run.pipeline, run.gt
    backend = pipeline.backend
    ine = backend.inertial
    if ine is not None and not ine.active:
        raise NeesError(f"{path}: the IMU was not initialised")
    window = list(backend.window.keyframes)
    ref, k = backend.reference_keyframe(), window[-1]
    if ref is None or ref == k:
        raise NeesError(f"{path}: no reference keyframe distinct from the latest")
    gm = backend.global_map.keyframes
    T_ref, T_k = gm[ref].T_w_c, gm[k].T_w_c  # the rectified left camera, as the backend estimates it
    C = relative_pose_covariance(T_ref, T_k, joint_marginal(backend.isam.smoother, [ref, k]))
    T_c0_rect = se3_inverse(pipeline.T_rect_c0)

    def true_pose(t_ns: int) -> np.ndarray:
        i = int(np.searchsorted(gt.t_ns, t_ns))
        if i >= len(gt.t_ns) or gt.t_ns[i] != t_ns:
            raise NeesError(f"{path}: no ground truth at keyframe time {t_ns}")
        return np.asarray(gt.poses[i] @ T_c0_rect)

    e = pose_error(se3_inverse(T_ref) @ T_k, se3_inverse(true_pose(gm[ref].t_ns)) @ true_pose(gm[k].t_ns))
    imu = pipeline.config.backend.imu
    vf, redundancy = image_variance_factor(backend.isam.smoother)
    return {
        "path": str(path),
        "reference_is_first": ref == backend.window.first_kf,
        "keyframes": len(gm),
        "seconds_ref_to_latest": (gm[k].t_ns - gm[ref].t_ns) * 1e-9,
        "imu_init_t_s": None
        if ine is None or ine.init_t_ns is None
        else (ine.init_t_ns - gm[window[0]].t_ns) * 1e-9,
        "error": e.tolist(),
        "sigma": np.sqrt(np.diag(C)).tolist(),
        "position_sigma_m": position_sigma(C),
        "position_error_m": float(np.linalg.norm(e[3:])),
        "nees": float(nees(e, np.zeros(6), C)),
        "nees_rotation": float(nees(e[:3], np.zeros(3), C[:3, :3])),
        "nees_translation": float(nees(e[3:], np.zeros(3), C[3:, 3:])),
        "imu_noise_file": None if run.imu_noise is None else dataclasses.asdict(run.imu_noise),
        "imu_noise_backend": {
            f: getattr(imu, f)
            for f in ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk")
        },
        "loop_s": run.loop_s,
        "pixel_sigma": pipeline.config.backend.pixel_sigma,
        "pixel_variance_factor": vf,
        "pixel_redundancy": redundancy,
    }


def summary(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean NEES (6 dof) and its parts against their 95 % bands over the runs."""
    out: dict[str, Any] = {"runs": len(runs)}
    for key, dof in (("nees", 6), ("nees_rotation", 3), ("nees_translation", 3)):
        rep = consistency_test(np.array([[r[key]] for r in runs]), dof, 0.95)
        lo, hi = chi2_bounds(dof, len(runs), 0.95)
        out[key] = {"mean": rep.mean, "band": [lo, hi], "inside": bool(lo <= rep.mean <= hi), "dof": dof}
    out["median_nees"] = float(np.median([r["nees"] for r in runs]))
    out["median_position_error_m"] = float(np.median([r["position_error_m"] for r in runs]))
    out["median_position_sigma_m"] = float(np.median([r["position_sigma_m"] for r in runs]))
    vf = float(np.sum([r["pixel_variance_factor"] * r["pixel_redundancy"] for r in runs]))
    vf /= max(int(np.sum([r["pixel_redundancy"] for r in runs])), 1)
    out["pixel_variance_factor"] = vf
    out["pixel_sigma_actual_px"] = float(runs[0]["pixel_sigma"] * np.sqrt(vf))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=25, help="seeds 0 .. runs-1")
    ap.add_argument("--duration", type=float, default=8.0, help="sequence length [s]")
    ap.add_argument(
        "--lag",
        type=int,
        default=40,
        help="window length in keyframes (long enough to keep the first keyframe); 0: the backend's default",
    )
    ap.add_argument(
        "--pixel-sigma",
        type=float,
        default=None,
        help="the backend's pixel sigma [px] (default: its default)",
    )
    ap.add_argument("--visual", action="store_true", help="stereo alone (no IMU): vision's part")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "nees", help="simulated sequences (kept)")
    ap.add_argument("--out", type=Path, default=None, help="write every run and the summary as JSON here")
    args = ap.parse_args(argv)
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    runs: list[dict[str, Any]] = []
    for seed in range(args.runs):
        path = simulated(args.data, seed, args.duration)
        try:
            r = latest_nees(run_pipeline(path, args.lag, args.pixel_sigma, not args.visual))
        except NeesError as e:
            print(f"seed {seed}: {e}", file=sys.stderr)
            continue
        r["seed"] = seed
        runs.append(r)
        print(
            f"seed {seed:2d}: NEES {r['nees']:7.2f} (rot {r['nees_rotation']:6.2f}, trans "
            f"{r['nees_translation']:6.2f}); |dp| {r['position_error_m']:.4f} m, sigma_p "
            f"{r['position_sigma_m']:.4f} m, ref first kf: {r['reference_is_first']}, pixel variance factor "
            f"{r['pixel_variance_factor']:.3f}",
            flush=True,
        )
    if not runs:
        print("no run gave a NEES", file=sys.stderr)
        return 1
    s = summary(runs)
    print(
        f"image factors: variance factor {s['pixel_variance_factor']:.3f} at pixel sigma "
        f"{runs[0]['pixel_sigma']:g} px: the measurements' noise is about {s['pixel_sigma_actual_px']:.2f} px"
    )
    for key in ("nees", "nees_rotation", "nees_translation"):
        v = s[key]
        print(
            f"{key}: mean {v['mean']:.2f} over {s['runs']} runs, 95 % band [{v['band'][0]:.2f}, "
            f"{v['band'][1]:.2f}] ({v['dof']} dof): {'inside' if v['inside'] else 'OUTSIDE'}"
        )
    if args.out is not None:
        args.out.write_text(
            json.dumps({"summary": s, "runs": runs, "args": vars(args)}, indent=2, default=str)
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
