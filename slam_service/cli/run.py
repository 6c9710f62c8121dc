"""``slam-service run``: visual SLAM over a recorded sequence, written to an output folder."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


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
    p.add_argument(
        "--sensor",
        choices=["mono", "stereo", "rgbd", "mono-inertial", "stereo-inertial", "rgbd-inertial"],
        required=True,
    )
    p.add_argument("--format", choices=["auto", "tum", "euroc", "kitti"], default="auto")
    p.add_argument("--camera", type=Path, default=None, help="camera.yaml for sequences without calibration")
    p.add_argument("--config", type=Path, default=None, help="pipeline configuration (YAML)")
    p.add_argument("--detector", choices=["orb", "sift", "harris", "harris-multiscale"], default=None)
    p.add_argument("--final-ba", action="store_true", help="global bundle adjustment at the end")
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames")
    p.add_argument(
        "--odometry", action="store_true", help="fuse the sequence's wheel odometry (odometry.csv; any mode)"
    )
    p.add_argument(
        "--gps",
        action="store_true",
        help="fuse the sequence's GPS fixes (gps.csv; any mode, mono with --odometry); the outputs are then "
        "in the fixes' frame",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--map-out",
        type=Path,
        default=None,
        metavar="FILE",
        help="also save the whole map (keyframes, landmarks, observations, descriptors) to FILE, a map file "
        "(`slam-service map info FILE` describes it)",
    )
    p.add_argument(
        "--map-in",
        type=Path,
        default=None,
        metavar="FILE",
        help="go on from the map in FILE (saved by --map-out with the same sensor, cameras and features): "
        "the camera is relocalised in it and new keyframes extend it",
    )
    p.add_argument(
        "--localize-only",
        action="store_true",
        help="with --map-in: track against the map without changing it (no keyframes, no landmarks)",
    )
    p.add_argument("--first-frame", type=int, default=0, metavar="N", help="start at frame N (0-based)")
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
    if args.map_out is not None and args.map_out.is_dir():
        raise CliError(f"{args.map_out}: is a directory (--map-out names the map file to write)")
    if args.map_out is not None and not args.map_out.parent.is_dir():
        raise CliError(f"{args.map_out}: the folder {args.map_out.parent} does not exist")
    if args.localize_only and args.map_in is None:
        raise CliError("--localize-only needs --map-in FILE: the map to localise in")
    if args.first_frame < 0:
        raise CliError(f"--first-frame must be >= 0, got {args.first_frame}")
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
        odometry=args.odometry,
        gps=args.gps,
        map_out=args.map_out,
        map_in=args.map_in,
        localize_only=args.localize_only,
        first_frame=args.first_frame,
    )
    print(
        f"tracked {report['frames_tracked']}/{report['frames_in']} frames, {report['keyframes']} keyframes, "
        f"{report['landmarks']} landmarks, {report['fps']:.1f} frames/s, peak {report['peak_memory_mb']:.0f} MB"
    )
    if report.get("frames_inertial"):
        print(f"{report['frames_inertial']} frames placed by the IMU alone (the images placed nothing)")
    lc = report.get("loop_closing") or {}
    if lc.get("enabled"):
        print(f"loop closing: {len(lc['loops'])} loops closed, {lc['relocalisations']} relocalisations")
    for warning in report["warnings"]:
        print(f"warning: {warning}", file=sys.stderr)
    aiding = report.get("aiding") or {}
    if "odometry" in aiding:
        o = aiding["odometry"]
        print(
            f"odometry: {o['intervals_used']} intervals used, {sum(o['intervals_skipped'].values())} without samples"
        )
    if "gps" in aiding:
        g = aiding["gps"]
        state = "outputs in the fixes' frame" if g["aligned"] else "not aligned: outputs in the map's frame"
        print(
            f"GPS: {g['fixes_used']}/{g['fixes_received']} fixes used, {g['fixes_rejected']} rejected; {state}"
        )
    ev = report.get("evaluation")
    if ev:
        print(f"ATE rmse {ev['ate']['rmse']:.4f} m ({ev['alignment']}, {ev['matched']} poses)")
    if report.get("map_file"):
        mf = report["map_file"]
        print(
            f"map saved to {mf['path']}: {mf['keyframes']} keyframes, {mf['landmarks']} landmarks, "
            f"{mf['observations']} observations"
        )
    print(f"outputs in {args.out}/")
    return EXIT_OK
