"""Stereo initialisation pieces: rectification of a calibrated pair and sparse matching along epipolar
rows with sub-pixel disparity, as ORB-SLAM's ``Frame::ComputeStereoMatches`` (notes 2.1-2.2 for the camera
models, 7.3 for the depth of a matched point); the matchers' parameters are ``config.StereoConfig``.

Frames (DESIGN.md): ``R_rect_c0`` maps unrectified cam0 coordinates to the rectified left frame,
p_rect = R_rect_c0 p_c0, so a pose estimated in the rectified frame converts back as
``T_w_c0 = T_w_rect @ [R_rect_c0 | 0]``. The rectified right camera sits at +baseline along x of the
rectified left frame; a point at depth z has disparity d = u_left - u_right = fu b / z > 0.
Pixels use the pixel-centre convention of OpenCV throughout, pyramid levels included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.config import StereoKltConfig, StereoMatchConfig
from slam_service.frontend.features import FLOAT_DISTANCE_FACTOR, Features
from slam_service.frontend.matching import track_klt
from slam_service.geometry.camera import CameraError, CameraModel, Equidistant
from slam_service.geometry.lie import make_se3, se3_inverse
from slam_service.messages import Rig

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]

# A rectified pair must be horizontal: the baseline's y and z components (after rectification) are
# zero to rounding; more than this fraction of |b| means stereoRectify chose a vertical layout.
_HORIZONTAL_TOL = 1e-6


class StereoError(ValueError):
    """Bad stereo calibration, images or matching parameters (the message names the field)."""


def _pose(T: ArrayLike, name: str) -> FloatArray:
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


# --- sparse stereo matching ------------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoMatches:
    """Per left keypoint (N,): matched right keypoint index (-1 none), sub-pixel u_right, disparity
    [px] and depth fu b / disparity [m] (NaN where unmatched), and the SAD cost of the refinement."""

    right_index: IntArray
    u_right: FloatArray
    disparity: FloatArray
    depth: FloatArray
    sad: FloatArray

    @property
    def valid(self) -> BoolArray:
        return np.asarray(np.isfinite(self.u_right), dtype=np.bool_)

    def __len__(self) -> int:
        return int(self.right_index.shape[0])


def _grey(image: NDArray, name: str) -> NDArray[np.uint8]:
    if image.ndim == 3 and image.shape[2] == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise StereoError(
            f"{name} image must be uint8 (H, W) grey or (H, W, 3) BGR, got {image.dtype} {image.shape}"
        )
    return image


def _rectified_pair(
    left_image: NDArray, right_image: NDArray, fu: float, baseline: float, who: str
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The grey images of a rectified pair, after checking them and the rig (the matchers' inputs)."""
    if not (math.isfinite(fu) and fu > 0.0 and math.isfinite(baseline) and baseline > 0.0):
        raise StereoError(f"{who}: fu and baseline must be > 0, got fu={fu}, baseline={baseline}")
    L, R = _grey(left_image, "left"), _grey(right_image, "right")
    if L.shape != R.shape:
        raise StereoError(f"left and right images differ in size: {L.shape} vs {R.shape}")
    return L, R


def image_pyramid(image: NDArray[np.uint8], levels: int, scale_factor: float) -> list[U8]:
    """Level l is the image resized by 1 / scale_factor^l (as the ORB pyramid), bilinear."""
    h, w = image.shape
    out = [image]
    for level in range(1, levels):
        s = scale_factor**level
        size = (max(1, round(w / s)), max(1, round(h / s)))
        out.append(np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_LINEAR), dtype=np.uint8))
    return out


def _to_level(x: FloatArray, s: float) -> FloatArray:
    """Level coordinates of level-0 pixels (pixel-centre convention: pixel corners scale by 1/s)."""
    return np.asarray((x + 0.5) / s - 0.5, dtype=np.float64)


