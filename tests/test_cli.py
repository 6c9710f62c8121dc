"""`slam-service` as a user runs it: a subprocess, its exit status, stdout and stderr."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CLI = [sys.executable, "-m", "slam_service.cli"]


def _run(*args: str | Path, check_rc: int | None = None) -> subprocess.CompletedProcess[str]:
    p = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True, timeout=600)
    if check_rc is not None:
        assert p.returncode == check_rc, p.stderr
    return p


def _one_line_error(p: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_eval_json_reproduces_evo(shared_data: Path) -> None:
    ref = shared_data / "reference_trajectories"
    p = _run(
        "eval", ref / "KITTI_00_ORB.txt", ref / "KITTI_00_gt.txt", "--align", "se3", "--json", check_rc=0
    )
    d = json.loads(p.stdout)
    # evo_ape kitti KITTI_00_gt.txt KITTI_00_ORB.txt -a: rmse 1.30345 (EXPECTED.md / orb_ape.zip)
    assert d["ate"]["rmse"] == pytest.approx(1.3034497145650266, abs=1e-9)
    assert d["matched"] == 4541
    assert d["alignment"] == "se3"
    assert {"rmse", "mean", "median", "max"} <= set(d["ate"])
    assert "rpe" in d and "scale" in d


def test_eval_plot_and_text(shared_data: Path, tmp_path: Path) -> None:
    ref = shared_data / "reference_trajectories"
    png = tmp_path / "plot.png"
    p = _run(
        "eval",
        ref / "freiburg1_xyz-rgbdslam.txt",
        ref / "freiburg1_xyz-groundtruth.txt",
        "--plot",
        png,
        check_rc=0,
    )
    assert "ATE" in p.stdout and "785" in p.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_errors_are_one_line(tmp_path: Path) -> None:
    _one_line_error(_run("eval", tmp_path / "nope.txt", tmp_path / "nope2.txt"), "nope.txt", "no such file")
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 x 0 0 0 1\n")
    good = tmp_path / "good.txt"
    good.write_text("0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 1\n0.2 1 2 3 0 0 0 1\n")
    _one_line_error(_run("eval", bad, good), "bad.txt", "2")


def test_run_errors(tmp_path: Path, shared_data: Path) -> None:
    out = tmp_path / "out"
    _one_line_error(_run("run", tmp_path / "missing", "--sensor", "rgbd", "--out", out), "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("not a sequence")
    _one_line_error(_run("run", empty, "--sensor", "rgbd", "--out", out), "layout")
    # a TUM sequence without camera.yaml: missing calibration
    src = shared_data / "tum_7scenes_a"
    seq = tmp_path / "tum"
    seq.mkdir()
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        shutil.copy(src / name, seq / name)
    (seq / "rgb").mkdir()
    (seq / "depth").mkdir()
    for i in range(5):
        shutil.copy(src / "rgb" / f"{i:06d}.jpg", seq / "rgb")
        shutil.copy(src / "depth" / f"{i:06d}.png", seq / "depth")
    # keep only the 5 frames
    for name in ("rgb.txt", "depth.txt"):
        lines = (src / name).read_text().splitlines()
        head = [ln for ln in lines if ln.startswith("#")]
        body = [ln for ln in lines if not ln.startswith("#")][:5]
        (seq / name).write_text("\n".join(head + body) + "\n")
    _one_line_error(_run("run", seq, "--sensor", "rgbd", "--out", out), "calibration")
    # with the calibration but a corrupt image: the error names the image
    shutil.copy(src / "camera.yaml", seq / "camera.yaml")
    (seq / "rgb" / "000002.jpg").write_bytes(b"not a jpeg at all")
    _one_line_error(_run("run", seq, "--sensor", "rgbd", "--out", out), "000002.jpg")
    # a stereo run of a one-camera sequence: said so, not a crash
    _one_line_error(_run("run", seq, "--sensor", "stereo", "--out", out), "stereo")


def test_bad_config_is_named(tmp_path: Path, shared_data: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("tracking:\n  search_radius_px: -3\n")
    p = _run(
        "run", shared_data / "tum_7scenes_a", "--sensor", "rgbd", "--config", cfg, "--out", tmp_path / "o"
    )
    _one_line_error(p, "tracking.search_radius_px")
    cfg.write_text("trackin: {}\n")
    _one_line_error(
        _run(
            "run", shared_data / "tum_7scenes_a", "--sensor", "rgbd", "--config", cfg, "--out", tmp_path / "o"
        ),
        "trackin",
    )


def test_simulate_then_eval_round_trip(tmp_path: Path) -> None:
    out = tmp_path / "sim"
    p = _run(
        "simulate",
        "--out",
        out,
        "--sensor",
        "rgbd",
        "--duration",
        "0.5",
        "--width",
        "160",
        "--height",
        "120",
        check_rc=0,
    )
    assert "frames" in p.stdout
    gt = out / "groundtruth.txt"
    assert gt.is_file()
    # the ground truth against itself: zero error
    d = json.loads(_run("eval", gt, gt, "--json", check_rc=0).stdout)
    assert d["ate"]["rmse"] < 1e-9
    _one_line_error(_run("simulate", "--out", out, "--sensor", "rgbd"), "not empty")


def test_optimize_reproduces_gtsam_and_writes_g2o(shared_data: Path, tmp_path: Path) -> None:
    g = shared_data / "pose_graphs" / "gtsam" / "pose3example-grid.txt"
    out = tmp_path / "opt.g2o"
    d = json.loads(_run("optimize", g, "--method", "lm", "--out", out, "--json", check_rc=0).stdout)
    # EXPECTED.md: pose3example-grid, LM from odometry, 127.941 -> 43.4987 in 3 iterations
    assert d["initial_error"] == pytest.approx(127.941, rel=1e-5)
    assert d["final_error"] == pytest.approx(43.4987, rel=1e-5)
    assert d["iterations"] == 3
    # the written graph is already optimal: optimising it again changes (almost) nothing
    again = json.loads(_run("optimize", out, "--json", check_rc=0).stdout)
    assert again["initial_error"] == pytest.approx(43.4987, rel=1e-4)
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 zero 1 0 0 1 0 1\n")
    _one_line_error(_run("optimize", bad), "bad.g2o:2")


def test_serve_and_keys(tmp_path: Path) -> None:
    import signal

    import httpx

    data = tmp_path / "data"
    proc = subprocess.Popen(
        [*CLI, "serve", "--data-dir", str(data), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on http://127.0.0.1:" in line, line
        url = line.strip().rsplit(" ", 1)[-1]
        assert httpx.get(f"{url}/healthz", timeout=10).json()["status"] == "ok"
        assert httpx.get(f"{url}/v1/sessions", timeout=10).status_code == 200  # open mode: no key yet
        key = _run("keys", "create", "--data-dir", data, "--name", "ci", check_rc=0).stdout.strip()
        assert key.startswith("sk_")
        assert httpx.get(f"{url}/v1/sessions", timeout=10).status_code == 401
        r = httpx.get(f"{url}/v1/sessions", headers={"X-API-Key": key}, timeout=10)
        assert r.status_code == 200
        # the key is stored hashed: its plaintext is nowhere in the database files
        for f in data.glob("slam.db*"):
            assert key.encode() not in f.read_bytes()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
