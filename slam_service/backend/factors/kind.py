"""The interface every factor kind of the backend's graph implements, and what the kinds share.

A kind turns one measurement into one gtsam factor and says which variables it constrains, so that the
window can remove a factor when one of its variables leaves without knowing what the factor is. Names of
factors are ``(tag, a, b)``: the kind's tag and the ids of what it constrains (0 where a kind has one).
Variables are ``X(kf_id)`` (a keyframe's left-camera pose ``T_w_c``) and ``L(landmark_id)`` (a world
point); a kind that needs more (velocities and biases for IMU, say) adds its own symbols.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Generic, TypeVar

import gtsam
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

# gtsam.Symbol keeps 56 bits for the index under the character.
MAX_ID = (1 << 56) - 1

FactorName = tuple[str, int, int]
M = TypeVar("M", contravariant=True)


class FactorError(ValueError):
    """A rig or observation the factors cannot represent (the message names the field)."""


class FactorKind(ABC, Generic[M]):
    """One kind of factor: the gtsam factor of a measurement ``M``, its name and the keys it constrains."""

    tag: ClassVar[str]

    @abstractmethod
    def name(self, m: M) -> FactorName:
        """The factor's name in the backend's bookkeeping (unique among the factors of a graph)."""

    @abstractmethod
    def keys(self, m: M) -> tuple[int, ...]:
        """The gtsam keys of the variables the factor constrains."""

    @abstractmethod
    def factor(self, m: M) -> gtsam.NonlinearFactor:
        """The gtsam factor of the measurement."""


def robust(base: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    """``base`` wrapped in the configured robust kernel ("huber", "cauchy"; anything else: none)."""
    if kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def pose_sigmas(sigma_rot: float, sigma_trans: float) -> FloatArray:
    """The 6 sigmas of a Pose3 prior in gtsam's tangent order (rotation first, then translation)."""
    return np.array([sigma_rot] * 3 + [sigma_trans] * 3, dtype=np.float64)
