"""``/v1/sessions/{id}/ground-truth`` and ``/metrics``: the ground truth as JSON, its acknowledgement, and
the accuracy of the estimate against it (``slam_service.eval``'s report)."""

from __future__ import annotations

from typing import Annotated, Final, Literal

from pydantic import BaseModel, ConfigDict, Field

from api.schemas.common import Id, RequestModel, ResponseModel, ResultStage, Row3, Seconds, Vec3

MAX_GROUND_TRUTH_POSES: Final = 1_000_000


# ------------------------------------------------------------------------------ ground truth, metrics
class GroundTruthPose(RequestModel):
    """One ground-truth pose: ``T_w_c`` of the left camera as position and quaternion (a TUM line)."""

    t: Seconds
    position: Vec3 = Field(description="p_w_c [m]")
    quaternion: Annotated[list[float], Field(min_length=4, max_length=4)] = Field(
        description="R_w_c as a Hamilton quaternion (w, x, y, z); its norm is 1 within 1e-3 (it is normalised)"
    )


class GroundTruth(RequestModel):
    """``PUT .../ground-truth`` as JSON: the poses of a TUM file as numbers (timestamps not decreasing)."""

    poses: list[GroundTruthPose] = Field(
        min_length=1, max_length=MAX_GROUND_TRUTH_POSES, description="poses in time order"
    )


class GroundTruthAck(ResponseModel):
    """``PUT .../ground-truth``: the ground truth was read and stored."""

    session_id: Id
    poses: int = Field(ge=1, description="poses read")
    t_first: float = Field(description="first timestamp [s]")
    t_last: float = Field(description="last timestamp [s]")


class ErrorStats(ResponseModel):
    """Statistics of an error array (``eval.metrics.Statistic``)."""

    rmse: float = Field(ge=0.0, description="root mean square")
    mean: float = Field(ge=0.0, description="mean")
    median: float = Field(ge=0.0, description="median")
    std: float = Field(ge=0.0, description="population standard deviation")
    min: float = Field(ge=0.0, description="smallest error")
    max: float = Field(ge=0.0, description="largest error")
    sse: float = Field(ge=0.0, description="sum of squares")


class RpeResult(ResponseModel):
    """Relative pose error over pairs ``delta`` apart."""

    delta: float = Field(gt=0.0, description="pair distance, in frames (f) or metres of path (m)")
    unit: Literal["f", "m"] = Field(description="f (frames) | m (metres of path)")
    pairs: int = Field(ge=0, description="pose pairs measured")
    trans: ErrorStats = Field(description="translation error [m]")
    rot_deg: ErrorStats = Field(description="rotation angle error [deg]")


class DriftResult(ResponseModel):
    """KITTI devkit segment drift."""

    lengths_m: list[float] = Field(description="segment lengths [m]")
    trans_pct: list[float] = Field(description="mean translation drift per length [% of the length]")
    rot_deg_per_m: list[float] = Field(description="mean rotation drift per length [deg/m]")
    segments: list[int] = Field(description="segments measured per length")
    mean_trans_pct: float = Field(description="translation drift over all segments [%]")
    mean_rot_deg_per_m: float = Field(description="rotation drift over all segments [deg/m]")
    n_segments: int = Field(ge=0, description="segments measured in all")


class MetricsResponse(ResponseModel):
    """``GET .../metrics``: the estimate against the ground truth (``eval.report.EvaluationReport``)."""

    session_id: Id
    ate: ErrorStats = Field(description="absolute trajectory error of the translation [m], after alignment")
    rpe: RpeResult = Field(description="relative pose error, after alignment")
    drift: DriftResult | None = Field(None, description="null when no KITTI segment fits the path")
    matched: int = Field(ge=0, description="estimate poses associated with a ground-truth pose")
    reference_poses: int = Field(ge=0, description="poses in the ground truth")
    estimate_poses: int = Field(ge=0, description="poses in the estimate")
    association: Literal["time", "index"] = Field(description="how poses were paired: nearest time or index")
    max_dt_s: float = Field(ge=0.0, description="largest timestamp difference accepted in association [s]")
    alignment: Literal["se3", "sim3", "none"] = Field(description="se3, or sim3 for monocular estimates")
    scale: float = Field(gt=0.0, description="scale of the alignment (1 unless sim3)")
    rotation: Annotated[list[Row3], Field(min_length=3, max_length=3)] = Field(
        description="alignment rotation"
    )
    translation: Vec3 = Field(description="alignment translation [m]")


class MetricsQuery(BaseModel):
    """Query of ``GET /v1/sessions/{id}/metrics``."""

    model_config = ConfigDict(extra="forbid")
    align: Literal["auto", "se3", "sim3", "none"] = Field("auto", description="auto: sim3 for mono, else se3")
    rpe_delta: float = Field(1.0, gt=0.0, le=1.0e6, description="RPE pair distance")
    rpe_unit: Literal["f", "m"] = Field("f", description="f (frames) | m (metres of path)")
    stage: ResultStage | None = Field(
        None,
        description="the trajectory evaluated: online | final (after POST :finish; a 409 before it); "
        "default: final once the session is finished, else online",
    )
