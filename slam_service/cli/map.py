"""``slam-service map``: describe a map file (``io/map_file.py``; ``slam-service run --map-out`` writes
one) and merge two maps of the same place (``pipeline/map_merge.py``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


def _add_map(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "map",
        help="describe a saved map (slam-service run --map-out FILE)",
        description="Map files: a whole SLAM map (keyframes, landmarks, observations, descriptors, bags of "
        "words) in one versioned file.",
    )
    msub = p.add_subparsers(dest="map_command", required=True, metavar="ACTION")
    i = msub.add_parser(
        "info",
        help="check a map file and print what it holds",
        description="Read and check the whole file, then print its version, sensor, counts and vocabulary "
        "digest as JSON. A file that is not a valid map ends with one line naming what is wrong.",
    )
    i.add_argument("file", type=Path)
    i.set_defaults(func=_cmd_info)
    m = msub.add_parser(
        "merge",
        help="merge two maps of the same place into one",
        description="Find the places the two maps share (bags of words, then 3D matches and RANSAC), "
        "move B into A's frame, fuse the shared landmarks and bundle-adjust the merged map; writes it to "
        "--out and prints how the maps were joined as JSON.",
    )
    m.add_argument("a", type=Path, help="the first map: the merged map is in its frame")
    m.add_argument("b", type=Path)
    m.add_argument("--out", type=Path, required=True, help="the merged map file")
    m.add_argument(
        "--config", type=Path, default=None, help="pipeline configuration (YAML): loop.*, backend.*"
    )
    m.set_defaults(func=_cmd_merge)


def _cmd_info(args: argparse.Namespace) -> int:
    from slam_service.io.map_file import load_map, map_summary

    print(json.dumps(map_summary(load_map(args.file)), indent=1))
    return EXIT_OK


def _cmd_merge(args: argparse.Namespace) -> int:
    from slam_service.cli.run import _load_pipeline_config
    from slam_service.io.map_file import load_map, save_map
    from slam_service.pipeline.map_merge import merge_maps

    if not args.out.parent.is_dir():
        raise CliError(f"{args.out}: the folder {args.out.parent} does not exist")
    merged, report = merge_maps(load_map(args.a), load_map(args.b), _load_pipeline_config(args.config, None))
    save_map(merged, args.out)
    print(json.dumps(report.as_dict(), indent=1))
    return EXIT_OK
