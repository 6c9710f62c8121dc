"""slam_service.eval (DESIGN.md, Layers): association, alignment, ATE / RPE / drift, plots, reports.

Figures follow evo 1.38.1 (see :mod:`slam_service.eval.metrics`); eval imports geometry, not io.
"""

from slam_service.eval.alignment import (
    Alignment,
    AlignmentError,
    AlignMethod,
    align,
    apply_alignment,
    umeyama,
)
from slam_service.eval.association import (
    AssociationError,
    associate,
    associate_by_index,
    is_index_stamped,
    subset,
)
from slam_service.eval.metrics import (
    APE,
    RPE,
    DriftResult,
    ErrorResult,
    MetricsError,
    PoseRelation,
    Statistic,
    ape,
    default_drift_lengths,
    get_all_statistics,
    get_statistic,
    kitti_drift,
    mean_rpe_per_length,
    pairs_by_index,
    pairs_by_path,
    rpe,
)
from slam_service.eval.plot import PlotError, plot_trajectory
from slam_service.eval.report import EvaluationReport, evaluate

__all__ = [
    "APE",
    "RPE",
    "AlignMethod",
    "Alignment",
    "AlignmentError",
    "AssociationError",
    "DriftResult",
    "ErrorResult",
    "EvaluationReport",
    "MetricsError",
    "PlotError",
    "PoseRelation",
    "Statistic",
    "align",
    "ape",
    "apply_alignment",
    "associate",
    "associate_by_index",
    "default_drift_lengths",
    "evaluate",
    "get_all_statistics",
    "get_statistic",
    "is_index_stamped",
    "kitti_drift",
    "mean_rpe_per_length",
    "pairs_by_index",
    "pairs_by_path",
    "plot_trajectory",
    "rpe",
    "subset",
    "umeyama",
]
