"""PNG plot of an evaluation: top view of reference and aligned estimate, and the error over time.
Matplotlib's Agg canvas only (no pyplot, no global state, no display).

The top view is x-y (a gravity-aligned world, z up). ``plane="auto"`` picks instead the two axes along
which the reference spreads most: x-z for KITTI, whose world is the first camera frame (y down).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import ArrayLike

from slam_service.eval.association import is_index_stamped
from slam_service.messages import Trajectory

Plane = Literal["auto", "xy", "xz", "yz"]
_AXES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


class PlotError(ValueError):
    """Inputs that cannot be plotted (lengths disagree, empty, not finite)."""


def plot_trajectory(
    est_aligned: Trajectory,
    ref: Trajectory,
    errors: ArrayLike,
    path: str | os.PathLike[str],
    title: str = "trajectory error",
    error_label: str = "APE [m]",
    plane: Plane = "xy",
) -> Path:
    """Write a PNG: left the top view of ``ref`` and ``est_aligned`` (coloured by error), right
    ``errors`` (one per estimated pose) against time since the first estimated pose (against the
    pose index for KITTI poses without time). Atomic write (temporary file + ``os.replace``)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if len(est_aligned) == 0 or len(ref) == 0:
        raise PlotError("cannot plot an empty trajectory")
    if e.shape[0] != len(est_aligned):
        raise PlotError(f"{e.shape[0]} errors for {len(est_aligned)} estimated poses")
    for what, arr in (("errors", e), ("estimate", est_aligned.positions), ("reference", ref.positions)):
        if not np.all(np.isfinite(arr)):
            raise PlotError(f"{what} contains NaN or inf")
    if plane == "auto":
        spread = np.ptp(ref.positions, axis=0)
        a, b = sorted(int(k) for k in np.argsort(spread)[-2:])
    elif plane in _AXES:
        a, b = _AXES[plane]
    else:
        raise PlotError(f"unknown plane {plane!r} (auto, xy, xz, yz)")
    p_est, p_ref = est_aligned.positions[:, (a, b)], ref.positions[:, (a, b)]
    names = "xyz"
    if is_index_stamped(est_aligned):
        t, t_label = est_aligned.t_ns.astype(np.float64), "pose index"
    else:
        t, t_label = (
            (est_aligned.t_ns - est_aligned.t_ns[0]).astype(np.float64) * 1e-9,
            "time since start [s]",
        )

    fig = Figure(figsize=(11.0, 4.8), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(title)
    top, err = fig.subplots(1, 2, width_ratios=(1.0, 1.2))
    top.plot(p_ref[:, 0], p_ref[:, 1], color="0.35", lw=1.5, ls="--", label="reference")
    top.plot(p_est[:, 0], p_est[:, 1], color="tab:blue", lw=0.8, alpha=0.6, label="estimate")
    sc = top.scatter(p_est[:, 0], p_est[:, 1], c=e, s=4, cmap="viridis", zorder=3)
    fig.colorbar(sc, ax=top, label=error_label, shrink=0.8)
    top.set_xlabel(f"{names[a]} [m]")
    top.set_ylabel(f"{names[b]} [m]")
    top.set_title(f"top view ({names[a]}-{names[b]})")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(loc="best", fontsize=8)
    err.plot(t, e, color="tab:red", lw=1.0, label=error_label)
    err.axhline(float(np.sqrt(np.mean(e * e))), color="k", ls=":", lw=1.0, label="rmse")
    err.set_xlabel(t_label)
    err.set_ylabel(error_label)
    err.set_title("error over time")
    err.grid(True, alpha=0.3)
    err.legend(loc="best", fontsize=8)

    out = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".png", dir=out.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png")
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return out
