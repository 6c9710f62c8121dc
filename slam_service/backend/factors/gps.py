"""The GPS factor kind: a position fix on a keyframe's pose, robust to outliers, and the alignment of the
map's world frame to the fixes' frame (DESIGN.md, "Sensor fusion"; notes 1.1, 4.3, 6).

Fixes come in a local east-north-up frame E; the map lives in W (the first keyframe's, or a
gravity-aligned one). ``align_world_to_enu`` estimates ``p_e = s R p_w + t`` from the first fixes and
the antenna's positions at their keyframes (Umeyama, ``eval.alignment``; Sim(3) for mono, whose scale is
free, SE(3) otherwise); a fix is then brought into W, ``p_w = R^T (p_e - t) / s``, with its sigma / s.

The factor is gtsam's ``GPSFactorArm`` on X(k) = T_w_c: the antenna at ``p_b_a`` in the body is at
``p_c_a = T_c_b p_b_a`` in the camera, and the error is ``p_w_c + R_w_c p_c_a - p_w(fix)``. Its noise
is isotropic, in a Huber kernel: a fix further than k sigmas off (multipath, a jump) pulls with a
constant force instead of a growing one.

``AlignedGpsFactor`` is the same residual taken in E with the alignment as a variable of the graph,
E(0) = T_e_w (SE(3): the map is metric), so that the fixes keep correcting the alignment as the map
grows and drifts: ``T_e_w (p_w_c + R_w_c p_c_a) - p_e``. GPSFactorArm has no alignment key, so the
factor is a ``gtsam.CustomFactor`` with the analytic Jacobians (gtsam's right perturbations):
d/dX = R_e_w [-R_w_c [p_c_a]x, R_w_c], d/dE = [-R_e_w [a_w]x, R_e_w], a_w the antenna in W. With
T_e_w = I it is GPSFactorArm's residual (the tests hold it to that).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.kind import FactorError, FactorKind, FactorName, robust
from slam_service.eval.alignment import umeyama
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import hat, se3_inverse
from slam_service.messages import GpsSample

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class WorldToEnu:
    """``p_e = s R p_w + t``: the map's world frame W in the fixes' frame E."""

    R: FloatArray = field(default_factory=lambda: np.eye(3))
    t: FloatArray = field(default_factory=lambda: np.zeros(3))
    s: float = 1.0

    def to_world(self, p_e: ArrayLike) -> FloatArray:
        """Points of E (..., 3) in W."""
        p = np.asarray(p_e, dtype=np.float64)
        return np.asarray((p - self.t) @ self.R / self.s, dtype=np.float64)


def align_world_to_enu(p_w: ArrayLike, p_e: ArrayLike, with_scale: bool = False) -> WorldToEnu:
    """The alignment of W to E from paired antenna positions in W and fixes in E, (N, 3) each, N >= 3 and
    not collinear (Umeyama; raises ``eval.alignment.AlignmentError`` otherwise)."""
    R, t, s = umeyama(p_w, p_e, with_scale)
    return WorldToEnu(R, t, s)


def fix_near(samples: Sequence[GpsSample], t_ns: int, max_dt_ns: int) -> GpsSample | None:
    """The fix closest in time to ``t_ns`` if it is at most ``max_dt_ns`` away (a keyframe's fix)."""
    best = min(samples, key=lambda s: abs(s.t_ns - t_ns), default=None)
    return best if best is not None and abs(best.t_ns - t_ns) <= max_dt_ns else None


@dataclass(frozen=True)
class GpsFix:
    """A fix ``p_e`` [m] in E with its sigma [m], taken at ``t_ns``, for keyframe ``kf_id``; ``p_c_a``:
    where the antenna was at ``t_ns`` in the keyframe's camera, when the vehicle moved since the keyframe
    (None: the kind's lever arm, a fix at the keyframe's time)."""

    kf_id: int
    t_ns: int
    p_e: ArrayLike
    sigma: float
    p_c_a: ArrayLike | None = None


class GpsFactor(FactorKind[GpsFix]):
    """gtsam's GPSFactorArm on X(kf_id) with the antenna's lever arm in the camera, Huber-robust."""

    tag: ClassVar[str] = "gps"

    def __init__(
        self,
        T_b_c: ArrayLike,
        alignment: WorldToEnu,
        huber_k: float,
        p_b_a: ArrayLike = (0.0, 0.0, 0.0),
    ) -> None:
        T = np.asarray(T_b_c, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise FactorError(f"T_b_c must be a finite 4x4 pose, got shape {T.shape}")
        if not (np.isfinite(huber_k) and huber_k > 0.0):
            raise FactorError(f"huber_k must be > 0, got {huber_k}")
        T_c_b = se3_inverse(T)
        self.p_c_a = T_c_b[:3, :3] @ np.asarray(p_b_a, dtype=np.float64) + T_c_b[:3, 3]
        self.alignment = alignment
        self.huber_k = huber_k

    def name(self, m: GpsFix) -> FactorName:
        return (self.tag, m.kf_id, m.t_ns)

    def keys(self, m: GpsFix) -> tuple[int, ...]:
        return (X(m.kf_id),)

    def antenna_w(self, T_w_c: ArrayLike) -> FloatArray:
        """The antenna's positions in W (..., 3) at camera poses T_w_c (..., 4, 4): what a fix measures."""
        T = np.asarray(T_w_c, dtype=np.float64)
        return np.asarray(T[..., :3, :3] @ self.p_c_a + T[..., :3, 3], dtype=np.float64)

    def factor(self, m: GpsFix) -> gtsam.GPSFactorArm:
        if not (np.isfinite(m.sigma) and m.sigma > 0.0):
            raise FactorError(f"GpsFix.sigma must be > 0, got {m.sigma}")
        base = gtsam.noiseModel.Isotropic.Sigma(3, float(m.sigma) / self.alignment.s)
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.huber_k), base)
        return gtsam.GPSFactorArm(X(m.kf_id), self.alignment.to_world(m.p_e), self.p_c_a, noise)


