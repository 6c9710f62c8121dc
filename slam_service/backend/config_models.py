"""Configuration of the visual backend (issue 4, "Backend"): pydantic models with documented defaults.

These models join the configuration tree of ``slam_service/config.py`` later; until then they live here.
Unknown keys are errors and the models are frozen, as in ``config.py``.
"""

from __future__ import annotations

import math
from typing import Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

RobustKernel = Literal["huber", "cauchy", "none"]
LagUnit = Literal["keyframes", "seconds"]
BatchMethod = Literal["lm", "gn", "dogleg"]


class _Strict(BaseModel):
    # Unknown keys are errors, so a typo in a config file is reported, not silently ignored.
    model_config = ConfigDict(extra="forbid", frozen=True)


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
    relinearize_threshold: float = Field(
        0.01, gt=0.0, description="iSAM2 relinearizes a variable whose delta exceeds this (tangent units)"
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
