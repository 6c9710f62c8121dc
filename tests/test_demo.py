"""`make demo` end to end: a real `slam-service serve`, the bundled sample uploaded through the client."""

from __future__ import annotations

import json
from pathlib import Path

from slam_service.demo import SAMPLE, main


def test_bundled_sample_is_small_and_complete() -> None:
    files = [p for p in SAMPLE.rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) < 10_000_000
    assert all(p.stat().st_size < 1_000_000 for p in files)
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt", "camera.yaml"):
        assert (SAMPLE / name).is_file()


def test_demo_runs_and_reports_measured_accuracy(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "slam" / "metrics.json").read_text())
    rmse = metrics["ate"]["rmse"]
    assert f"ATE rmse {rmse:.4f} m" in out  # the printed figure is the one the service measured
    assert rmse < 0.03
    assert "61/61 frames" in out
    for name in ("trajectory.tum", "keyframes.tum", "map.ply"):
        assert (tmp_path / "slam" / name).stat().st_size > 0
    ekf = json.loads((tmp_path / "ekf" / "report.json").read_text())
    assert ekf["ekf"]["ate"]["rmse"] < ekf["dead_reckoning"]["ate"]["rmse"]
    fusion = json.loads((tmp_path / "fusion" / "report.json").read_text())
    g, e = fusion["graph"]["ate"]["rmse"], fusion["ekf"]["ate"]["rmse"]
    assert f"factor graph    ATE rmse {g:.3f} m" in out and f"EKF             ATE rmse {e:.3f} m" in out
    assert fusion["graph"]["alignment"] == "none" and fusion["gps"]["aligned"]
    assert g < 0.3 and e < 0.3  # both in the fixes' frame (unaligned W would be metres off)
    assert (tmp_path / "fusion" / "slam" / "trajectory.tum").stat().st_size > 0