def _sad_search(
    ref: U8,
    tgt: U8,
    ref_u: IntArray,
    ref_v: IntArray,
    tgt_u0: IntArray,
    opt: StereoMatchConfig,
) -> tuple[FloatArray, FloatArray]:
    """For each point: the (2h+1)^2 patch of ``ref`` centred at integer (ref_u, ref_v), slid along row
    ref_v of ``tgt`` over centres tgt_u0 + [-search, search]; both patches minus their mean (or centre
    pixel, ORB-SLAM): robust to a brightness offset. Returns the sub-pixel centre in ``tgt`` (parabola
    or equiangular fit through the best SAD and its neighbours; NaN when the minimum is at the search
    border, the fit is degenerate, the step exceeds 1 px or a patch leaves the image) and the best SAD."""
    half, search = opt.sad_half_window, opt.sad_search
    n = ref_u.shape[0]
    centre = np.full(n, np.nan)
    best_cost = np.full(n, np.nan)
    if n == 0:
        return centre, best_cost
    h_img, w_ref = ref.shape
    w_tgt = tgt.shape[1]
    inside = (
        (ref_v - half >= 0)
        & (ref_v + half < min(h_img, tgt.shape[0]))
        & (ref_u - half >= 0)
        & (ref_u + half < w_ref)
        & (tgt_u0 - half - search >= 0)
        & (tgt_u0 + half + search < w_tgt)
    )
    idx = np.flatnonzero(inside)
    if idx.size == 0:
        return centre, best_cost
    width = 2 * half + 1
    d = np.arange(-half, half + 1)
    ds = np.arange(-half - search, half + search + 1)
    # Gather through flat indices (about twice as fast as 2-D fancy indexing).
    ref_flat, tgt_flat = np.ascontiguousarray(ref).ravel(), np.ascontiguousarray(tgt).ravel()
    off_ref = (d[:, None] * w_ref + d[None, :]).ravel()
    off_tgt = (d[:, None] * w_tgt + ds[None, :]).ravel()
    base_ref = ref_v[idx] * w_ref + ref_u[idx]
    base_tgt = ref_v[idx] * w_tgt + tgt_u0[idx]
    patch = ref_flat[base_ref[:, None] + off_ref].reshape(-1, width, width).astype(np.float32)
    strip = tgt_flat[base_tgt[:, None] + off_tgt].reshape(-1, width, ds.size).astype(np.float32)
    if opt.patch_normalisation == "mean":
        patch -= patch.mean(axis=(1, 2), keepdims=True)
        # Window means from running column sums: window k spans strip columns k .. k + 2h.
        col = np.concatenate(
            [np.zeros((idx.size, 1), np.float32), np.cumsum(strip.sum(axis=1), axis=1)], axis=1
        )
        offset = (col[:, width:] - col[:, :-width]) / np.float32(width * width)  # (n, 2s+1)
    else:
        patch -= patch[:, half : half + 1, half : half + 1]
        offset = strip[:, half, half : half + 2 * search + 1]  # the centre pixel of each window
    # One offset at a time keeps the temporaries at (n, 2h+1, 2h+1) (cache-sized), 2s+1 numpy passes.
    cost = np.empty((idx.size, 2 * search + 1), dtype=np.float64)
    for k in range(2 * search + 1):
        diff = strip[:, :, k : k + width] - patch
        diff -= offset[:, k, None, None]
        np.abs(diff, out=diff)
        cost[:, k] = diff.sum(axis=(1, 2))
    best = np.argmin(cost, axis=1)
    interior = (best > 0) & (best < 2 * search)
    b = np.clip(best, 1, 2 * search - 1)
    r = np.arange(idx.size)
    c1, c2, c3 = cost[r, b - 1], cost[r, b], cost[r, b + 1]
    if opt.subpixel_fit == "parabola":
        denom = 2.0 * (c1 + c3 - 2.0 * c2)
    else:  # equiangular: two lines of equal and opposite slope through the three costs (SAD's V shape)
        denom = 2.0 * (np.maximum(c1, c3) - c2)
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(denom > 0.0, (c1 - c3) / denom, np.nan)
    ok = interior & (np.abs(delta) <= 1.0)
    centre[idx] = np.where(ok, tgt_u0[idx] + (best - search) + delta, np.nan)
    best_cost[idx] = np.where(ok, cost[r, best], np.nan)
    return centre, best_cost


