"""``slam-service upload``: a sequence run through a slam-service server, its results downloaded."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


def _add_upload(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "upload",
        help="run a sequence through a slam-service server (batch upload) and download the results",
        description="Zip the sequence folder if needed (an archive is sent as it is), POST /v1/uploads, follow "
        "the operation with a progress bar, then write DIR/trajectory.tum, keyframes.tum, map.ply and, when "
        "the sequence has ground truth, metrics.json. With --final-ba the session is finished first (the "
        "final global bundle adjustment, as `slam-service run --final-ba`), and the files are its final "
        "stage.",
    )
    p.add_argument("sequence", type=Path, help="sequence folder or .zip/.tar/.tar.gz archive")
    p.add_argument("--server", required=True, help="the service's base URL, e.g. http://127.0.0.1:8000")
    p.add_argument(
        "--sensor",
        choices=["mono", "stereo", "rgbd", "mono-inertial", "stereo-inertial", "rgbd-inertial"],
        required=True,
    )
    p.add_argument("--format", choices=["auto", "tum", "euroc", "kitti"], default="auto")
    p.add_argument("--camera", type=Path, default=None, help="camera.yaml for sequences without calibration")
    p.add_argument(
        "--odometry", action="store_true", help="fuse the sequence's wheel odometry (odometry.csv)"
    )
    p.add_argument(
        "--gps", action="store_true", help="fuse the sequence's GPS fixes (gps.csv; mono: with --odometry)"
    )
    p.add_argument(
        "--final-ba",
        action="store_true",
        help="finish the session (POST :finish: global bundle adjustment at the end) before downloading",
    )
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
            odometry=args.odometry,
            gps=args.gps,
            final_ba=args.final_ba,
        )
    except ClientError as e:
        raise CliError(str(e)) from None
    except httpx.HTTPError as e:
        raise CliError(f"{args.server}: {e}") from None
    print(
        f"{s['frames_done']}/{s['frames_total']} frames ({s['format']}, {s['sensor']}) in session "
        f"{s['session_id']}, {s['wall_time_s']:.1f} s"
    )
    if s["final_ba"] is not None:
        ba = s["final_ba"]
        print(
            f"final bundle adjustment: cost {ba['cost_before']:.6g} -> {ba['cost_after']:.6g} ({ba['status']})"
        )
    if s["ate_rmse_m"] is not None:
        print(f"ATE rmse {s['ate_rmse_m']:.4f} m ({s['alignment']})")
    print(f"outputs in {args.out}/")
    return EXIT_OK
