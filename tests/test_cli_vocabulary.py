"""`slam-service vocabulary build | info` as a user runs it: the same input gives the same file bit for bit,
the file describes itself, and bad input ends in one clear line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from slam_service.config import DetectorConfig

CLI = [sys.executable, "-m", "slam_service.cli"]
REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data" / "sample"


def _run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600)


def _one_line_error(p: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_build_is_deterministic_and_described(tmp_path: Path) -> None:
    a, b = tmp_path / "a.vocab", tmp_path / "b.vocab"
    for out in (a, b):
        p = _run("vocabulary", "build", "--out", out, SAMPLE, "--every", "6", "--k", "4", "--depth", "2")
        assert p.returncode == 0, p.stderr
        assert "16 words" in p.stdout
    assert a.read_bytes() == b.read_bytes()
    p = _run("vocabulary", "info", a)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert (info["k"], info["depth"], info["metric"], info["n_words"]) == (4, 2, "hamming", 16)
    assert info["meta"]["features"] == DetectorConfig().model_dump(mode="json")
    assert info["meta"]["training"] == [{"sequence": "sample", "images": 11, "every": 6}]


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    _one_line_error(_run("vocabulary", "build", "--out", tmp_path / "v", tmp_path / "missing"), "missing")
    _one_line_error(
        _run(
            "vocabulary", "build", "--out", tmp_path / "v", SAMPLE, "--features", "sift", "--detector", "orb"
        ),
        "detector orb makes orb descriptors",
    )
    bad = tmp_path / "bad.vocab"
    bad.write_bytes(b"PK\x03\x04 truncated")
    _one_line_error(_run("vocabulary", "info", bad), "bad.vocab", "not a vocabulary file")
