"""What a session computed: its latest pose, its trajectory and its map (with their queries)."""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from api.schemas.common import (
    Id,
    MapFormat,
    Matrix4,
    Matrix6,
    ResponseModel,
    ResultStage,
    SchemaError,
    TrackingState,
    TrajectoryFormat,
    Vec3,
    check_rigid,
)


# --------------------------------------------------------------------------------- pose, trajectory
def _check_covariance(C: list[list[float]]) -> list[list[float]]:
    M = np.asarray(C, dtype=np.float64)
    scale = float(np.max(np.abs(M))) if M.size else 0.0
    if float(np.max(np.abs(M - M.T))) > 1e-9 * scale + 1e-15:
        raise SchemaError("covariance is not symmetric")
    if float(np.min(np.linalg.eigvalsh(M))) < -1e-9 * scale:
        raise SchemaError("covariance is not positive semi-definite")
    return C


class Pose(ResponseModel):
    """``GET /v1/sessions/{id}/pose``: the latest estimate of the left camera."""

    session_id: Id
    tracking: TrackingState = Field(
        description="initializing (no pose yet) | ok | weak | lost | inertial (IMU only)"
    )
    reason: str | None = Field(None, description="why tracking is weak or lost (e.g. 'few PnP inliers')")
    seq: int | None = Field(None, ge=0, description="frame of the estimate; null while initializing")
    t: float | None = Field(None, description="timestamp of that frame [s]")
    t_ns: int | None = Field(None, ge=0, description="timestamp of that frame [ns]")
    T_w_c: Matrix4 | None = Field(
        None, description="camera -> world pose, 4 rows of 4; null while initializing"
    )
    covariance: Matrix6 | None = Field(
        None,
        description=(
            "6x6 covariance of T_w_c in its tangent space, order (rx, ry, rz, tx, ty, tz) [rad, m], right "
            "perturbation T = T_w_c Exp(xi) (GTSAM's Pose3); null until the backend has a marginal"
        ),
    )

    @field_validator("T_w_c")
    @classmethod
    def _rigid(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else check_rigid(v, "T_w_c")

    @field_validator("covariance")
    @classmethod
    def _cov(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else _check_covariance(v)

    @model_validator(mode="after")
    def _consistent(self) -> Pose:
        have = [x is not None for x in (self.seq, self.t, self.t_ns, self.T_w_c)]
        if any(have) != all(have):
            raise SchemaError("seq, t, t_ns and T_w_c are given together or not at all")
        if all(have) == (self.tracking == "initializing"):
            raise SchemaError("a pose is given exactly when tracking is not 'initializing'")
        return self


class TrajectoryPose(ResponseModel):
    """One pose of a trajectory: ``T_w_c`` of the left camera as position and unit quaternion."""

    t: float = Field(description="timestamp [s]")
    t_ns: int = Field(ge=0, description="timestamp [ns]")
    position: Vec3 = Field(description="p_w_c [m]")
    quaternion: Annotated[list[float], Field(min_length=4, max_length=4)] = Field(
        description="R_w_c as a unit Hamilton quaternion (w, x, y, z)"
    )
    kf_id: int | None = Field(None, ge=0, description="keyframe id when the pose is a keyframe's")
    covariance: list[list[float]] | None = Field(
        None,
        description="with `covariance=true` only: the backend window's 6x6 marginal covariance of the keyframe "
        "pose at this timestamp (rx ry rz tx ty tz, right perturbation as gtsam's Pose3, relative to the "
        "window's gauge: the first keyframe while it is in the window, then the oldest one); null for a frame that is no keyframe, or a keyframe that left "
        "the window before any covariance was computed",
    )

    @field_validator("quaternion")
    @classmethod
    def _unit(cls, q: list[float]) -> list[float]:
        n = math.sqrt(sum(x * x for x in q))
        if abs(n - 1.0) > 1e-6:
            raise SchemaError(f"quaternion norm is {n:.9g}, not 1")
        return q

    @field_validator("covariance")
    @classmethod
    def _cov(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else _check_covariance(v)


class TrajectoryResponse(ResponseModel):
    """``GET .../trajectory?format=json``: camera-to-world of the left camera, as `slam-service run` writes."""

    session_id: Id
    keyframes: bool = Field(description="true: keyframe poses only (optimised); false: every tracked frame")
    poses: list[TrajectoryPose] = Field(description="poses in time order")

    @model_validator(mode="after")
    def _ordered(self) -> TrajectoryResponse:
        for i in range(1, len(self.poses)):
            if self.poses[i].t_ns <= self.poses[i - 1].t_ns:
                raise SchemaError(f"poses[{i}] is not after poses[{i - 1}]")
        return self


class TrajectoryQuery(BaseModel):
    """Query of ``GET /v1/sessions/{id}/trajectory``."""

    model_config = ConfigDict(extra="forbid")
    format: TrajectoryFormat = Field(
        "json",
        description="json | tum (text/plain, 't x y z qx qy qz qw') | kitti (12 numbers a line) | euroc (csv)",
    )
    keyframes: bool = Field(False, description="keyframe poses only")
    covariance: bool = Field(
        False,
        description="add each keyframe pose's covariance (format=json and stage=online only: else a 422)",
    )
    stage: ResultStage | None = Field(
        None,
        description="online (as tracked) | final (after the final bundle adjustment of POST :finish; a 409 "
        "before it); default: final once the session is finished, else online",
    )


# ---------------------------------------------------------------------------------------------- map
class MapPoint(ResponseModel):
    """A landmark: id, position in W and colour."""

    id: int = Field(ge=0, description="landmark id (stable across updates)")
    xyz: Vec3 = Field(description="position in W [m]")
    rgb: Annotated[list[Annotated[int, Field(ge=0, le=255)]], Field(min_length=3, max_length=3)] | None = (
        Field(None, description="colour sampled from the first observing keyframe, null when unknown")
    )


class MapResponse(ResponseModel):
    """``GET .../map?format=json``: landmarks inside the bounding box, the first ``limit`` by id."""

    session_id: Id
    total: int = Field(ge=0, description="landmarks inside the bounding box")
    truncated: bool = Field(
        description="true when total > limit and only the first `limit` (by id) are listed"
    )
    points: list[MapPoint] = Field(description="landmarks in increasing id")

    @model_validator(mode="after")
    def _counts(self) -> MapResponse:
        if len(self.points) > self.total or self.truncated != (len(self.points) < self.total):
            raise SchemaError(
                f"{len(self.points)} points listed of total {self.total}, truncated={self.truncated}"
            )
        return self


class MapQuery(BaseModel):
    """Query of ``GET /v1/sessions/{id}/map``; ``limit`` and ``bbox`` apply to format=json only."""

    model_config = ConfigDict(extra="forbid")
    format: MapFormat = Field(
        "json", description="json | ply (binary PLY) | colmap (zip of a COLMAP text model)"
    )
    limit: int | None = Field(
        None, ge=1, le=1_000_000, description="at most this many points (json; default 100000)"
    )
    bbox: str | None = Field(
        None,
        description="xmin,ymin,zmin,xmax,ymax,zmax [m] in W (OGC API bbox order); points inside it only (json)",
    )
    stage: ResultStage | None = Field(
        None,
        description="online (as tracked) | final (after the final bundle adjustment of POST :finish; a 409 "
        "before it); default: final once the session is finished, else online",
    )

    @field_validator("bbox")
    @classmethod
    def _bbox(cls, v: str | None) -> str | None:
        if v is not None:
            parse_bbox(v)
        return v

    @model_validator(mode="after")
    def _json_only(self) -> MapQuery:
        if self.format != "json" and (self.limit is not None or self.bbox is not None):
            raise SchemaError("limit and bbox apply to format=json only")
        return self

    @property
    def effective_limit(self) -> int:
        return 100_000 if self.limit is None else self.limit

    @property
    def box(self) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        """((xmin, ymin, zmin), (xmax, ymax, zmax)) or None."""
        return None if self.bbox is None else parse_bbox(self.bbox)


def parse_bbox(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``xmin,ymin,zmin,xmax,ymax,zmax`` -> (lo, hi); every min below its max, all finite."""
    parts = text.split(",")
    if len(parts) != 6:
        raise SchemaError(
            f"bbox takes 6 comma-separated numbers xmin,ymin,zmin,xmax,ymax,zmax, got {len(parts)}"
        )
    try:
        v = [float(p) for p in parts]
    except ValueError:
        raise SchemaError(f"bbox {text!r}: not numbers") from None
    if not all(math.isfinite(x) for x in v):
        raise SchemaError(f"bbox {text!r}: values must be finite")
    for axis, lo, hi in zip("xyz", v[:3], v[3:], strict=True):
        if not lo < hi:
            raise SchemaError(f"bbox: {axis}min = {lo:g} is not below {axis}max = {hi:g}")
    return (v[0], v[1], v[2]), (v[3], v[4], v[5])
