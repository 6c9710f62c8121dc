"""Sparse stereo matching of a rectified pair (``frontend/rectification.py``) along epipolar rows with
sub-pixel disparity, as ORB-SLAM's ``Frame::ComputeStereoMatches`` (notes 7.3 for the depth of a matched
point), and KLT along the rows; the matchers' parameters are ``config.StereoConfig``.

A point at depth z has disparity d = u_left - u_right = fu b / z > 0 (the rectified right camera sits at
+baseline along x). Pixels use the pixel-centre convention of OpenCV throughout, pyramid levels
included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.config import StereoKltConfig, StereoMatchConfig
from slam_service.frontend.features import FLOAT_DISTANCE_FACTOR, Features
from slam_service.frontend.matching import track_klt
from slam_service.frontend.rectification import StereoError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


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
