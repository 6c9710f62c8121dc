"""`make demo`: estimate and evaluate end to end, with figures that are measured, not quoted.

1. The service as users deploy it: start ``slam-service serve`` on a free loopback port, upload the
   bundled sample (``data/sample``: a 3 s RGB-D sequence from our simulator, with exact ground truth) as a
   batch with the client, show the operation's progress, download trajectory, map and metrics to
   ``out/demo/slam``, print the measured accuracy, stop the server.
2. The notes' filtering example at full scale: a ground robot drives a waypoint loop under PID control
   (notes 5.1), its wheel odometry and GPS are simulated with noise, an EKF fuses them (notes 4,
   errata 11), and dead reckoning and the EKF are scored against the exact ground truth.
3. The same sensors in the factor graph: a ground robot with a forward mono camera, wheel odometry and
   GPS is simulated (a short sequence), run as ``slam-service run --sensor mono --odometry --gps`` runs
   it, and scored with no alignment in the fixes' frame beside the EKF on the same odometry and fixes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from slam_service.eval import evaluate
from slam_service.filters.ground_robot import fuse_odometry_gps
from slam_service.geometry.rotations import C_z
from slam_service.io.trajectory_io import write_tum
from slam_service.messages import Trajectory
from slam_service.sim.sensors import simulate_gps, simulate_odometry
from slam_service.sim.vehicle import fly_ground_robot

WAYPOINTS = np.array(
    [[0.0, 0.0], [8.0, 0.0], [8.0, 6.0], [0.0, 6.0], [0.0, 1.0], [6.0, 1.0], [6.0, 4.0], [2.0, 4.0]]
)


def _planar_trajectory(t_ns: np.ndarray, xyyaw: np.ndarray) -> Trajectory:
    poses = np.tile(np.eye(4), (len(t_ns), 1, 1))
    poses[:, :3, :3] = C_z(xyyaw[:, 2])
    poses[:, 0, 3] = xyyaw[:, 0]
    poses[:, 1, 3] = xyyaw[:, 1]
    return Trajectory(t_ns, poses)


def run_demo(out: Path, seed: int = 0) -> dict:
    """Run the demo and write its outputs under ``out``; returns the summary printed by ``main``."""
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    truth = fly_ground_robot(WAYPOINTS, rate_hz=200.0, speed=1.0, seed=seed)
    sigma_v, sigma_w, sigma_gps = 0.1, 0.1, 0.5
    odo = simulate_odometry(truth, 50.0, sigma_v, sigma_w, rng)
    gps = simulate_gps(truth, 1.0, sigma_gps, rng)

    yaw0 = float(np.arctan2(truth.R_w_b[0, 1, 0], truth.R_w_b[0, 0, 0]))
    x0 = np.array([truth.p_w[0, 0], truth.p_w[0, 1], yaw0])
    run = fuse_odometry_gps(odo, gps, x0, np.diag([0.01, 0.01, 0.001]), sigma_v, sigma_w)
    ref = truth.to_trajectory()
    ekf_traj = _planar_trajectory(run.t_ns, run.ekf)
    dr_traj = _planar_trajectory(run.t_ns, run.dead_reckoning)
    write_tum(out / "ground_truth.tum", ref)
    write_tum(out / "ekf.tum", ekf_traj)
    write_tum(out / "dead_reckoning.tum", dr_traj)
    # The estimates share the ground truth's world frame (they start at its first pose): no alignment.
    r_ekf = evaluate(ekf_traj, ref, align="none", max_dt_s=0.003, plot_path=out / "ekf.png").to_dict()
    r_dr = evaluate(
        dr_traj, ref, align="none", max_dt_s=0.003, plot_path=out / "dead_reckoning.png"
    ).to_dict()
    summary = {
        "path_length_m": float(np.linalg.norm(np.diff(truth.p_w, axis=0), axis=1).sum()),
        "duration_s": float((truth.t_ns[-1] - truth.t_ns[0]) * 1e-9),
        "odometry_samples": len(odo),
        "gps_fixes": len(gps),
        "ekf": r_ekf,
        "dead_reckoning": r_dr,
    }
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    return summary


SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample"


def ekf_on_sequence(seq_path: Path) -> tuple[Trajectory, Trajectory, int]:
    """(the EKF's camera trajectory, the camera's ground truth, fixes used): the EKF of part 2 on a
    sequence's odometry and fixes, started at the true first pose; its planar body pose (z = 0) goes to
    the camera through the sequence's T_b_c."""
    from slam_service.io.sequence import open_sequence

    with open_sequence(seq_path) as seq:
        gt = seq.ground_truth_cam0()
        if gt is None or seq.odometry_noise is None:
            raise ValueError(f"{seq_path}: needs ground truth and simulation.json's odometry noise")
        T_b_c = np.asarray(seq.T_b_c[0])
        T_w_b0 = gt.poses[0] @ np.linalg.inv(T_b_c)
        x0 = np.array([T_w_b0[0, 3], T_w_b0[1, 3], np.arctan2(T_w_b0[1, 0], T_w_b0[0, 0])])
        n = seq.odometry_noise
        run = fuse_odometry_gps(
            seq.odometry(), seq.gps(), x0, np.diag([0.01, 0.01, 0.001]), n.sigma_v, n.sigma_omega
        )
    body = _planar_trajectory(run.t_ns, run.ekf)
    return Trajectory(body.t_ns, body.poses @ T_b_c), gt, run.fixes_used


