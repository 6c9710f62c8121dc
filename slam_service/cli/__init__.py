"""`slam-service ...`: the command line. It parses arguments and calls the library; nothing else.

Subcommands, one module each: ``eval`` (trajectory accuracy), ``run`` (SLAM over a sequence), ``simulate``
(a seeded sequence with ground truth), ``optimize`` (a pose graph), ``serve`` (the HTTP service), ``keys``
(API keys of a data directory), ``upload`` (a sequence through a server), ``vocabulary`` (visual words for
place recognition) and ``map`` (saved maps). Invalid input ends with one
clear line on stderr and exit status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from slam_service.cli.errors import EXIT_INPUT, EXIT_OK, CliError
from slam_service.cli.eval import _add_eval
from slam_service.cli.keys import _add_keys
from slam_service.cli.map import _add_map
from slam_service.cli.optimize import _add_optimize
from slam_service.cli.run import _add_run
from slam_service.cli.serve import _add_serve, serve_settings, session_manager_factory
from slam_service.cli.simulate import _add_simulate
from slam_service.cli.upload import _add_upload
from slam_service.cli.vocabulary import _add_vocabulary

__all__ = [
    "EXIT_INPUT",
    "EXIT_OK",
    "CliError",
    "build_parser",
    "main",
    "serve_settings",
    "session_manager_factory",
]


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
    _add_vocabulary(sub)
    _add_map(sub)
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