def _row_candidates(
    left: Features, right: Features, options: StereoMatchConfig, scale_factor: float, max_disparity: float
) -> tuple[IntArray, IntArray]:
    """All (left, right) pairs that satisfy the row, octave and disparity constraints."""
    s_r = scale_factor ** right.octave.astype(np.float64)
    order = np.argsort(right.uv[:, 1], kind="stable")
    v_sorted = right.uv[order, 1]
    tol_max = options.row_tolerance_px * float(s_r.max())
    lo = np.searchsorted(v_sorted, left.uv[:, 1] - tol_max, side="left")
    hi = np.searchsorted(v_sorted, left.uv[:, 1] + tol_max, side="right")
    counts = hi - lo
    li = np.repeat(np.arange(len(left), dtype=np.int64), counts)
    offsets = np.arange(int(counts.sum())) - np.repeat(np.cumsum(counts) - counts, counts)
    ri = order[np.repeat(lo, counts) + offsets].astype(np.int64)
    dv = np.abs(left.uv[li, 1] - right.uv[ri, 1])
    disparity = left.uv[li, 0] - right.uv[ri, 0]
    keep = (
        (dv <= options.row_tolerance_px * s_r[ri])
        & (np.abs(left.octave[li] - right.octave[ri]) <= options.octave_window)
        & (disparity >= options.min_disparity_px)
        & (disparity <= max_disparity)
    )
    return li[keep], ri[keep]


def _pair_distances(a: NDArray, b: NDArray, ia: IntArray, ib: IntArray) -> FloatArray:
    """Descriptor distance of each candidate pair: Hamming for binary (ORB) descriptors, L2 for float (SIFT)."""
    if a.dtype == np.uint8:
        x = np.bitwise_xor(a[ia], b[ib])
        return np.bitwise_count(x).sum(axis=1, dtype=np.int64).astype(np.float64)
    return np.linalg.norm(a[ia].astype(np.float64) - b[ib].astype(np.float64), axis=1)


def _best_per_left(
    n_left: int, li: IntArray, ri: IntArray, dist: FloatArray, ratio: float
) -> tuple[IntArray, FloatArray]:
    """Best right candidate per left keypoint (-1 if none) passing the ratio test; its distance."""
    best_r = np.full(n_left, -1, np.int64)
    best_d = np.full(n_left, np.inf)
    if li.size == 0:
        return best_r, best_d
    order = np.lexsort((ri, dist, li))  # by left, then distance (ties: lower right index)
    li_s, ri_s, d_s = li[order], ri[order], dist[order]
    first = np.ones(li_s.size, bool)
    first[1:] = li_s[1:] != li_s[:-1]
    pos = np.flatnonzero(first)
    has_second = np.zeros(pos.size, bool)
    nxt = pos + 1
    has_second[nxt < li_s.size] = ~first[nxt[nxt < li_s.size]]
    second = np.full(pos.size, np.inf)
    second[has_second] = d_s[nxt[has_second]]
    ok = ~has_second | (d_s[pos] < ratio * second) if ratio < 1.0 else np.ones(pos.size, bool)
    best_r[li_s[pos[ok]]] = ri_s[pos[ok]]
    best_d[li_s[pos[ok]]] = d_s[pos[ok]]
    return best_r, best_d


