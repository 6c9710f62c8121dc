"""`slam-service run --map-out` and `slam-service map info` as a user runs them: the map of a run is saved
whole, the same run saves the same bytes, and a bad map file ends in one clear line with status 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from slam_service.io.map_file import load_map
from slam_service.io.trajectory_io import read_trajectory

CLI = [sys.executable, "-m", "slam_service.cli"]
REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "data" / "sample"

pytestmark = pytest.mark.slow


def _run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600)


def _one_line_error(p: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_run_saves_the_map_and_info_describes_it(tmp_path: Path) -> None:
    maps = []
    for name in ("a", "b"):
        out, map_file = tmp_path / name, tmp_path / f"{name}.slammap"
        p = _run(
            "run",
            SAMPLE,
            "--sensor",
            "rgbd",
            "--max-frames",
            "30",
            "--final-ba",
            "--out",
            out,
            "--map-out",
            map_file,
        )
        assert p.returncode == 0, p.stderr
        assert f"map saved to {map_file}" in p.stdout
        maps.append(map_file)
    # the same run, the same file bit for bit
    assert maps[0].read_bytes() == maps[1].read_bytes()
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    m = load_map(maps[0])
    assert report["map_file"]["keyframes"] == len(m.kf_ids) == report["keyframes"] >= 3
    # the map's keyframes are the run's keyframes.tum (written with 9 decimals, quaternions)
    kf = read_trajectory(tmp_path / "a" / "keyframes.tum", "tum")
    assert np.array_equal(kf.t_ns, m.kf_t_ns)
    assert np.allclose(kf.poses, m.keyframe_poses_c0(), atol=1e-6)
    p = _run("map", "info", maps[0])
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert (info["format"], info["version"], info["sensor"]) == ("slam-service-map", 1, "rgbd")
    assert info["keyframes"] == len(m.kf_ids)
    assert info["landmarks"] == len(m.lm_ids) == report["map_file"]["landmarks"]
    assert info["observations"] == len(m.obs_kf_ids) > info["landmarks"]
    # the loop closer's index: every keyframe's bag of words, of the shipped vocabulary
    assert info["vocabulary"].startswith("sha256:") and info["bow_keyframes"] == len(m.kf_ids)


def test_bad_map_files_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.slammap"
    bad.write_bytes(b"PK\x03\x04 truncated")
    _one_line_error(_run("map", "info", bad), "bad.slammap", "not a map file")
    _one_line_error(_run("map", "info", tmp_path / "none.slammap"), "none.slammap", "cannot read")
    _one_line_error(_run("map", "info", tmp_path), "cannot read")
    # refused before the run starts
    _one_line_error(
        _run("run", SAMPLE, "--sensor", "rgbd", "--out", tmp_path / "o", "--map-out", tmp_path),
        "is a directory",
    )
    _one_line_error(
        _run("run", SAMPLE, "--sensor", "rgbd", "--out", tmp_path / "o", "--map-out", tmp_path / "x" / "m"),
        "does not exist",
    )
    assert not (tmp_path / "o").exists()


def test_map_in_localize_only_and_merge_from_the_command_line(tmp_path: Path) -> None:
    """The first 60 frames mapped, frames 20-49 localised in that map without changing it (the map saved
    after is the same) and in its frame (the poses are the first run's); bad uses are one line."""
    first = tmp_path / "first.slammap"
    p = _run(
        "run", SAMPLE, "--sensor", "rgbd", "--max-frames", "60", "--out", tmp_path / "a", "--map-out", first
    )
    assert p.returncode == 0, p.stderr
    p = _run(
        "run", SAMPLE, "--sensor", "rgbd", "--first-frame", "20", "--max-frames", "30", "--out", tmp_path / "b",
        "--map-in", first, "--localize-only", "--map-out", tmp_path / "again.slammap",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    report = json.loads((tmp_path / "b" / "report.json").read_text())
    assert report["keyframes"] == 0 and report["frames_tracked"] >= 27
    assert report["segments"] == 1 and report["losses"] == 0
    # the map did not change (the landmarks' states aside: the first run's window is gone, they are dormant)
    again, before = load_map(tmp_path / "again.slammap"), load_map(first)
    for name in (
        "kf_t_ns",
        "kf_T_w_c",
        "lm_ids",
        "lm_p_w",
        "lm_descriptors",
        "obs_lm_ids",
        "obs_uv",
        "bow_words",
    ):
        assert np.array_equal(getattr(again, name), getattr(before, name)), name
    mapped = read_trajectory(tmp_path / "a" / "trajectory.tum", "tum")
    placed = read_trajectory(tmp_path / "b" / "trajectory.tum", "tum")
    same = np.isin(mapped.t_ns, placed.t_ns)
    assert same.sum() == len(placed)
    d = np.linalg.norm(mapped.poses[same, :3, 3] - placed.poses[:, :3, 3], axis=1)
    assert d.max() < 0.03  # the first run's frame: no alignment
    _one_line_error(
        _run("run", SAMPLE, "--sensor", "rgbd", "--out", tmp_path / "c", "--localize-only"),
        "--localize-only needs",
    )
    _one_line_error(_run("map", "merge", first, first, "--out", tmp_path / "m.slammap"), "same times")
