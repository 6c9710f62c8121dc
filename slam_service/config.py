"""Configuration: one typed pydantic model tree with documented defaults (DESIGN.md, Layers).

Loaded from YAML by the CLI / service and written back resolved (``DIR/config.yaml``); nothing else
reads configuration, and nothing here has logic beyond validation.
"""

from __future__ import annotations

import math
from typing import Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

DetectorName = Literal["harris", "harris-multiscale", "sift", "orb"]
DescriptorName = Literal["orb", "sift"]


class _Strict(BaseModel):
    # Unknown keys are errors, so a typo in a config file is reported, not silently ignored.
    model_config = ConfigDict(extra="forbid", frozen=True)


class DetectorConfig(_Strict):
    """Feature detection (notes 7.1): which detector, how many features, how they are spread."""

    name: DetectorName = Field(
        "harris",
        description="harris | harris-multiscale | sift | orb (default: measured best, benchmarks/RESULTS.md)",
    )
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
    pnp_method: Literal["pycolmap", "opencv"] = Field(
        "pycolmap", description="RANSAC PnP: pycolmap (LO-RANSAC P3P) | opencv (SQPnP RANSAC + LM)"
    )
    motion_model_inlier_ratio: float = Field(
        0.8,
        gt=0,
        le=1,
        description="the motion model's pose, refined, is kept when it explains this share of the matches "
        "(else RANSAC PnP; 1 = always RANSAC)",
    )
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
    # --- stereo: matching the left keypoints in the right image (frontend/stereo.py) --------------------
    stereo_matcher: Literal["klt", "descriptor"] = Field(
        "descriptor",
        description="stereo: klt (Lucas-Kanade from each left keypoint along the row) | descriptor (right "
        "keypoints, ORB distance, SAD search: ORB-SLAM's ComputeStereoMatches); benchmarks/RESULTS.md",
    )
    stereo_klt_window_px: int = Field(15, ge=5, le=61, description="stereo klt: window side [px] (odd)")
    # --- monocular: KLT tracks and triangulation (frontend/mono.py) -------------------------------------
    klt_window_px: int = Field(15, ge=5, le=61, description="mono: KLT window side [px]")
    klt_levels: int = Field(3, ge=0, le=8, description="mono: KLT pyramid levels above the image")
    klt_fb_threshold_px: float = Field(
        1.0, gt=0, description="mono: a KLT track is kept when tracking it back lands this close [px]"
    )
    mono_track_spacing_px: float = Field(
        10.0, gt=0, description="mono: new tracks start at features at least this far from a track [px]"
    )
    mono_max_tracks: int = Field(
        0, ge=0, description="mono: KLT tracks at most (0: as many as the frame has features)"
    )
    mono_init_max_points: int = Field(
        250,
        ge=0,
        description="mono: landmarks of the initial map at most (0: all the initialiser keeps); bounds the "
        "backend's cost of marginalising the first two keyframes",
    )
    mono_min_parallax_deg: float = Field(
        1.0, gt=0, lt=90, description="mono: a track becomes a landmark once its rays differ this much"
    )
    mono_octave_factor: float = Field(
        1.2, ge=1.0, le=2.0, description="mono: projection search radius x factor^octave of the feature"
    )
    mono_max_init_frames: int = Field(
        300,
        ge=2,
        description="mono: frames tracked from one reference before initialisation restarts (the frames in "
        "between are localised once it succeeds; a static start of EuRoC V1_02 lasts 91 frames)",
    )


# --- backend (issue 4, Backend) ---------------------------------------------------------------------

RobustKernel = Literal["huber", "cauchy", "none"]
LagUnit = Literal["keyframes", "seconds"]
BatchMethod = Literal["lm", "gn", "dogleg"]


class BundleAdjustmentConfig(_Strict):
    """Final global bundle adjustment over all keyframes and landmarks (notes 6.1, 6.2; errata 9, 10)."""

    method: BatchMethod = Field("lm", description="lm (Levenberg-Marquardt) | gn (Gauss-Newton) | dogleg")
    max_iterations: int = Field(100, ge=1, le=10_000, description="optimizer iterations at most")
    relative_error_tol: float = Field(
        1e-6, gt=0.0, lt=1.0, description="stop when the cost decreases by less than this fraction"
    )
    absolute_error_tol: float = Field(
        1e-6, ge=0.0, description="stop when the cost decreases by less than this"
    )