def match_stereo(
    left_image: NDArray,
    right_image: NDArray,
    left: Features,
    right: Features,
    fu: float,
    baseline: float,
    options: StereoMatchConfig | None = None,
    *,
    scale_factor: float,
) -> StereoMatches:
    """Sparse stereo matching of left keypoints on a rectified pair (ORB-SLAM2 ComputeStereoMatches):
    row candidates (|dv| <= tolerance x octave scale, octave +-1, 0 <= disparity <= max), best
    descriptor distance (Hamming, or L2 for SIFT) with a ratio test and a mutual check, SAD block matching along the row at the
    keypoint's octave with a parabola (or equiangular) fit for sub-pixel disparity, then SAD-median
    outlier rejection and a left-right round trip. depth = fu baseline / disparity (notes 7.3, rays of a rectified pair).
    ``scale_factor`` is the detector's pyramid scale (``DetectorConfig.orb_scale_factor``): the octave of a
    keypoint says at which level its row tolerance and SAD search apply."""
    opt = options or StereoMatchConfig()
    if not (math.isfinite(scale_factor) and scale_factor >= 1.0):
        raise StereoError(f"match_stereo: scale_factor must be >= 1, got {scale_factor}")
    L, R = _rectified_pair(left_image, right_image, fu, baseline, "match_stereo")
    if left.binary != right.binary or left.descriptors.shape[1] != right.descriptors.shape[1]:
        raise StereoError(
            f"match_stereo needs the same descriptors on both sides, got {left.descriptors.shape[1]} "
            f"{'binary' if left.binary else 'float'} and {right.descriptors.shape[1]} "
            f"{'binary' if right.binary else 'float'} columns"
        )
    n = len(left)
    right_index = np.full(n, -1, np.int64)
    nan = np.full(n, np.nan)
    if n == 0 or len(right) == 0:
        return StereoMatches(right_index, nan, nan.copy(), nan.copy(), nan.copy())
    max_disp = fu if opt.max_disparity_px is None else float(opt.max_disparity_px)
    li, ri = _row_candidates(left, right, opt, scale_factor, max_disp)
    dist = _pair_distances(left.descriptors, right.descriptors, li, ri)
    # A float (SIFT, L2 on descriptors of norm 512) bound is 4x the Hamming one, as the tracker's.
    close = dist <= opt.max_descriptor_distance * (1.0 if left.binary else FLOAT_DISTANCE_FACTOR)
    best_r, best_d = _best_per_left(n, li[close], ri[close], dist[close], opt.ratio)
    if opt.mutual:
        cand = np.flatnonzero(best_r >= 0)
        # For each right keypoint keep the left keypoint with the smallest distance (ties: lowest index).
        order = np.lexsort((cand, best_d[cand], best_r[cand]))
        c_sorted = cand[order]
        r_sorted = best_r[c_sorted]
        first = np.ones(c_sorted.size, bool)
        first[1:] = r_sorted[1:] != r_sorted[:-1]
        drop = c_sorted[~first]
        best_r[drop] = -1

    levels = int(max(left.octave.max(initial=0), right.octave.max(initial=0))) + 1
    pyr_l = image_pyramid(L, levels, scale_factor)
    pyr_r = image_pyramid(R, levels, scale_factor)
    u_right = np.full(n, np.nan)
    sad = np.full(n, np.nan)
    matched = np.flatnonzero(best_r >= 0)
    for octave in np.unique(left.octave[matched]):
        sel = matched[left.octave[matched] == octave]
        s = scale_factor ** float(octave)
        ul = np.rint(_to_level(left.uv[sel, 0], s)).astype(np.int64)
        vl = np.rint(_to_level(left.uv[sel, 1], s)).astype(np.int64)
        ur0 = np.rint(_to_level(right.uv[best_r[sel], 0], s)).astype(np.int64)
        centre_r, cost = _sad_search(pyr_l[octave], pyr_r[octave], ul, vl, ur0, opt)
        # The left patch is centred at the rounded level pixel ul: its disparity applies to the keypoint
        # (locally constant disparity), u_right = u_left - s (ul - centre_r).
        disp = s * (ul - centre_r)
        u_right[sel] = left.uv[sel, 0] - disp
        sad[sel] = cost
    disparity = left.uv[:, 0] - u_right
    good = np.isfinite(disparity) & (disparity > opt.min_disparity_px) & (disparity <= max_disp)
    if opt.sad_outlier_factor > 0.0 and good.any():
        threshold = opt.sad_outlier_factor * float(np.median(sad[good]))
        good &= sad < max(threshold, 1e-9)
    if opt.left_right_check_px > 0.0 and good.any():
        idx = np.flatnonzero(good)
        back = left_right_check(
            L,
            R,
            left.uv[idx],
            u_right[idx],
            left.octave[idx],
            opt,
            scale_factor=scale_factor,
            pyramids=(pyr_l, pyr_r),
        )
        good[idx[~back]] = False
    right_index = np.where(good, best_r, -1)
    u_right = np.where(good, u_right, np.nan)
    disparity = np.where(good, disparity, np.nan)
    sad = np.where(good, sad, np.nan)
    return StereoMatches(right_index, u_right, disparity, fu * baseline / disparity, sad)


