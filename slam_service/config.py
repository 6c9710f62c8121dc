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