class BackendConfig(_Strict):
    """The online backend: iSAM2 in a fixed-lag smoother over keyframe poses and landmarks."""

    # --- measurement model -------------------------------------------------------------------------------
    pixel_sigma: float = Field(1.0, gt=0.0, le=100.0, description="pixel noise sigma per axis [px]")
    robust_kernel: RobustKernel = Field("huber", description="huber | cauchy | none, on the whitened error")
    robust_threshold: float = Field(
        math.sqrt(5.991),
        gt=0.0,
        le=100.0,
        description="kernel parameter k in sigmas (default sqrt(5.991): the 95% chi2 bound of 2 dof)",
    )
    min_disparity_px: float = Field(
        0.1, ge=0.0, description="stereo observations with u_left - u_right below this are used as mono"
    )

    # --- window -----------------------------------------------------------------------------------------
    lag_unit: LagUnit = Field("keyframes", description="keyframes | seconds: the unit of `lag`")
    lag: float = Field(
        10.0,
        gt=0.0,
        description="active window: the last `lag` keyframes, or the keyframes of the last `lag` s",
    )
    mono_lag_factor: float = Field(
        1.5,
        ge=1.0,
        le=10.0,
        description="mono keeps this many times `lag` (rounded to whole keyframes): with no depth measured, "
        "only the window carries the scale",
    )
    relinearize_threshold: float = Field(
        0.01, gt=0.0, description="iSAM2 relinearizes a pose whose delta exceeds this (tangent units)"
    )
    relinearize_threshold_landmark: float | None = Field(
        None,
        gt=0.0,
        description="... and a landmark whose delta exceeds this [m]; None: 0.1 for stereo and RGB-D (depth "
        "measured), the poses' threshold for mono",
    )
    relinearize_skip: int = Field(1, ge=1, le=100, description="iSAM2 checks relinearization every n updates")
    iterations_per_keyframe: int = Field(
        2, ge=1, le=20, description="iSAM2 update() calls per keyframe (each is one Gauss-Newton step)"
    )

    # --- gauge and regularisation ----------------------------------------------------------------------
    gauge_sigma_rot: float = Field(1e-4, gt=0.0, description="prior on the first keyframe: rotation [rad]")
    gauge_sigma_trans: float = Field(1e-4, gt=0.0, description="prior on the first keyframe: translation [m]")
    scale_sigma_ratio: float = Field(
        1e-3, gt=0.0, lt=1.0, description="mono: sigma of the first-baseline length prior / that length"
    )
    landmark_prior_depth_ratio: float = Field(
        1.0,
        ge=0.0,
        description="weak prior on a landmark's initial guess, sigma = ratio x its depth (0 = none)",
    )
    keyframe_prior_min_observations: int = Field(
        10, ge=0, description="a keyframe with fewer observation factors gets a weak prior at its guess"
    )
    keyframe_prior_sigma_rot: float = Field(0.3, gt=0.0, description="that weak prior: rotation [rad]")
    keyframe_prior_sigma_trans: float = Field(1.0, gt=0.0, description="that weak prior: translation [m]")

    # --- landmark admission and removal ------------------------------------------------------------------
    min_parallax_deg: float = Field(
        1.0, ge=0.0, lt=90.0, description="mono: a landmark enters once two of its rays differ this much"
    )
    min_depth: float = Field(1e-3, gt=0.0, description="a landmark must lie this far in front of its cameras")
    outlier_chi2_mono: float = Field(5.991, gt=0.0, description="chi2 bound of a 2-dof (u, v) residual")
    outlier_chi2_stereo: float = Field(
        7.815, gt=0.0, description="chi2 bound of a 3-dof (uL, uR, v) residual"
    )
    outlier_patience: int = Field(
        2, ge=1, le=100, description="updates in a row over the bound before a landmark is removed"
    )

    bundle_adjustment: BundleAdjustmentConfig = Field(
        default_factory=BundleAdjustmentConfig, description="final global bundle adjustment"
    )

    @model_validator(mode="after")
    def _check_lag(self) -> Self:
        if self.lag_unit == "keyframes" and (self.lag != int(self.lag) or self.lag < 2):
            raise ValueError(f"lag in keyframes must be an integer >= 2, got {self.lag}")
        return self


# --- the pipeline: the root of the tree ------------------------------------------------------------


class PipelineConfig(_Strict):
    """The resolved configuration of a run (written to DIR/config.yaml)."""

    features: DetectorConfig = Field(default_factory=DetectorConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    backend: BackendConfig = Field(default_factory=BackendConfig)
    rgbd_depth_noise: float = Field(
        0.008,
        gt=0,
        description="RGB-D depth noise model sigma_z = k z^2 [1/m]: sets the weight of depth in the backend",
    )