# E(0): T_e_w, the map's world frame in the fixes' frame, a variable of the window once aligned.
ALIGNMENT_KEY = gtsam.Symbol("e", 0).key()


def antenna_in_camera(T_b_c: ArrayLike, p_b_a: ArrayLike) -> FloatArray:
    """The antenna's position in the camera, ``p_c_a = T_c_b p_b_a`` (FactorError for a bad T_b_c)."""
    T = np.asarray(T_b_c, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise FactorError(f"T_b_c must be a finite 4x4 pose, got shape {T.shape}")
    T_c_b = se3_inverse(T)
    return np.asarray(T_c_b[:3, :3] @ np.asarray(p_b_a, dtype=np.float64) + T_c_b[:3, 3], dtype=np.float64)


class AlignedGpsFactor(FactorKind[GpsFix]):
    """A fix on X(kf_id) and the alignment E(0) = T_e_w, robust (module docstring)."""

    tag: ClassVar[str] = "gps_e"

    def __init__(self, T_b_c: ArrayLike, kernel: str, k: float, p_b_a: ArrayLike = (0.0, 0.0, 0.0)) -> None:
        if kernel not in ("huber", "cauchy"):
            raise FactorError(f"kernel must be 'huber' or 'cauchy', got {kernel!r}")
        if not (np.isfinite(k) and k > 0.0):
            raise FactorError(f"the kernel's k must be > 0, got {k}")
        self.p_c_a = antenna_in_camera(T_b_c, p_b_a)
        self.kernel, self.k = kernel, float(k)

    def name(self, m: GpsFix) -> FactorName:
        return (self.tag, m.kf_id, m.t_ns)

    def keys(self, m: GpsFix) -> tuple[int, ...]:
        return (X(m.kf_id), ALIGNMENT_KEY)

    def lever_arm(self, m: GpsFix) -> FloatArray:
        """The antenna in the keyframe's camera at the fix's time."""
        return self.p_c_a if m.p_c_a is None else np.asarray(m.p_c_a, dtype=np.float64).reshape(3)

    def antenna_w(self, T_w_c: ArrayLike, m: GpsFix) -> FloatArray:
        """The antenna in W at the fix's time, for the keyframe at ``T_w_c``."""
        T = np.asarray(T_w_c, dtype=np.float64)
        return np.asarray(T[:3, :3] @ self.lever_arm(m) + T[:3, 3], dtype=np.float64)

    def residual(self, T_w_c: ArrayLike, T_e_w: ArrayLike, m: GpsFix) -> FloatArray:
        """The unwhitened error [m] in E, numpy (for the report's residuals)."""
        A = np.asarray(T_e_w, dtype=np.float64)
        a_w = self.antenna_w(T_w_c, m)
        return np.asarray(A[:3, :3] @ a_w + A[:3, 3] - np.asarray(m.p_e, dtype=np.float64), dtype=np.float64)

    def weight(self, whitened_norm: float) -> float:
        """The kernel's weight of a residual of this many sigmas (iteratively reweighted least squares)."""
        r, k = whitened_norm, self.k
        if self.kernel == "huber":
            return 1.0 if r <= k else k / r
        return 1.0 / (1.0 + (r / k) ** 2)

    def factor(self, m: GpsFix) -> gtsam.CustomFactor:
        if not (np.isfinite(m.sigma) and m.sigma > 0.0):
            raise FactorError(f"GpsFix.sigma must be > 0, got {m.sigma}")
        z = np.asarray(m.p_e, dtype=np.float64).reshape(3).copy()
        c = self.lever_arm(m).copy()
        c_hat = hat(c)

        def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[FloatArray] | None) -> FloatArray:
            T = values.atPose3(this.keys()[0])
            A = values.atPose3(this.keys()[1])
            R, Ra = T.rotation().matrix(), A.rotation().matrix()
            a_w = R @ c + T.translation()
            if H is not None:
                H[0] = Ra @ np.hstack([-R @ c_hat, R])
                H[1] = np.hstack([-Ra @ hat(a_w), Ra])
            return np.asarray(Ra @ a_w + A.translation() - z, dtype=np.float64)

        noise = robust(gtsam.noiseModel.Isotropic.Sigma(3, float(m.sigma)), self.kernel, self.k)
        return gtsam.CustomFactor(noise, [X(m.kf_id), ALIGNMENT_KEY], error)


@dataclass(frozen=True)
class AlignmentMeasurement:
    """T_e_w held near ``T_e_w`` with a 6x6 information matrix (gtsam's tangent: rotation first)."""

    T_e_w: ArrayLike
    information: ArrayLike


class AlignmentPrior(FactorKind[AlignmentMeasurement]):
    """The prior on E(0): weak at the first estimate, then the summary of the fixes that left the window
    (``gps_window``)."""

    tag: ClassVar[str] = "align_prior"

    def name(self, m: AlignmentMeasurement) -> FactorName:
        return (self.tag, 0, 0)

    def keys(self, m: AlignmentMeasurement) -> tuple[int, ...]:
        return (ALIGNMENT_KEY,)

    def factor(self, m: AlignmentMeasurement) -> gtsam.PriorFactorPose3:
        info = np.asarray(m.information, dtype=np.float64)
        return gtsam.PriorFactorPose3(
            ALIGNMENT_KEY,
            pose_to_gtsam(m.T_e_w),
            gtsam.noiseModel.Gaussian.Information(0.5 * (info + info.T)),
        )
