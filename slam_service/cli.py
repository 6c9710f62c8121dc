"""`slam-service ...`: the command line. It parses arguments and calls the library; nothing else.

Subcommands that exist today: ``eval`` (trajectory accuracy, section 4 of the foundation issue) and
``simulate`` (a seeded sequence with ground truth, section 5). Invalid input ends with one clear line on
stderr and exit status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # serve's types; the modules are imported when serve runs
    from api.service_app import ServiceState
    from api.settings import Settings
    from slam_service.service.sessions import SessionManager

EXIT_OK = 0
EXIT_INPUT = 2


class CliError(Exception):
    """An invalid command line or input: printed as one line, exit status 2."""


def _add_eval(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="accuracy of an estimated trajectory against ground truth (ATE, RPE, drift)",
        description="ATE after SE(3)/Sim(3) Umeyama alignment, RPE and KITTI-style drift. "
        "Formats: TUM (.txt/.tum, 8 columns), KITTI (12 columns; --est-times/--ref-times for "
        "timestamps, otherwise poses are matched by index) and EuRoC/ASL csv.",
    )
    p.add_argument("estimate", type=Path, help="estimated trajectory file")
    p.add_argument("ground_truth", type=Path, help="ground-truth trajectory file")
    p.add_argument("--align", choices=["se3", "sim3", "none"], default="se3", help="alignment (default se3)")
    p.add_argument("--est-format", choices=["auto", "tum", "kitti", "euroc"], default="auto")
    p.add_argument("--ref-format", choices=["auto", "tum", "kitti", "euroc"], default="auto")
    p.add_argument("--est-times", type=Path, default=None, help="KITTI times.txt of the estimate")
    p.add_argument("--ref-times", type=Path, default=None, help="KITTI times.txt of the ground truth")
    p.add_argument("--max-dt", type=float, default=0.01, help="timestamp association tolerance [s]")
    p.add_argument("--rpe-delta", type=float, default=1.0, help="RPE delta (default 1)")
    p.add_argument("--rpe-unit", choices=["f", "m"], default="f", help="RPE delta unit: frames or metres")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG plot (top view, error over time)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=_cmd_eval)


def _cmd_eval(args: argparse.Namespace) -> int:
    from slam_service.eval import evaluate
    from slam_service.io.trajectory_io import read_trajectory

    for path in (args.estimate, args.ground_truth):
        if not path.is_file():
            raise CliError(f"{path}: no such file")
    est = read_trajectory(args.estimate, args.est_format, times_path=args.est_times)
    ref = read_trajectory(args.ground_truth, args.ref_format, times_path=args.ref_times)
    report = evaluate(
        est,
        ref,
        align=args.align,
        max_dt_s=args.max_dt,
        rpe_delta=args.rpe_delta,
        rpe_unit=args.rpe_unit,
        plot_path=args.plot,
    )
    d = report.to_dict()
    if args.json:
        json.dump(d, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        ate = d["ate"]
        print(
            f"matched poses : {d['matched']} (estimate {d['estimate_poses']}, reference {d['reference_poses']})"
        )
        print(f"alignment     : {d['alignment']} (scale {d['scale']:.6f})")
        print(
            f"ATE [m]       : rmse {ate['rmse']:.6f}  mean {ate['mean']:.6f}  "
            f"median {ate['median']:.6f}  max {ate['max']:.6f}"
        )
        rpe = d["rpe"]
        print(
            f"RPE [m]       : rmse {rpe['trans']['rmse']:.6f} per {rpe['delta']:g} {rpe['unit']}  "
            f"[deg] rmse {rpe['rot_deg']['rmse']:.6f}"
        )
        if d.get("drift"):
            print(
                f"drift         : {d['drift']['mean_trans_pct']:.3f} %  {d['drift']['mean_rot_deg_per_m']:.5f} deg/m "
                f"over {d['drift']['n_segments']} segments of {d['drift']['lengths_m']} m"
            )
        if args.plot:
            print(f"plot          : {args.plot}")
    return EXIT_OK


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run visual SLAM over a TUM RGB-D, EuRoC or KITTI sequence (folder or archive)",
        description="Track a sequence and write DIR/trajectory.tum, keyframes.tum, map.ply, colmap/, "
        "config.yaml and report.json (and trajectory.png with ground truth). Symbolic links inside a "
        "sequence folder are followed (a dataset kept as links into a shared store reads as is); inside "
        "an archive they are refused.",
    )
    p.add_argument(
        "sequence",
        type=Path,
        help="sequence folder (symbolic links inside it are followed) or .zip/.tar/.tar.gz archive",
    )
    p.add_argument("--sensor", choices=["mono", "stereo", "rgbd", "stereo-inertial"], required=True)
    p.add_argument("--format", choices=["auto", "tum", "euroc", "kitti"], default="auto")
    p.add_argument("--camera", type=Path, default=None, help="camera.yaml for sequences without calibration")
    p.add_argument("--config", type=Path, default=None, help="pipeline configuration (YAML)")
    p.add_argument("--detector", choices=["orb", "sift", "harris", "harris-multiscale"], default=None)
    p.add_argument("--final-ba", action="store_true", help="global bundle adjustment at the end")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=_cmd_run)


def _load_pipeline_config(path: Path | None, detector: str | None):  # type: ignore[no-untyped-def]
    import yaml

    from slam_service.config import PipelineConfig

    data: dict = {}
    if path is not None:
        if not path.is_file():
            raise CliError(f"{path}: no such config file")
        try:
            loaded = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise CliError(f"{path}: not valid YAML ({e})") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise CliError(f"{path}: the configuration must be a mapping")
        data = loaded or {}
    if detector is not None:
        features = dict(data.get("features") or {})
        features["name"] = detector
        data["features"] = features
    import pydantic

    try:
        return PipelineConfig.model_validate(data)
    except pydantic.ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise CliError(f"{path or 'config'}: {loc}: {err['msg']}") from None


def _cmd_run(args: argparse.Namespace) -> int:
    from slam_service.pipeline.run import run_sequence

    if not args.sequence.exists():
        raise CliError(f"{args.sequence}: no such file or folder")
    config = _load_pipeline_config(args.config, args.detector)
    tty = sys.stderr.isatty()

    def progress(done: int, total: int, fps: float) -> None:
        if tty and (done % 5 == 0 or done == total):
            bar = "#" * int(30 * done / max(total, 1))
            sys.stderr.write(f"\r[{bar:<30}] {done}/{total} frames  {fps:5.1f} frames/s")
            if done == total:
                sys.stderr.write("\n")
            sys.stderr.flush()

    report = run_sequence(
        args.sequence,
        args.sensor,
        args.out,
        format=args.format,
        camera=args.camera,
        config=config,
        final_ba=args.final_ba,
        progress=progress,
        max_frames=args.max_frames,
        observe="auto",  # a second process for long runs (pipeline/observe.py)
    )
    print(
        f"tracked {report['frames_tracked']}/{report['frames_in']} frames, {report['keyframes']} keyframes, "
        f"{report['landmarks']} landmarks, {report['fps']:.1f} frames/s, peak {report['peak_memory_mb']:.0f} MB"
    )
    ev = report.get("evaluation")
    if ev:
        print(f"ATE rmse {ev['ate']['rmse']:.4f} m ({ev['alignment']}, {ev['matched']} poses)")
    print(f"outputs in {args.out}/")
    return EXIT_OK


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="write a seeded simulated sequence (EuRoC or TUM layout) with exact ground truth",
        description="Render a textured room seen by a camera on a quadrotor or ground robot under PID "
        "control, with IMU (and odometry/GPS for the ground robot), in EuRoC (mono/stereo) or TUM (rgbd) "
        "layout. Every option below overrides the YAML --config (fields of SimulationConfig).",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--config", type=Path, default=None, help="SimulationConfig as YAML")
    p.add_argument("--layout", choices=["euroc", "tum"], default=None)
    p.add_argument("--sensor", choices=["mono", "stereo", "rgbd"], default=None)
    p.add_argument("--vehicle", choices=["quadrotor", "ground"], default=None)
    p.add_argument("--duration", type=float, default=None, help="sequence length [s]")
    p.add_argument("--rate", type=float, default=None, help="camera frame rate [Hz]")
    p.add_argument("--width", type=int, default=None, help="image width [px]")
    p.add_argument("--height", type=int, default=None, help="image height [px]")
    p.add_argument("--seed", type=int, default=None)
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    import pydantic
    import yaml

    from slam_service.sim.sequence import SimulationConfig, simulate_sequence

    data: dict = {}
    if args.config is not None:
        if not args.config.is_file():
            raise CliError(f"{args.config}: no such config file")
        data = yaml.safe_load(args.config.read_text()) or {}
        if not isinstance(data, dict):
            raise CliError(f"{args.config}: the configuration must be a mapping")
    for key, value in (
        ("layout", args.layout),
        ("sensor", args.sensor),
        ("vehicle", args.vehicle),
        ("duration_s", args.duration),
        ("seed", args.seed),
    ):
        if value is not None:
            data[key] = value
    if args.sensor == "rgbd" and args.layout is None:
        data["layout"] = "tum"
    camera = dict(data.get("camera") or {})
    for key, value in (("rate_hz", args.rate), ("width", args.width), ("height", args.height)):
        if value is not None:
            camera[key] = value
    if camera:
        data["camera"] = camera
    try:
        config = SimulationConfig.model_validate(data)
    except pydantic.ValidationError as e:
        err = e.errors()[0]
        raise CliError(f"{'.'.join(str(x) for x in err['loc']) or 'config'}: {err['msg']}") from None
    if args.out.exists() and any(args.out.iterdir()):
        raise CliError(f"{args.out}: exists and is not empty")
    s = simulate_sequence(config, args.out)
    print(
        f"wrote {s.n_frames} frames ({s.sensor}, {s.layout} layout, {s.vehicle}), {s.n_imu} IMU samples, "
        f"{s.n_odometry} odometry, {s.n_gps} GPS to {s.out_dir} in {s.total_s:.1f} s"
    )
    return EXIT_OK


def _add_optimize(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "optimize",
        help="optimise a 2D/3D pose graph (g2o, TORO or GTSAM text) with GTSAM",
        description="Batch Levenberg-Marquardt, Gauss-Newton or Dogleg, or incremental iSAM2, from odometry "
        "or chordal (3D) / LAGO (2D) initial values, with a gauge prior on the lowest pose. Prints the "
        "initial and final cost (0.5 sum of squared whitened residuals, prior included), iterations, time.",
    )
    p.add_argument("graph", type=Path, help="pose graph file")
    p.add_argument("--method", choices=["lm", "gn", "dogleg", "isam2"], default="lm")
    p.add_argument("--init", choices=["odometry", "chordal", "lago"], default="odometry")
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--out", type=Path, default=None, help="write the optimised graph as g2o")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=_cmd_optimize)


def _cmd_optimize(args: argparse.Namespace) -> int:
    from slam_service.backend.g2o import load_pose_graph, write_g2o
    from slam_service.backend.pose_graph import optimize_pose_graph

    if not args.graph.is_file():
        raise CliError(f"{args.graph}: no such file")
    pg = load_pose_graph(args.graph)
    r = optimize_pose_graph(pg, method=args.method, init=args.init, max_iterations=args.max_iterations)
    if args.out is not None and r.values is not None:
        write_g2o(args.out, pg, r.values)
    d = {
        "graph": str(args.graph),
        "dim": "3D" if pg.is3d else "2D",
        "poses": pg.num_poses,
        "edges": pg.num_edges,
        "method": str(r.method),
        "init": str(r.init),
        "initial_error": r.initial_error,
        "final_error": r.final_error,
        "iterations": r.iterations,
        "time_s": r.time_s,
        "init_time_s": r.init_time_s,
        "status": str(r.status),
        "message": r.message,
    }
    if args.json:
        print(json.dumps(d, indent=2))
    else:
        print(
            f"{d['graph']}: {d['dim']}, {d['poses']} poses, {d['edges']} edges; {d['method']} from {d['init']}\n"
            f"cost {d['initial_error']:.6g} -> {d['final_error']:.6g} in {d['iterations']} iterations, "
            f"{d['time_s']:.3f} s (+ {d['init_time_s']:.3f} s init); status {d['status']} {d['message']}"
        )
    return EXIT_OK


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the HTTP service (SQLite + files under --data-dir, a worker per live session)",
        description="Serve /v1, /docs, /healthz, /readyz, /metrics. Open mode until the first `keys create`.",
    )
    p.add_argument(
        "--data-dir",
        type=Path,
        default=Path(os.environ.get("SLAM_SERVICE_DATA_DIR", "slam-data")),
        help="database, frames, snapshots (created if missing; default $SLAM_SERVICE_DATA_DIR or ./slam-data)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0 = any free port)")
    p.add_argument(
        "--max-live-sessions",
        type=int,
        default=None,
        help="sessions with a running worker at once (default: the number of cores); idle ones are evicted",
    )
    p.add_argument(
        "--worker-nice",
        type=int,
        default=None,
        metavar="N",
        help="niceness (0-19) added to each SLAM worker over the server's (default: the settings', 10)",
    )
    p.add_argument(
        "--worker-background",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="run the workers in a CPU scheduling group of their own and SCHED_IDLE (Linux; default: on)",
    )
    p.add_argument(
        "--batch-worker-nice",
        type=int,
        default=None,
        metavar="N",
        help="niceness (0-19) added to the worker of a batch upload (default: the settings', 0)",
    )
    p.add_argument("--log-level", choices=["critical", "error", "warning", "info", "debug"], default="info")
    p.set_defaults(func=_cmd_serve)


def serve_settings(args: argparse.Namespace) -> Settings:
    """The service's settings from ``serve``'s arguments (an option not given keeps the settings' default);
    an invalid value is a :class:`CliError` naming the setting and its bound."""
    import pydantic

    from api.settings import Settings

    given = {
        "max_live_sessions": args.max_live_sessions,
        "worker_nice": args.worker_nice,
        "worker_background": args.worker_background,
        "batch_worker_nice": args.batch_worker_nice,
    }
    try:
        return Settings(
            data_dir=args.data_dir,
            host=args.host,
            port=args.port,
            **{k: v for k, v in given.items() if v is not None},
        )
    except pydantic.ValidationError as e:
        err = e.errors()[0]
        raise CliError(f"{'.'.join(map(str, err['loc'])) or 'settings'}: {err['msg']}") from None


def session_manager_factory(settings: Settings) -> Callable[[ServiceState], SessionManager]:
    """The hooks factory of ``serve``: a started :class:`SessionManager` with the settings' live-session cap,
    idle eviction, worker priorities (live and batch) and warm spare workers."""
    from slam_service.service.sessions import SessionManager

    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(
            state.frames,
            max_live=settings.max_live_sessions,
            idle_timeout_s=settings.idle_evict_s,
            worker_nice=settings.worker_nice,
            worker_background=settings.worker_background,
            warm_spares=settings.warm_spare_workers,
            batch_worker_nice=settings.batch_worker_nice,
        )
        m.start()
        return m

    return manager


def _cmd_serve(args: argparse.Namespace) -> int:
    from api.routers import SERVICE_ROUTERS
    from api.routes_viewer import mount_viewer
    from api.service_app import build_service_app
    from slam_service.service.server import ServerError, serve
    from slam_service.service.sessions import CapacityError

    settings = serve_settings(args)
    manager = session_manager_factory(settings)
    app = build_service_app(
        settings,
        routers=SERVICE_ROUTERS,
        hooks_factory=manager,
        status_for={CapacityError: 503},
    )
    mount_viewer(app)
    try:
        serve(
            settings,
            app,
            log_level=args.log_level,
            on_ready=lambda url: print(f"slam-service listening on {url}", flush=True),
        )
    except ServerError as e:
        raise CliError(str(e)) from None
    return EXIT_OK


def _add_keys(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("keys", help="API keys of a service data directory")
    ksub = p.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    c = ksub.add_parser("create", help="create an API key; prints it once (only its hash is stored)")
    c.add_argument("--name", default="default", help="who or what the key is for")
    c.add_argument("--data-dir", type=Path, required=True, help="the service's data directory")
    c.set_defaults(func=_cmd_keys_create)


def _cmd_keys_create(args: argparse.Namespace) -> int:
    from slam_service.service.files import FrameStore
    from slam_service.service.keys import KeyRing
    from slam_service.service.store import StoreError

    try:
        frames = FrameStore.open(args.data_dir)
        try:
            created = KeyRing(frames.store).create(args.name)
        finally:
            frames.close()
    except StoreError as e:  # StoreError is not a ValueError: main() would not catch it
        raise CliError(str(e)) from None
    print(created.plaintext)
    print(
        f"key {created.record.id} ({created.record.name}): send it as X-API-Key; it is not shown again",
        file=sys.stderr,
    )
    return EXIT_OK


def _add_upload(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "upload",
        help="run a sequence through a slam-service server (batch upload) and download the results",
        description="Zip the sequence folder if needed (an archive is sent as it is), POST /v1/uploads, follow "
        "the operation with a progress bar, then write DIR/trajectory.tum, keyframes.tum, map.ply and, when "
        "the sequence has ground truth, metrics.json.",
    )
    p.add_argument("sequence", type=Path, help="sequence folder or .zip/.tar/.tar.gz archive")
    p.add_argument("--server", required=True, help="the service's base URL, e.g. http://127.0.0.1:8000")
    p.add_argument(
        "--sensor", choices=["mono", "stereo", "rgbd", "mono-inertial", "stereo-inertial"], required=True
    )
    p.add_argument("--format", choices=["auto", "tum", "euroc", "kitti"], default="auto")
    p.add_argument("--camera", type=Path, default=None, help="camera.yaml for sequences without calibration")
    p.add_argument(
        "--api-key",
        default=os.environ.get("SLAM_SERVICE_API_KEY"),
        help="X-API-Key (default $SLAM_SERVICE_API_KEY; none in open mode)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.set_defaults(func=_cmd_upload)


def _cmd_upload(args: argparse.Namespace) -> int:
    import httpx

    from api.schemas import Operation
    from slam_service.client import ClientError
    from slam_service.upload import upload_sequence

    tty = sys.stderr.isatty()

    def progress(op: Operation) -> None:
        md = op.metadata
        if not tty:
            return
        total = md.frames_total or 0
        bar = "#" * int(30 * md.frames_done / total) if total else ""
        fps = f"{md.fps:5.1f} frames/s" if md.fps is not None else ""
        sys.stderr.write(f"\r{md.stage:<9} [{bar:<30}] {md.frames_done}/{total or '?'} frames  {fps}  ")
        if op.done:
            sys.stderr.write("\n")
        sys.stderr.flush()

    try:
        s = upload_sequence(
            args.server,
            args.sequence,
            args.sensor,
            args.out,
            api_key=args.api_key,
            format=args.format,
            camera=args.camera,
            progress=progress,
        )
    except ClientError as e:
        raise CliError(str(e)) from None
    except httpx.HTTPError as e:
        raise CliError(f"{args.server}: {e}") from None
    print(
        f"{s['frames_done']}/{s['frames_total']} frames ({s['format']}, {s['sensor']}) in session "
        f"{s['session_id']}, {s['wall_time_s']:.1f} s"
    )
    if s["ate_rmse_m"] is not None:
        print(f"ATE rmse {s['ate_rmse_m']:.4f} m ({s['alignment']})")
    print(f"outputs in {args.out}/")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slam-service", description="slam-service: visual SLAM as a library, a CLI and an HTTP service"
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_eval(sub)
    _add_run(sub)
    _add_simulate(sub)
    _add_optimize(sub)
    _add_serve(sub)
    _add_keys(sub)
    _add_upload(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("slam-service: interrupted", file=sys.stderr)
        return 130
    except (CliError, ValueError, OSError) as exc:
        # Library errors are ValueError subclasses whose message names the file/line/field.
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"slam-service {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
