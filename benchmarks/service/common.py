"""What the service benchmark's modules share: paths, the log patterns it reads, its error."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Final, Literal

REPO: Final = Path(__file__).resolve().parents[2]
SHARED: Final = REPO.parent / "shared" / "data"
READY: Final = re.compile(r"slam-service listening on (\S+)")
WORKER_LOG: Final = re.compile(r"/sessions/([^/]+)/logs/")
UPLOAD_DONE: Final = re.compile(r"in session (\S+), ")
CPUS: Final = os.cpu_count() or 1
ServerMode = Literal["cli", "max-live", "no-workers"]
Priority = tuple[int, str]  # workers' niceness increment, "normal" | "background" (worker.lower_priority)


class BenchError(RuntimeError):
    """The benchmark cannot go on (a server or a command failed; the message says which and why)."""
