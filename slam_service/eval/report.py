"""One call from two trajectories to a JSON-ready evaluation report.

``evaluate`` associates (nearest time as evo, or by index for KITTI poses without time), aligns
(Umeyama SE(3) / Sim(3) / none), and measures ATE (APE of the translation, metres), RPE
(translation and rotation angle for a delta in frames or metres) and the KITTI devkit drift.
RPE and drift use the aligned estimate: SE(3) alignment leaves them unchanged, Sim(3) corrects the
scale of a monocular estimate (evo_rpe without ``-as`` would not).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from slam_service.eval.alignment import Alignment, AlignMethod
from slam_service.eval.alignment import align as align_trajectory
from slam_service.eval.association import (
    AssociationError,
    associate,
    associate_by_index,
    is_index_stamped,
    subset,
)
from slam_service.eval.metrics import (
    APE,
    DeltaUnit,
    DriftResult,
    ErrorResult,
    PoseRelation,
    kitti_drift,
    rpe,
)
from slam_service.eval.plot import plot_trajectory
from slam_service.messages import Trajectory

Matching = Literal["auto", "time", "index"]


@dataclass(frozen=True)
class EvaluationReport:
    """Everything ``evaluate`` measured; ``to_dict()`` is the JSON report (plain floats, metres)."""

    ate: ErrorResult
    rpe_trans: ErrorResult
    rpe_rot_deg: ErrorResult
    drift: DriftResult | None
    alignment: Alignment
    association: Literal["time", "index"]
    matched: int
    reference_poses: int
    estimate_poses: int
    max_dt_s: float
    rpe_delta: float
    rpe_unit: DeltaUnit
    plot_path: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """``{"ate", "rpe", "drift", "matched", "reference_poses", "estimate_poses", "alignment",
        "scale", ...}``; ``drift`` is None when no segment fits the reference path."""
        drift = None
        if self.drift is not None:
            d = self.drift
            drift = {
                "lengths_m": list(d.lengths),
                "trans_pct": list(d.trans_pct),
                "rot_deg_per_m": list(d.rot_deg_per_m),
                "segments": list(d.segments),
                "mean_trans_pct": d.mean_trans_pct,
                "mean_rot_deg_per_m": d.mean_rot_deg_per_m,
                "n_segments": d.n_segments,
            }
        delta: float | int = int(self.rpe_delta) if self.rpe_unit == "f" else float(self.rpe_delta)
        return {
            "ate": dict(self.ate.stats),
            "rpe": {
                "delta": delta,
                "unit": self.rpe_unit,
                "pairs": int(self.rpe_trans.errors.size),
                "trans": dict(self.rpe_trans.stats),
                "rot_deg": dict(self.rpe_rot_deg.stats),
            },
            "drift": drift,
            "matched": self.matched,
            "reference_poses": self.reference_poses,
            "estimate_poses": self.estimate_poses,
            "association": self.association,
            "max_dt_s": self.max_dt_s,
            "alignment": self.alignment.method,
            "scale": float(self.alignment.s),
            "rotation": [[float(v) for v in row] for row in self.alignment.R],
            "translation": [float(v) for v in self.alignment.t],
            "plot": self.plot_path,
        }


def _match(
    est: Trajectory, ref: Trajectory, match: Matching, max_dt_s: float, offset_s: float
) -> tuple[Any, Any, str]:
    if match == "auto":
        e_idx, r_idx = is_index_stamped(est), is_index_stamped(ref)
        if e_idx and r_idx:
            match = "index"
        elif e_idx != r_idx:
            raise AssociationError(
                "one trajectory has times and the other only pose indices (KITTI without times.txt): "
                "give the times of both, or match='index'"
            )
        else:
            match = "time"
    if match == "index":
        i_est, i_ref = associate_by_index(est, ref)
        return i_est, i_ref, "index"
    if match == "time":
        i_est, i_ref = associate(est, ref, max_dt_s, offset_s)
        return i_est, i_ref, "time"
    raise AssociationError(f"unknown match {match!r} (auto, time, index)")


def evaluate(
    est: Trajectory,
    ref: Trajectory,
    align: AlignMethod = "se3",
    max_dt_s: float = 0.01,
    rpe_delta: float = 1,
    rpe_unit: DeltaUnit = "f",
    plot_path: str | os.PathLike[str] | None = None,
    *,
    match: Matching = "auto",
    offset_s: float = 0.0,
    drift_lengths: tuple[float, ...] | None = None,
) -> EvaluationReport:
    """Associate, align and measure est against ref (module doc); optionally write the PNG plot.

    ``match``: ``auto`` = by index when both have index stamps (KITTI without times), else by time.
    ``drift_lengths`` default: by the reference path length (``metrics.default_drift_lengths``).
    The plot's top view is the reference's plane of largest spread (x-y, or x-z for KITTI).
    """
    i_est, i_ref, how = _match(est, ref, match, max_dt_s, offset_s)
    est_m, ref_m = subset(est, i_est), subset(ref, i_ref)
    aligned, alignment = align_trajectory(est_m, ref_m, align)
    ape = APE(PoseRelation.translation_part)
    ape.process_data(aligned, ref_m)
    ate = ErrorResult(ape.errors, ape.get_all_statistics(), ape.relation, alignment=alignment)
    rpe_t = rpe(aligned, ref_m, rpe_delta, rpe_unit, PoseRelation.translation_part)
    rpe_r = rpe(aligned, ref_m, rpe_delta, rpe_unit, PoseRelation.rotation_angle_deg)
    drift = kitti_drift(aligned, ref_m, drift_lengths)
    plot = None
    if plot_path is not None:
        title = f"ATE rmse {ate.stats['rmse']:.4g} m ({align} alignment, {len(i_est)} poses)"
        plot = str(plot_trajectory(aligned, ref_m, ate.errors, Path(plot_path), title=title, plane="auto"))
    return EvaluationReport(
        ate=ate,
        rpe_trans=rpe_t,
        rpe_rot_deg=rpe_r,
        drift=drift,
        alignment=alignment,
        association="index" if how == "index" else "time",
        matched=len(i_est),
        reference_poses=len(ref),
        estimate_poses=len(est),
        max_dt_s=float(max_dt_s),
        rpe_delta=float(rpe_delta),
        rpe_unit=rpe_unit,
        plot_path=plot,
    )
