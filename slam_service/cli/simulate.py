"""``slam-service simulate``: a seeded simulated sequence with exact ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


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
