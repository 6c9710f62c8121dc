"""``slam-service keys``: the API keys of a service data directory."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from slam_service.cli.errors import EXIT_OK, CliError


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
