"""Rectification of a calibrated stereo pair (notes 2.1-2.2 for the camera models; OpenCV's
``stereoRectify`` / ``fisheye.stereoRectify``): the shared pinhole camera of both rectified images, the
baseline, the rotations into the rectified frames and the remap tables. ``frontend/stereo.py`` matches
the rectified images.

Frames (DESIGN.md): ``R_rect_c0`` maps unrectified cam0 coordinates to the rectified left frame,
p_rect = R_rect_c0 p_c0, so a pose estimated in the rectified frame converts back as
``T_w_c0 = T_w_rect @ [R_rect_c0 | 0]``. The rectified right camera sits at +baseline along x of the
rectified left frame; a point at depth z has disparity d = u_left - u_right = fu b / z > 0.
Pixels use the pixel-centre convention of OpenCV throughout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant
from slam_service.geometry.lie import make_se3, se3_inverse
from slam_service.messages import Rig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
F32 = NDArray[np.float32]

# A rectified pair must be horizontal: the baseline's y and z components (after rectification) are
# zero to rounding; more than this fraction of |b| means stereoRectify chose a vertical layout.
_HORIZONTAL_TOL = 1e-6


class StereoError(ValueError):
    """Bad stereo calibration, images or matching parameters (the message names the field)."""


def _pose(T: ArrayLike, name: str) -> FloatArray:
    """``T`` as a checked 4x4 rigid transform, or StereoError naming it."""
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise StereoError(f"{name} must be a finite 4x4 pose, got shape {M.shape}")
    R = M[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0.0:
        raise StereoError(f"{name}: the rotation block is not a rotation matrix")
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0]):
        raise StereoError(f"{name}: the last row must be (0, 0, 0, 1), got {M[3].tolist()}")
    return M


@dataclass(frozen=True)
class RectifiedStereo:
    """A rectified stereo pair: the shared pinhole ``camera`` (no distortion) of both rectified images,
    ``baseline`` [m] (> 0, right camera at +x), the rotations ``R_rect_c0`` / ``R_rect_c1`` from each
    unrectified camera frame to its rectified frame, and the float32 remap tables (H, W) that sample
    the raw images: rectified pixel (u, v) of camera i comes from raw pixel (map_i_x, map_i_y)."""

    camera: CameraModel
    baseline: float
    R_rect_c0: FloatArray
    R_rect_c1: FloatArray
    map0_x: F32
    map0_y: F32
    map1_x: F32
    map1_y: F32
    raw0: CameraModel
    raw1: CameraModel

    @property
    def T_c0_rect(self) -> FloatArray:
        """Pose of the rectified left frame in cam0: p_c0 = T_c0_rect p_rect (a pure rotation)."""
        return make_se3(self.R_rect_c0.T, np.zeros(3))

    @property
    def T_rect_c0(self) -> FloatArray:
        """[R_rect_c0 | 0]: T_w_c0 = T_w_rect @ T_rect_c0."""
        return make_se3(self.R_rect_c0, np.zeros(3))

    @property
    def bf(self) -> float:
        """fu * baseline [px m]: depth = bf / disparity."""
        return self.camera.fu * self.baseline

    def rectify(self, left: NDArray, right: NDArray) -> tuple[NDArray, NDArray]:
        """Remap a raw image pair (grey or colour, the raw cameras' size) to the rectified pair
        (bilinear; pixels whose source lies outside the raw image are 0)."""
        w, h = self.raw0.width, self.raw0.height
        for name, img in (("left", left), ("right", right)):
            if img.ndim not in (2, 3) or img.shape[:2] != (h, w):
                raise StereoError(f"rectify: {name} image must be {h}x{w} (H x W), got {img.shape}")
        left_r = cv2.remap(left, self.map0_x, self.map0_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        right_r = cv2.remap(right, self.map1_x, self.map1_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return left_r, right_r

    def rectify_points(self, uv: ArrayLike, which: Literal[0, 1] = 0) -> tuple[FloatArray, BoolArray]:
        """Raw pixels (..., 2) of camera ``which`` to rectified pixels through our camera model
        (unproject, rotate by R_rect_ci, project with the rectified pinhole); (pixels, valid)."""
        raw = self.raw0 if which == 0 else self.raw1
        R = self.R_rect_c0 if which == 0 else self.R_rect_c1
        rays, ok = raw.unproject(uv)
        p = np.einsum("ij,...j->...i", R, rays)
        # Valid = unprojected and in front; the pixel may still lie outside the (cropped) rectified image.
        pix, _in_image = self.camera.project(np.where(ok[..., None], p, np.nan))
        return pix, np.asarray(ok & (p[..., 2] > 0.0), dtype=np.bool_)

    def to_stereo_rig(self) -> Rig:
        """The backend's view of this pair: the rectified, distortion-free left camera and the baseline."""
        return Rig(kind="stereo", camera=self.camera, baseline=self.baseline)


def stereo_rectify(cam0: CameraModel, cam1: CameraModel, T_c1_c0: ArrayLike) -> RectifiedStereo:
    """Rectify a calibrated pair with cv2.stereoRectify (radtan / no distortion) or
    cv2.fisheye.stereoRectify (equidistant), alpha = balance = 0 (only valid pixels in view) and zero
    disparity at infinity; ``T_c1_c0`` maps cam0 coordinates to cam1 (p_c1 = T_c1_c0 p_c0).
    cam1 must be to the right of cam0 (a horizontal pair with positive baseline)."""
    if (cam0.width, cam0.height) != (cam1.width, cam1.height):
        raise StereoError(
            f"cameras must share one image size, got {cam0.width}x{cam0.height} and {cam1.width}x{cam1.height}"
        )
    fisheye0, fisheye1 = isinstance(cam0.distortion, Equidistant), isinstance(cam1.distortion, Equidistant)
    if fisheye0 != fisheye1:
        raise StereoError("both cameras must be fisheye (equidistant) or neither")
    T = _pose(T_c1_c0, "T_c1_c0")
    try:
        K0, d0 = cam0.to_opencv()
        K1, d1 = cam1.to_opencv()
    except CameraError as exc:
        raise StereoError(f"stereo_rectify: {exc}") from exc
    size = (cam0.width, cam0.height)
    R, t = T[:3, :3].copy(), T[:3, 3].reshape(3, 1).copy()
    if not np.linalg.norm(t) > 0.0:
        raise StereoError("T_c1_c0 has a zero translation: the cameras share a centre (no baseline)")
    if fisheye0:
        R1, R2, P1, P2, _Q = cv2.fisheye.stereoRectify(
            K0, d0.reshape(4, 1), K1, d1.reshape(4, 1), size, R, t, cv2.CALIB_ZERO_DISPARITY, balance=0.0
        )
    else:
        R1, R2, P1, P2, _Q, _roi0, _roi1 = cv2.stereoRectify(
            K0, d0, K1, d1, size, R, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0
        )
    P1, P2 = np.asarray(P1, np.float64), np.asarray(P2, np.float64)
    fu = float(P1[0, 0])
    if abs(P2[1, 3]) > _HORIZONTAL_TOL * abs(P2[0, 3]) + 1e-12 or abs(P2[0, 3]) == 0.0:
        raise StereoError(
            f"the pair rectifies vertically (baseline mostly along y of cam0: t = {t.ravel().tolist()}); "
            "only horizontal stereo is supported"
        )
    baseline = -float(P2[0, 3]) / fu
    if baseline <= 0.0:
        raise StereoError(
            f"cam1 is to the left of cam0 (rectified baseline {baseline:.4g} m): swap the cameras"
        )
    rect = CameraModel(
        width=cam0.width,
        height=cam0.height,
        fu=fu,
        fv=float(P1[1, 1]),
        cu=float(P1[0, 2]),
        cv=float(P1[1, 2]),
    )
    if fisheye0:
        m0x, m0y = cv2.fisheye.initUndistortRectifyMap(
            K0, d0.reshape(4, 1), R1, P1[:, :3], size, cv2.CV_32FC1
        )
        m1x, m1y = cv2.fisheye.initUndistortRectifyMap(
            K1, d1.reshape(4, 1), R2, P2[:, :3], size, cv2.CV_32FC1
        )
    else:
        m0x, m0y = cv2.initUndistortRectifyMap(K0, d0, R1, P1[:, :3], size, cv2.CV_32FC1)
        m1x, m1y = cv2.initUndistortRectifyMap(K1, d1, R2, P2[:, :3], size, cv2.CV_32FC1)
    return RectifiedStereo(
        camera=rect,
        baseline=baseline,
        R_rect_c0=np.asarray(R1, np.float64),
        R_rect_c1=np.asarray(R2, np.float64),
        map0_x=np.asarray(m0x, np.float32),
        map0_y=np.asarray(m0y, np.float32),
        map1_x=np.asarray(m1x, np.float32),
        map1_y=np.asarray(m1y, np.float32),
        raw0=cam0,
        raw1=cam1,
    )


def stereo_rectify_from_body(
    cam0: CameraModel, T_b_c0: ArrayLike, cam1: CameraModel, T_b_c1: ArrayLike
) -> RectifiedStereo:
    """``stereo_rectify`` from the body-frame extrinsics of each camera (EuRoC's T_BS):
    T_c1_c0 = T_b_c1^-1 T_b_c0."""
    T0, T1 = _pose(T_b_c0, "T_b_c0"), _pose(T_b_c1, "T_b_c1")
    return stereo_rectify(cam0, cam1, se3_inverse(T1, tol=1e-6) @ T0)