def left_right_check(
    left_image: NDArray,
    right_image: NDArray,
    uv_left: ArrayLike,
    u_right: ArrayLike,
    octave: ArrayLike,
    options: StereoMatchConfig | None = None,
    *,
    scale_factor: float,
    pyramids: tuple[list[U8], list[U8]] | None = None,
) -> BoolArray:
    """Left-right consistency without a dense disparity map: block-match the right patch at
    (u_right, v) back along the row of the left image (same SAD + parabola as the forward search) and
    accept where it lands within ``options.left_right_check_px`` of where the forward disparity puts it."""
    opt = options or StereoMatchConfig()
    uv = np.asarray(uv_left, np.float64).reshape(-1, 2)
    ur = np.asarray(u_right, np.float64).reshape(-1)
    octv = np.asarray(octave, np.int64).reshape(-1)
    if not (uv.shape[0] == ur.shape[0] == octv.shape[0]):
        raise StereoError(
            f"left_right_check: {uv.shape[0]} pixels, {ur.shape[0]} u_right, {octv.shape[0]} octaves"
        )
    if pyramids is None:
        L, R = _grey(left_image, "left"), _grey(right_image, "right")
        levels = int(octv.max(initial=0)) + 1
        pyramids = (image_pyramid(L, levels, scale_factor), image_pyramid(R, levels, scale_factor))
    pyr_l, pyr_r = pyramids
    # The round trip only has to land within a pixel or so of its target: +-2 px of search suffice.
    back = opt.model_copy(update={"sad_search": 2})
    ok = np.zeros(uv.shape[0], bool)
    finite = np.isfinite(ur) & np.all(np.isfinite(uv), axis=1)
    for o in np.unique(octv[finite]):
        sel = np.flatnonzero(finite & (octv == o))
        s = scale_factor ** float(o)
        ur_l = _to_level(ur[sel], s)
        ul_l = _to_level(uv[sel, 0], s)
        cr = np.rint(ur_l).astype(np.int64)
        v = np.rint(_to_level(uv[sel, 1], s)).astype(np.int64)
        expected = cr + (ul_l - ur_l)  # where the right patch centre should land in the left image
        found, _cost = _sad_search(pyr_r[o], pyr_l[o], cr, v, np.rint(expected).astype(np.int64), back)
        ok[sel] = np.abs(found - expected) * s <= opt.left_right_check_px
    return np.asarray(ok, dtype=np.bool_)


# --- KLT along the rows --------------------------------------------------------------------------------


def match_stereo_klt(
    left_image: NDArray,
    right_image: NDArray,
    uv_left: ArrayLike,
    fu: float,
    baseline: float,
    options: StereoKltConfig | None = None,
) -> StereoMatches:
    """Sparse stereo on a rectified pair by pyramidal Lucas-Kanade from each left keypoint into the right
    image (as VINS-Fusion does), with a forward-backward check, the row constraint of a rectified pair and
    the disparity range; depth = fu baseline / disparity (notes 7.3). No right keypoints are detected:
    ``right_index`` is -1 everywhere and ``sad`` NaN; ``valid`` marks the matched keypoints.

    Against :func:`match_stereo` (ORB-SLAM's descriptor + SAD search) it saves the right image's detection
    and description; the choice between them is a configuration (``StereoConfig.matcher``)."""
    opt = options or StereoKltConfig()
    L, R = _rectified_pair(left_image, right_image, fu, baseline, "match_stereo_klt")
    uv = np.asarray(uv_left, dtype=np.float64).reshape(-1, 2)
    n = uv.shape[0]
    nan = np.full(n, np.nan)
    if n == 0:
        return StereoMatches(np.full(0, -1, np.int64), nan, nan.copy(), nan.copy(), nan.copy())
    uv_r, ok = track_klt(
        L, R, uv, None, window=opt.window_px, levels=opt.levels, fb_threshold=opt.fb_threshold_px
    )
    max_disp = fu if opt.max_disparity_px is None else float(opt.max_disparity_px)
    disparity = uv[:, 0] - uv_r[:, 0]
    good = (
        ok
        & (np.abs(uv_r[:, 1] - uv[:, 1]) <= opt.row_tolerance_px)
        & (disparity > opt.min_disparity_px)
        & (disparity <= max_disp)
    )
    u_right = np.where(good, uv_r[:, 0], np.nan)
    disparity = np.where(good, disparity, np.nan)
    return StereoMatches(np.full(n, -1, np.int64), u_right, disparity, fu * baseline / disparity, nan.copy())
