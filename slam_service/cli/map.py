"""``slam-service map``: describe a map file (``io/map_file.py``; ``slam-service run --map-out`` writes
one)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from slam_service.cli.errors import EXIT_OK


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


def _cmd_info(args: argparse.Namespace) -> int:
    from slam_service.io.map_file import load_map, map_summary

    print(json.dumps(map_summary(load_map(args.file)), indent=1))
    return EXIT_OK
