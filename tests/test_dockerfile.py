"""The container image, checked without a docker engine (none runs here): the Dockerfile's structure,
and its CMD and HEALTHCHECK run for real outside docker against a temporary data directory."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _instructions() -> list[tuple[str, str]]:
    text = (REPO / "Dockerfile").read_text().replace("\\\n", " ")
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _exec_form(rest: str) -> list[str]:
    value = json.loads(rest)
    assert isinstance(value, list) and all(isinstance(x, str) for x in value), rest
    return value


def test_dockerfile_structure() -> None:
    ins = _instructions()
    assert ins[0] == ("ARG", "BASE_IMAGE=python:3.11-slim-bookworm")  # the official image by default
    froms = [r for w, r in ins if w == "FROM"]
    assert len(froms) == 2, "multi-stage: a build stage and a runtime stage"
    assert all(f.startswith("${BASE_IMAGE}") for f in froms)
    runs = [r for w, r in ins if w == "RUN"]
    # installs what `make` installs: the lock, exactly (uv pinned by hash, then uv.lock frozen)
    assert any("--require-hashes -r tools/requirements-uv.txt" in r for r in runs)
    assert any(r.startswith("uv sync --frozen") for r in runs)
    assert not any("pip install" in r and "requirements-uv" not in r for r in runs)
    users = [r for w, r in ins if w == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert any(w == "VOLUME" and "/data" in r for w, r in ins)
    env = " ".join(r for w, r in ins if w == "ENV")
    assert re.search(r"OPENCV_IO_MAX_IMAGE_PIXELS=\d+", env)
    cmd = _exec_form(next(r for w, r in ins if w == "CMD"))
    assert cmd[:2] == ["slam-service", "serve"] and "0.0.0.0" in cmd
    health = next(r for w, r in ins if w == "HEALTHCHECK")
    assert _exec_form(health.split("CMD", 1)[1].strip())[0] == "python"


def test_cmd_and_healthcheck_run_outside_docker(tmp_path: Path) -> None:
    ins = _instructions()
    cmd = _exec_form(next(r for w, r in ins if w == "CMD"))
    health = _exec_form(next(r for w, r in ins if w == "HEALTHCHECK").split("CMD", 1)[1].strip())
    # the image's command, with the data dir of this test and a port the server picks (the image uses /data
    # and 8000): a port probed free beforehand could be taken before the server binds it
    cmd = [sys.executable, "-m", "slam_service.cli", *cmd[1:]]
    cmd[cmd.index("--data-dir") + 1] = str(tmp_path / "data")
    cmd[cmd.index("--port") + 1] = "0"
    env = dict(os.environ, OPENCV_IO_MAX_IMAGE_PIXELS="40000000", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        line = ""
        while time.monotonic() < deadline and "listening on" not in line:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "server exited"
        assert "listening on" in line
        port = int(line.strip().rsplit(":", 1)[1].strip("/"))
        probe = [sys.executable, *health[1:]]
        probe[-1] = probe[-1].replace("127.0.0.1:8000", f"127.0.0.1:{port}")
        assert subprocess.run(probe, timeout=30).returncode == 0
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    # and the health check fails when nothing listens
    assert subprocess.run(probe, timeout=30, capture_output=True).returncode != 0
