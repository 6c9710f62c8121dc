"""Priors: what the images cannot fix (the gauge, mono scale, weakly constrained variables).

- ``PosePrior``: a keyframe pose held near ``T_w_c`` (the first keyframe's gauge prior, or a weak prior
  on a keyframe that sees too few landmarks); ``Anchor``: the same factor on the oldest keyframe(s) of
  the window, standing for the keyframes that left it;
- ``ScalePrior``: mono, the distance between two keyframe centres, which fixes the map's scale;
- ``LandmarkPrior``: a weak prior on a new landmark's guess, which keeps the depth of a low-parallax
  point determinate (gtsam's Cholesky stops on a near-singular landmark block otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.kind import FactorKind, FactorName
from slam_service.geometry.gtsam_interop import pose_to_gtsam

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PoseMeasurement:
    """Keyframe ``kf_id`` at ``T_w_c`` with 6 sigmas (rotation [rad] first, then translation [m])."""

    kf_id: int
    T_w_c: ArrayLike
    sigmas: ArrayLike


@dataclass(frozen=True)
class DistanceMeasurement:
    """The distance [m] between the centres of keyframes ``kf_a`` and ``kf_b``, with its sigma."""

    kf_a: int
    kf_b: int
    distance: float
    sigma: float


@dataclass(frozen=True)
class PointMeasurement:
    """Landmark ``landmark_id`` at ``p_w`` with an isotropic sigma [m]."""

    landmark_id: int
    p_w: ArrayLike
    sigma: float


class PosePrior(FactorKind[PoseMeasurement]):
    """A prior on X(kf_id) at T_w_c with the measurement's sigmas."""

    tag: ClassVar[str] = "prior"

    def name(self, m: PoseMeasurement) -> FactorName:
        return (self.tag, m.kf_id, 0)

    def keys(self, m: PoseMeasurement) -> tuple[int, ...]:
        return (X(m.kf_id),)

    def factor(self, m: PoseMeasurement) -> gtsam.PriorFactorPose3:
        noise = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(m.sigmas, dtype=np.float64))
        return gtsam.PriorFactorPose3(X(m.kf_id), pose_to_gtsam(m.T_w_c), noise)


class Anchor(PosePrior):
    """A pose prior that holds one of the window's oldest keyframes at its estimate."""

    tag: ClassVar[str] = "anchor"


class ScalePrior(FactorKind[DistanceMeasurement]):
    """Mono: the distance between the centres of X(kf_a) and X(kf_b)."""

    tag: ClassVar[str] = "range"

    def name(self, m: DistanceMeasurement) -> FactorName:
        return (self.tag, m.kf_a, m.kf_b)

    def keys(self, m: DistanceMeasurement) -> tuple[int, ...]:
        return (X(m.kf_a), X(m.kf_b))

    def factor(self, m: DistanceMeasurement) -> gtsam.RangeFactorPose3:
        return gtsam.RangeFactorPose3(
            X(m.kf_a), X(m.kf_b), float(m.distance), gtsam.noiseModel.Isotropic.Sigma(1, m.sigma)
        )


class LandmarkPrior(FactorKind[PointMeasurement]):
    """A prior on L(landmark_id) at p_w."""

    tag: ClassVar[str] = "lmprior"

    def name(self, m: PointMeasurement) -> FactorName:
        return (self.tag, m.landmark_id, 0)

    def keys(self, m: PointMeasurement) -> tuple[int, ...]:
        return (L(m.landmark_id),)

    def factor(self, m: PointMeasurement) -> gtsam.PriorFactorPoint3:
        return gtsam.PriorFactorPoint3(
            L(m.landmark_id),
            np.asarray(m.p_w, dtype=np.float64),
            gtsam.noiseModel.Isotropic.Sigma(3, m.sigma),
        )