def run_fusion_demo(out: Path, seed: int = 0, duration_s: float = 20.0) -> dict:
    """Part 3: simulate the ground robot with camera, odometry and GPS, run the factor graph and the EKF
    on it and score both with no alignment; returns the summary (also ``out/report.json``)."""
    from slam_service.pipeline.run import run_sequence
    from slam_service.sim.sequence import SimulationConfig, simulate_sequence

    seq = out / "sequence"
    if not (seq / "rgb.txt").is_file():
        config = SimulationConfig.model_validate(
            {
                "layout": "tum",
                "sensor": "mono",
                "vehicle": "ground",
                "duration_s": duration_s,
                "seed": seed,
                "camera": {"width": 376, "height": 240},
            }  # the simulator's sensors: odometry 50 Hz (0.02 m/s, 0.01 rad/s), GPS 5 Hz (0.3 m)
        )
        simulate_sequence(config, seq)
    report = run_sequence(seq, "mono", out / "slam", odometry=True, gps=True)
    ekf, gt, fixes = ekf_on_sequence(seq)
    r_ekf = evaluate(ekf, gt, align="none", max_dt_s=0.003, plot_path=out / "ekf.png").to_dict()
    write_tum(out / "ekf.tum", ekf)
    summary = {
        "frames": report["frames_in"],
        "fps": report["fps"],
        "graph": report["evaluation"],
        "ekf": r_ekf,
        "gps": report["aiding"]["gps"],
        "odometry": report["aiding"]["odometry"],
        "ekf_fixes": fixes,
    }
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    return summary


def run_slam_demo(sample: Path, out: Path) -> dict:
    """The sample through a real ``slam-service serve`` subprocess and the upload client."""
    import signal
    import subprocess
    import tempfile

    from slam_service.upload import upload_sequence

    with tempfile.TemporaryDirectory(prefix="slam-demo-") as data_dir:
        cmd = [sys.executable, "-m", "slam_service.cli", "serve", "--data-dir", data_dir, "--port", "0"]
        cmd += ["--log-level", "warning"]
        server = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        try:
            assert server.stdout is not None
            line = server.stdout.readline()
            if "listening on" not in line:
                raise RuntimeError(f"the server did not start: {line.strip()!r}")
            url = line.strip().rsplit(" ", 1)[-1]
            print(f"server: {url} (data in {data_dir})")
            last = [-1]

            def progress(op) -> None:  # type: ignore[no-untyped-def]
                md = op.metadata
                if md.frames_done != last[0] or op.done:
                    last[0] = md.frames_done
                    fps = f"{md.fps:.1f} frames/s" if md.fps is not None else ""
                    end = "\n" if op.done else ""
                    sys.stdout.write(
                        f"\r  {md.stage:<9} {md.frames_done}/{md.frames_total or '?'} frames {fps}   {end}"
                    )
                    sys.stdout.flush()

            return upload_sequence(url, sample, "rgbd", out, progress=progress)
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=60)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m slam_service.demo", description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument(
        "--sample", type=Path, default=SAMPLE, help="sequence for the SLAM part (RGB-D, TUM layout)"
    )
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if not args.sample.is_dir():
        print(
            f"demo: the sample {args.sample} is missing (rebuild it: python tools/make_sample.py)",
            file=sys.stderr,
        )
        return 2
    r = run_slam_demo(args.sample, args.out / "slam")
    metrics = json.loads((args.out / "slam" / "metrics.json").read_text())
    print(
        f"SLAM on {args.sample.name} through the service: {r['frames_done']}/{r['frames_total']} frames in "
        f"{r['wall_time_s']:.1f} s; ATE rmse {r['ate_rmse_m']:.4f} m ({r['alignment']}, "
        f"{metrics.get('matched', '?')} poses) -> {args.out / 'slam'}/"
    )
    s = run_demo(args.out / "ekf", args.seed)
    print(
        f"simulated a ground robot: {s['path_length_m']:.1f} m in {s['duration_s']:.1f} s, "
        f"{s['odometry_samples']} odometry samples (50 Hz), {s['gps_fixes']} GPS fixes (1 Hz, sigma 0.5 m)"
    )
    for name in ("dead_reckoning", "ekf"):
        a = s[name]["ate"]
        print(f"{name:15s} ATE rmse {a['rmse']:.3f} m  max {a['max']:.3f} m  ({s[name]['matched']} poses)")
    print(f"EKF outputs in {args.out / 'ekf'}/ (trajectories in TUM format, plots, report.json)")
    f = run_fusion_demo(args.out / "fusion", args.seed)
    g, e = f["graph"]["ate"], f["ekf"]["ate"]
    print(
        f"ground robot, mono camera + wheel odometry + GPS in the factor graph: {f['frames']} frames at "
        f"{f['fps']:.1f} frames/s, {f['gps']['fixes_used']} fixes, {f['odometry']['intervals_used']} "
        "odometry intervals"
    )
    print(
        f"factor graph    ATE rmse {g['rmse']:.3f} m  max {g['max']:.3f} m  (no alignment, {f['graph']['matched']} poses)"
    )
    print(
        f"EKF             ATE rmse {e['rmse']:.3f} m  max {e['max']:.3f} m  (no alignment, same odometry and fixes)"
    )
    print(f"fusion outputs in {args.out / 'fusion'}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
