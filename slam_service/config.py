"""Configuration: one typed pydantic model tree with documented defaults (DESIGN.md, Layers).

Loaded from YAML by the CLI / service and written back resolved (``DIR/config.yaml``); nothing else
reads configuration, and nothing here has logic beyond validation.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

DetectorName = Literal["harris", "harris-multiscale", "sift", "orb"]
DescriptorName = Literal["orb", "sift"]


class _Strict(BaseModel):
    # Unknown keys are errors, so a typo in a config file is reported, not silently ignored.
    model_config = ConfigDict(extra="forbid", frozen=True)


class DetectorConfig(_Strict):
    """Feature detection (notes 7.1): which detector, how many features, how they are spread."""

    name: DetectorName = Field("orb", description="harris | harris-multiscale | sift | orb")
    max_features: int = Field(1000, ge=1, le=100_000, description="features kept per image after bucketing")
    grid_cols: int = Field(8, ge=1, le=64, description="bucketing grid columns")
    grid_rows: int = Field(6, ge=1, le=64, description="bucketing grid rows")
    descriptor: DescriptorName = Field("orb", description="descriptor computed at Harris corners")
    harris_k: float = Field(0.04, gt=0.0, lt=0.25, description="k of R = det M - k trace^2 M")
    harris_threshold: float = Field(0.001, gt=0.0, lt=1.0, description="response threshold / max response")
    orb_levels: int = Field(8, ge=1, le=16, description="ORB pyramid levels")
    orb_scale_factor: float = Field(1.2, gt=1.0, le=2.0, description="ORB pyramid scale factor")
    orb_fast_threshold: int = Field(12, ge=1, le=100, description="FAST threshold of ORB")


class TrackingConfig(_Strict):
    """Frame-to-local-map tracking and keyframe policy (issue 4, Frontend)."""

    local_keyframes: int = Field(10, ge=1, le=200, description="keyframes whose landmarks form the local map")
    search_radius_px: float = Field(15.0, gt=0, description="projection search radius around the prediction")
    search_radius_wide_px: float = Field(50.0, gt=0, description="radius of the second try when few matches")
    refine_radius_px: float = Field(4.0, gt=0, description="radius of the search after the first PnP")
    max_descriptor_distance: float = Field(80.0, gt=0, description="Hamming (ORB) bound; x4 for SIFT L2")
    ratio: float = Field(0.9, gt=0, le=1, description="best / second-best descriptor distance bound")
    pnp_threshold_px: float = Field(3.0, gt=0, description="RANSAC PnP inlier threshold [px]")
    pnp_confidence: float = Field(0.9999, gt=0, lt=1, description="RANSAC confidence")
    min_inliers_ok: int = Field(40, ge=6, description="PnP inliers for state ok")
    min_inliers_weak: int = Field(15, ge=6, description="PnP inliers for state weak (below: lost)")
    max_lost_frames: int = Field(3, ge=1, description="consecutive lost frames before re-initialising")
    kf_tracked_ratio: float = Field(0.75, gt=0, le=1, description="keyframe when inliers < ratio x reference")
    kf_max_interval_s: float = Field(0.5, gt=0, description="keyframe at least this often")
    kf_min_frames: int = Field(1, ge=1, description="frames between keyframes at least")
    max_new_landmarks: int = Field(400, ge=0, description="new landmarks per keyframe at most")
    min_depth_m: float = Field(0.1, gt=0, description="depth range of new landmarks")
    max_depth_m: float = Field(40.0, gt=0, description="depth range of new landmarks")
    cull_min_found_ratio: float = Field(
        0.25, ge=0, le=1, description="landmark culled when found/visible below"
    )
    seed: int = Field(0, description="seed of the RANSAC estimators")
