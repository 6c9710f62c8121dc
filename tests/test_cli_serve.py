"""``slam-service serve``: its settings reach the session manager and the workers (``--worker-nice``,
``--worker-background``); out-of-range values are one-line errors with exit status 2. The end-to-end test
runs the real command and reads the spawned worker's niceness from ``/proc``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from api.service_app import ServiceState
from slam_service.cli import build_parser, main
from slam_service.cli.serve import serve_settings, session_manager_factory
from slam_service.io.sequence import open_sequence
from slam_service.service.sessions import SessionManager
from slam_service.service.upload_input import session_setup
from slam_service.service.worker import LocalProcessEngine

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data" / "sample"


def _args(tmp_path: Path, *extra: str) -> list[str]:
    return ["serve", "--data-dir", str(tmp_path / "data"), "--port", "0", *extra]


def test_worker_priority_options_reach_the_settings(tmp_path: Path) -> None:
    parser = build_parser()
    default = serve_settings(parser.parse_args(_args(tmp_path)))
    assert (default.worker_nice, default.worker_background, default.batch_worker_nice) == (10, True, 0)
    given = serve_settings(
        parser.parse_args(
            _args(tmp_path, "--worker-nice", "3", "--no-worker-background", "--batch-worker-nice", "5")
        )
    )
    assert (given.worker_nice, given.worker_background, given.batch_worker_nice) == (3, False, 5)
    assert serve_settings(parser.parse_args(_args(tmp_path, "--worker-nice", "0"))).worker_nice == 0


@pytest.mark.parametrize(
    ("option", "value", "bound"),
    [("worker", "20", "19"), ("worker", "-1", "0"), ("batch-worker", "20", "19")],
)
def test_a_worker_niceness_out_of_range_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], option: str, value: str, bound: str
) -> None:
    assert main(_args(tmp_path, f"--{option}-nice", value)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    setting = option.replace("-", "_") + "_nice"
    assert len(err) == 1 and err[0].count(setting) >= 1 and bound in err[0], err
    assert not (tmp_path / "data").exists()  # refused before the data directory is opened


def test_the_session_manager_builds_engines_with_the_settings_priority(tmp_path: Path) -> None:
    settings = serve_settings(
        build_parser().parse_args(
            _args(tmp_path, "--worker-nice", "4", "--no-worker-background", "--batch-worker-nice", "2")
        )
    )
    state = ServiceState(settings, hooks_factory=session_manager_factory(settings))
    state.open()
    try:
        manager = state.hooks
        assert isinstance(manager, SessionManager)
        assert (manager.worker_nice, manager.worker_background, manager.batch_worker_nice) == (4, False, 2)
        engine = manager.engine_factory()  # what the manager opens a session with (not started here)
        assert isinstance(engine, LocalProcessEngine)
        assert (engine.nice, engine.background) == (4, False)
    finally:
        state.close()


def _niceness(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except OSError:
                continue
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="needs Linux /proc")
def test_serve_spawns_workers_at_the_given_niceness(tmp_path: Path) -> None:
    with open_sequence(SAMPLE) as seq:
        setup = session_setup(seq, "rgbd")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "slam_service.cli",
            *_args(tmp_path, "--worker-nice", "6"),
            "--log-level",
            "warning",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on http://127.0.0.1:" in line, line
        url = line.strip().rsplit(" ", 1)[-1]
        r = httpx.post(f"{url}/v1/sessions", json=setup, timeout=120)  # opens the session's worker
        assert r.status_code == 201, r.text
        workers = [
            pid for pid in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
        ]
        deadline = time.monotonic() + 10  # the resource tracker is a child too: keep the one that niced
        while not any(_niceness(p) > 0 for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        niced = {_niceness(p) for p in workers} - {_niceness(proc.pid)}
        assert niced == {min(_niceness(proc.pid) + 6, 19)}, (workers, niced)
        assert _niceness(proc.pid) == os.nice(0)  # the server itself keeps its priority
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 0, proc.stderr.read() if proc.stderr else ""
