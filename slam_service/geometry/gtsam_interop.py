"""Conversions between our camera models / 4x4 poses and gtsam's (DESIGN.md: the only geometry module
that imports gtsam, so that the rest of geometry imports without it).

gtsam's calibrations use the same pixel formula as ``CameraModel`` (u = fx x_d + s y_d + u0,
v = fy y_d + v0) and the same pixel-centre convention, so parameters map one to one.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan

FloatArray = NDArray[np.float64]

# A 4x4 given to pose_to_gtsam must be a rigid transform to this tolerance (gtsam would silently keep a
# non-orthonormal rotation).
_RIGID_TOL = 1e-6


class GtsamInteropError(CameraError):
    """A camera or pose that has no exact gtsam counterpart (a CameraError, as the camera API says)."""


def to_gtsam_cal(camera: CameraModel) -> gtsam.Cal3_S2 | gtsam.Cal3DS2 | gtsam.Cal3Fisheye:
    """gtsam.Cal3DS2 for radtan, gtsam.Cal3Fisheye for equidistant, gtsam.Cal3_S2 without distortion."""
    c = camera
    d = c.distortion
    if d is None:
        return gtsam.Cal3_S2(c.fu, c.fv, c.skew, c.cu, c.cv)
    if isinstance(d, RadTan):
        if d.k3 != 0.0:
            raise GtsamInteropError(f"gtsam.Cal3DS2 has k1, k2, p1, p2 only: cannot represent k3={d.k3}")
        return gtsam.Cal3DS2(c.fu, c.fv, c.skew, c.cu, c.cv, d.k1, d.k2, d.p1, d.p2)
    return gtsam.Cal3Fisheye(c.fu, c.fv, c.skew, c.cu, c.cv, d.k1, d.k2, d.k3, d.k4)


def from_gtsam_cal(
    cal: gtsam.Cal3_S2 | gtsam.Cal3DS2 | gtsam.Cal3Fisheye, width: int, height: int
) -> CameraModel:
    """Our CameraModel of a gtsam Cal3_S2 / Cal3DS2 / Cal3Fisheye (gtsam stores no image size)."""
    distortion: RadTan | Equidistant | None
    if isinstance(cal, gtsam.Cal3DS2):
        distortion = RadTan(k1=cal.k1(), k2=cal.k2(), p1=cal.p1(), p2=cal.p2())
    elif isinstance(cal, gtsam.Cal3Fisheye):
        distortion = Equidistant(k1=cal.k1(), k2=cal.k2(), k3=cal.k3(), k4=cal.k4())
    elif isinstance(cal, gtsam.Cal3_S2):
        distortion = None
    else:
        raise GtsamInteropError(f"unsupported gtsam calibration {type(cal).__name__}")
    return CameraModel(
        width=width,
        height=height,
        fu=float(cal.fx()),
        fv=float(cal.fy()),
        cu=float(cal.px()),
        cv=float(cal.py()),
        skew=float(cal.skew()),
        distortion=distortion,
    )


def pose_to_gtsam(T: ArrayLike) -> gtsam.Pose3:
    """gtsam.Pose3 of a 4x4 rigid transform T_a_b (gtsam's Pose3 is T_a_b too: p_a = pose * p_b)."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise GtsamInteropError(f"pose must be 4x4, got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise GtsamInteropError("pose has non-finite entries")
    R = M[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > _RIGID_TOL
        or abs(np.linalg.det(R) - 1.0) > _RIGID_TOL
        or np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > 0.0
    ):
        raise GtsamInteropError(f"pose is not a rigid transform (tolerance {_RIGID_TOL}): {M.tolist()}")
    return gtsam.Pose3(gtsam.Rot3(R), M[:3, 3].copy())


def pose_from_gtsam(pose: gtsam.Pose3) -> FloatArray:
    """The 4x4 float64 matrix of a gtsam.Pose3."""
    return np.array(pose.matrix(), dtype=np.float64)
