"""Marginal covariance of keyframe poses from the iSAM2 window (notes 4: the state's covariance P; DESIGN.md,
"Conventions" and "Sensor fusion").

A keyframe's 6x6 covariance is ``ISAM2.marginalCovariance(X(k))``: tangent order rx ry rz tx ty tz, right
perturbation ``T_w_c Exp(xi)``, as gtsam's Pose3, of the camera the backend estimates (the rectified left
one for stereo), at the smoother's linearisation point. The smoother orders the window's poses last, so
they share the Bayes tree's root clique and a pose's marginal is read from it without re-eliminating the
landmarks; still it is a dense solve per call, so covariances are computed on demand, not per keyframe.

The gauge: the marginal is conditional on what the window's priors fix. While the first keyframe (the
world frame) is in the window, that is the world; once it has left, the window's oldest keyframe is held
at its estimate by the anchor prior (``window``), and every covariance is relative to that anchor
(``reference_keyframe``): it leaves out the uncertainty the anchor had when it was fixed.

Keyframes that left the window keep the last covariance computed for them while they were in it; one that
left before any was computed has none.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Final

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from numpy.typing import NDArray

from slam_service.geometry.lie import se3_adjoint, se3_inverse

FloatArray = NDArray[np.float64]


class CovarianceError(ValueError):
    """A covariance asked of a keyframe the window does not hold, or a bad shape."""


def keyframe_marginal(smoother: gtsam.ISAM2, kf: int) -> FloatArray:
    """6x6 marginal covariance of X(kf) in the smoother (module docstring for its order and gauge)."""
    if not smoother.valueExists(X(kf)):
        raise CovarianceError(f"keyframe {kf} is not in the smoother's window: no marginal covariance")
    C = np.asarray(smoother.marginalCovariance(X(kf)), dtype=np.float64)
    return 0.5 * (C + C.T)  # symmetric to rounding, so a Cholesky of it does not depend on which half


def joint_marginal(smoother: gtsam.ISAM2, kfs: list[int]) -> FloatArray:
    """(6n, 6n) joint marginal covariance of X(k) for the keyframes ``kfs``, blocks in that order."""
    for k in kfs:
        if not smoother.valueExists(X(k)):
            raise CovarianceError(f"keyframe {k} is not in the smoother's window: no marginal covariance")
    keys = gtsam.KeyVector([X(k) for k in kfs])
    J = smoother.jointMarginalCovariance(keys)
    n = len(kfs)
    out = np.empty((6 * n, 6 * n))
    for a, ka in enumerate(kfs):
        for b, kb in enumerate(kfs):
            out[6 * a : 6 * a + 6, 6 * b : 6 * b + 6] = J.at(X(ka), X(kb))
    return 0.5 * (out + out.T)


def relative_pose_covariance(T_w_a: FloatArray, T_w_b: FloatArray, C_ab: FloatArray) -> FloatArray:
    """6x6 covariance of T_a_b = T_w_a^-1 T_w_b (right perturbation) from the (12, 12) joint covariance of
    (T_w_a, T_w_b): with T_w_a Exp(xa), T_w_b Exp(xb), T_a_b becomes T_a_b Exp(-Ad(T_b_a) xa + xb)."""
    C = np.asarray(C_ab, dtype=np.float64)
    if C.shape != (12, 12):
        raise CovarianceError(
            f"relative_pose_covariance: the joint covariance must be (12, 12), got {C.shape}"
        )
    T_b_a = se3_inverse(T_w_b) @ T_w_a
    J = np.hstack([-se3_adjoint(T_b_a), np.eye(6)])
    out = J @ C @ J.T
    return np.asarray(0.5 * (out + out.T), dtype=np.float64)


def position_sigma(C: FloatArray) -> float:
    """The RMS position sigma sqrt(trace(C_tt) / 3) [m] of a pose covariance (rx ry rz tx ty tz)."""
    return float(np.sqrt(np.trace(np.asarray(C)[3:, 3:]) / 3.0))


# the image factors of the backend (factors/projection.py, factors/stereo.py): what pixel_sigma weighs
IMAGE_FACTORS: Final = (
    gtsam.GenericStereoFactor3D,
    gtsam.GenericProjectionFactorCal3_S2,
    gtsam.GenericProjectionFactorCal3DS2,
    gtsam.GenericProjectionFactorCal3Fisheye,
)


def image_variance_factor(smoother: gtsam.ISAM2) -> tuple[float, int]:
    """The a-posteriori variance factor of the window's image factors and its redundancy r: their whitened
    squares over r = measurements - 3 per landmark - 6 per keyframe they involve. About 1 when
    ``pixel_sigma`` is the features' actual noise, else (actual / pixel_sigma)^2: the covariances scale
    with it."""
    values = smoother.calculateEstimate()
    factors = smoother.getFactorsUnsafe()
    chi2, m = 0.0, 0
    keys: set[int] = set()
    for i in range(factors.size()):
        if not factors.exists(i):
            continue
        f = factors.at(i)
        if isinstance(f, IMAGE_FACTORS):
            chi2 += 2.0 * f.error(values)  # an inlier's whitened square (the Huber kernel is quadratic there)
            m += f.dim()
            keys.update(f.keys())
    chars = np.array(sorted(keys), dtype=np.uint64) >> np.uint64(56)  # a key's symbol character
    r = m - 3 * int(np.sum(chars == ord("l"))) - 6 * int(np.sum(chars == ord("x")))
    return (chi2 / r if r > 0 else float("nan")), r


class KeyframeCovariances:
    """The last marginal covariance computed for each keyframe (module docstring), by keyframe id."""

    def __init__(self) -> None:
        self.last: dict[int, FloatArray] = {}

    def compute(self, smoother: gtsam.ISAM2, kfs: Iterable[int]) -> dict[int, FloatArray]:
        """The marginals of ``kfs`` (keyframes of the window) now; kept as their last covariance."""
        out = {k: keyframe_marginal(smoother, k) for k in kfs}
        self.last.update(out)
        return out

    def known(self) -> dict[int, FloatArray]:
        """Every keyframe's last covariance (those never computed are absent)."""
        return dict(self.last)


def covariance_summary(
    covariances: dict[int, FloatArray], reference_t_ns: int | None, variance_factor: tuple[float, int]
) -> dict[str, object]:
    """report.json's summary of keyframe covariances (by keyframe t_ns, time order): the latest keyframe's
    sigmas (rx ry rz [rad], tx ty tz [m]), the median position sigma, the keyframe they are relative to
    (``reference_t_ns``: the gauge, module docstring) and the image factors' ``image_variance_factor``."""
    vf, r = variance_factor
    fit = {"image_variance_factor": vf if np.isfinite(vf) else None, "image_redundancy": r}
    if not covariances:
        return {"keyframes": 0, **fit}
    t_last = next(reversed(covariances))
    C = covariances[t_last]
    return {
        "order": "rx ry rz tx ty tz, right perturbation (gtsam Pose3) of T_w_c of the left camera",
        "reference_t_ns": reference_t_ns,
        "keyframes": len(covariances),
        "latest": {
            "t_ns": t_last,
            "sigma": np.sqrt(np.diag(C)).tolist(),
            "position_sigma_m": position_sigma(C),
            "rotation_sigma_deg": float(np.degrees(np.sqrt(np.trace(C[:3, :3]) / 3.0))),
        },
        "median_position_sigma_m": float(np.median([position_sigma(c) for c in covariances.values()])),
        **fit,
    }
