"""An image observation of a landmark: what the image factor kinds (projection, stereo) share.

A landmark has at most one observation factor per keyframe, named ``("obs", kf_id, landmark_id)`` and
on X(kf_id) and L(landmark_id), whichever kind it is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors.kind import FactorKind, FactorName


@dataclass(frozen=True)
class PixelObservation:
    """Landmark ``landmark_id`` seen by keyframe ``kf_id`` at left pixel (u, v); ``u_right`` is the
    right-image column of a stereo (or virtual-stereo) measurement, NaN without one."""

    kf_id: int
    landmark_id: int
    u: float
    v: float
    u_right: float


class ImageObservationKind(FactorKind[PixelObservation]):
    """What the image kinds share: a landmark has one observation factor per keyframe, on X(k) and L(j)."""

    tag: ClassVar[str] = "obs"

    def name(self, m: PixelObservation) -> FactorName:
        return (self.tag, m.kf_id, m.landmark_id)

    def keys(self, m: PixelObservation) -> tuple[int, ...]:
        return (X(m.kf_id), L(m.landmark_id))
