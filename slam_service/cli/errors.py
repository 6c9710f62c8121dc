"""What every subcommand shares: :class:`CliError` and the exit statuses of :func:`slam_service.cli.main`."""

from __future__ import annotations

EXIT_OK = 0
EXIT_INPUT = 2


class CliError(Exception):
    """An invalid command line or input: printed as one line, exit status 2."""
