"""Harris corners, single- and multi-scale: ours (notes 7.1.1 and 7.1.2, errata 6 and 7).

The structure tensor of an image f at a pixel is

    M = sum_w w(x, y) [[fx^2, fx fy], [fx fy, fy^2]]        (errata 6: the lower right is fy^2)

with a Gaussian window w of integration scale ``sigma_i``; the corner response is

    R = det(M) - k trace(M)^2 = l1 l2 - k (l1 + l2)^2,       k in [0.04, 0.06].

Multi-scale (errata 7): derivatives at the differentiation scale ``s_D`` (Gaussian derivatives), the
window at the integration scale ``s_I = gamma * s_D``, and M multiplied by ``s_D^2`` so that responses
compare across scales; each corner is kept at the scale of its largest response.

OpenCV does the convolutions (they release the GIL and are fast); the method (tensor, response,
non-maximum suppression, scale selection) is ours and is tested against ``cv2.cornerHarris``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

FloatImage = NDArray[np.float64] | NDArray[np.float32]
_BORDER = cv2.BORDER_REFLECT_101


class HarrisError(ValueError):
    """Invalid input to the Harris detector (image shape/type, parameters)."""


@dataclass(frozen=True)
class Corners:
    """Detected corners: pixel positions (N, 2) as (u, v), responses (N,), scales (N,) (sigma_D)."""

    uv: NDArray[np.float64]
    response: NDArray[np.float64]
    scale: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.uv.shape[0])


def _as_float_image(image: NDArray) -> NDArray[np.float32]:
    if image.ndim == 3:
        if image.shape[2] != 3:
            raise HarrisError(f"image must be grey (H, W) or BGR (H, W, 3); got shape {image.shape}")
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or min(image.shape) < 3:
        raise HarrisError(f"image must be 2-D and at least 3x3; got shape {image.shape}")
    out = image.astype(np.float32)
    if image.dtype == np.uint8:
        out *= 1.0 / 255.0
    return out


def structure_tensor(
    image: NDArray, sigma_d: float = 1.0, sigma_i: float = 2.0
) -> tuple[NDArray, NDArray, NDArray]:
    """Entries (Mxx, Mxy, Myy) of the Gaussian-windowed structure tensor (notes 7.1.1 step 2)."""
    if sigma_d <= 0 or sigma_i <= 0:
        raise HarrisError(f"sigma_d and sigma_i must be > 0; got {sigma_d}, {sigma_i}")
    f = _as_float_image(image)
    fx, fy = gaussian_gradient(f, sigma_d)
    # the three products as the channels of one image: one window pass instead of three
    m = cv2.GaussianBlur(cv2.merge([fx * fx, fx * fy, fy * fy]), (0, 0), sigma_i, borderType=_BORDER)
    return m[..., 0], m[..., 1], m[..., 2]


def gaussian_gradient(f: NDArray[np.float32], sigma_d: float) -> tuple[NDArray, NDArray]:
    """(fx, fy): the image smoothed by a Gaussian of ``sigma_d``, then central differences (Scharr would
    bias the scale); the smoothing kernel spans +-4 sigma (OpenCV's for float images). Faster
    than one separable derivative-of-Gaussian filter per axis (``cv2.sepFilter2D``), which is generic
    where GaussianBlur is vectorised."""
    smooth = cv2.GaussianBlur(f, (0, 0), sigma_d, borderType=_BORDER)
    fx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=_BORDER)
    fy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=1, scale=0.5, borderType=_BORDER)
    return fx, fy


def harris_response_from_tensor(
    mxx: NDArray, mxy: NDArray, myy: NDArray, k: float = 0.04
) -> NDArray[np.float32]:
    """R = det(M) - k trace(M)^2 (notes 7.1.1 step 4; errata 6)."""
    if not 0.0 < k < 0.25:
        raise HarrisError(f"k must be in (0, 0.25); got {k}")
    trace = mxx + myy
    return (mxx * myy - mxy * mxy - k * trace * trace).astype(np.float32)


def harris_response(image: NDArray, sigma_d: float = 1.0, sigma_i: float = 2.0, k: float = 0.04) -> NDArray:
    """Harris response image for a Gaussian window (single scale)."""
    return harris_response_from_tensor(*structure_tensor(image, sigma_d, sigma_i), k=k)


def multiscale_harris_response(
    image: NDArray, sigma_d: float, gamma: float = 1.4, k: float = 0.04
) -> NDArray[np.float32]:
    """Scale-normalised response at one scale: R of s_D^2 M with s_I = gamma s_D (errata 7)."""
    mxx, mxy, myy = structure_tensor(image, sigma_d, gamma * sigma_d)
    norm = np.float32(sigma_d * sigma_d)
    return harris_response_from_tensor(norm * mxx, norm * mxy, norm * myy, k)


def non_maximum_suppression(
    response: NDArray, radius: int = 3, threshold: float = 0.0, border: int = 8
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Rows and columns of the strict local maxima of ``response`` over a (2r+1)^2 window above
    ``threshold``, at least ``border`` pixels away from the image edge (notes 7.1.1 step 5)."""
    if radius < 1:
        raise HarrisError(f"NMS radius must be >= 1; got {radius}")
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    dilated = cv2.dilate(response, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=-np.inf)
    mask = (response >= dilated) & (response > threshold)
    if border > 0:
        mask[:border, :] = False
        mask[-border:, :] = False
        mask[:, :border] = False
        mask[:, -border:] = False
    rows, cols = np.nonzero(mask)
    return rows.astype(np.int64), cols.astype(np.int64)


def _subpixel(response: NDArray, rows: NDArray, cols: NDArray) -> NDArray[np.float64]:
    """Refine maxima by fitting a parabola along u and v separately (cheap, sub-pixel)."""
    h, w = response.shape
    r = np.clip(rows, 1, h - 2)
    c = np.clip(cols, 1, w - 2)
    R = response.astype(np.float64)
    c0 = R[r, c]
    du_den = R[r, c - 1] - 2 * c0 + R[r, c + 1]
    dv_den = R[r - 1, c] - 2 * c0 + R[r + 1, c]
    with np.errstate(divide="ignore", invalid="ignore"):
        du = np.where(du_den < 0, 0.5 * (R[r, c - 1] - R[r, c + 1]) / du_den, 0.0)
        dv = np.where(dv_den < 0, 0.5 * (R[r - 1, c] - R[r + 1, c]) / dv_den, 0.0)
    du = np.clip(du, -0.5, 0.5)
    dv = np.clip(dv, -0.5, 0.5)
    return np.stack([c + du, r + dv], axis=-1)


def harris_corners(
    image: NDArray,
    sigma_d: float = 1.0,
    sigma_i: float = 2.0,
    k: float = 0.04,
    nms_radius: int = 3,
    relative_threshold: float = 0.01,
    max_corners: int | None = None,
    border: int = 8,
) -> Corners:
    """Harris corners at one scale: response, threshold at ``relative_threshold * max(R)``, NMS."""
    R = harris_response(image, sigma_d, sigma_i, k)
    rmax = float(R.max())
    if rmax <= 0.0:
        return Corners(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    rows, cols = non_maximum_suppression(R, nms_radius, relative_threshold * rmax, border)
    resp = R[rows, cols].astype(np.float64)
    order = np.argsort(-resp, kind="stable")
    if max_corners is not None:
        order = order[:max_corners]
    rows, cols, resp = rows[order], cols[order], resp[order]
    uv = _subpixel(R, rows, cols)
    return Corners(uv, resp, np.full(len(resp), float(sigma_d)))


def multiscale_harris_corners(
    image: NDArray,
    sigma_0: float = 1.0,
    scale_step: float = 1.4,
    num_scales: int = 4,
    gamma: float = 1.4,
    k: float = 0.04,
    nms_radius: int = 3,
    relative_threshold: float = 0.01,
    max_corners: int | None = None,
    border: int = 8,
) -> Corners:
    """Scale-normalised multi-scale Harris (errata 7): s_D = sigma_0 * scale_step^n, s_I = gamma s_D,
    response of s_D^2 M (so s_D^4 on R); a corner is a spatial maximum at its scale whose response is also
    the largest over the neighbouring scales at that pixel."""
    if num_scales < 1 or scale_step <= 1.0:
        raise HarrisError(f"need num_scales >= 1 and scale_step > 1; got {num_scales}, {scale_step}")
    f = _as_float_image(image)
    sigmas = [sigma_0 * scale_step**n for n in range(num_scales)]
    responses = [multiscale_harris_response(f, s_d, gamma, k) for s_d in sigmas]
    stack = np.stack(responses)  # (S, H, W)
    best_scale = np.argmax(stack, axis=0)
    rmax = float(stack.max())
    if rmax <= 0.0:
        return Corners(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    all_uv, all_r, all_s = [], [], []
    for n, (s_d, R) in enumerate(zip(sigmas, responses, strict=True)):
        radius = max(nms_radius, round(nms_radius * s_d / sigma_0))
        rows, cols = non_maximum_suppression(R, radius, relative_threshold * rmax, max(border, radius))
        keep = best_scale[rows, cols] == n  # the scale of its largest response
        rows, cols = rows[keep], cols[keep]
        all_uv.append(_subpixel(R, rows, cols))
        all_r.append(R[rows, cols].astype(np.float64))
        all_s.append(np.full(len(rows), s_d))
    uv = np.concatenate(all_uv)
    resp = np.concatenate(all_r)
    scale = np.concatenate(all_s)
    order = np.argsort(-resp, kind="stable")
    if max_corners is not None:
        order = order[:max_corners]
    return Corners(uv[order], resp[order], scale[order])
