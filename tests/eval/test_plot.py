"""The evaluation plot is a valid, non-blank PNG (decoded with matplotlib's reader, i.e. Pillow)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from matplotlib import image as mpimg

from slam_service.eval.plot import PlotError, plot_trajectory
from slam_service.messages import Trajectory

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _circle(n: int, noise: float, seed: int, index_stamps: bool = False) -> Trajectory:
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 2 * np.pi, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = 5 * np.cos(a) + rng.normal(scale=noise, size=n)
    T[:, 1, 3] = 5 * np.sin(a) + rng.normal(scale=noise, size=n)
    t = np.arange(n) if index_stamps else 1_000_000_000 + np.arange(n) * 33_333_333
    return Trajectory(t_ns=t, poses=T)


@pytest.mark.parametrize(("plane", "index_stamps"), [("xy", False), ("auto", True), ("xz", False)])
def test_plot_is_a_valid_non_blank_png(tmp_path: Path, plane: str, index_stamps: bool) -> None:
    ref = _circle(200, 0.0, 0, index_stamps)
    est = _circle(200, 0.05, 1, index_stamps)
    errors = np.linalg.norm(est.positions - ref.positions, axis=1)
    out = plot_trajectory(est, ref, errors, tmp_path / "p.png", plane=plane)  # type: ignore[arg-type]
    assert out == tmp_path / "p.png"
    assert out.read_bytes()[:8] == PNG_SIGNATURE
    img = mpimg.imread(out)
    assert img.ndim == 3 and img.shape[0] >= 300 and img.shape[1] >= 600
    rgb = img[..., :3].reshape(-1, 3)
    assert float(rgb.std()) > 0.05  # not blank
    assert len(np.unique(np.round(rgb, 2), axis=0)) > 50  # lines, colour map, text
    assert os.listdir(tmp_path) == ["p.png"]  # the temporary file is gone


def test_plot_rejects_bad_input(tmp_path: Path) -> None:
    ref = _circle(10, 0.0, 0)
    with pytest.raises(PlotError, match="9 errors for 10"):
        plot_trajectory(ref, ref, np.zeros(9), tmp_path / "x.png")
    with pytest.raises(PlotError, match="NaN"):
        plot_trajectory(ref, ref, np.full(10, np.nan), tmp_path / "x.png")
    with pytest.raises(PlotError, match="unknown plane"):
        plot_trajectory(ref, ref, np.zeros(10), tmp_path / "x.png", plane="uv")  # type: ignore[arg-type]
    assert not (tmp_path / "x.png").exists()
