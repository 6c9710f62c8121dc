"""Harris detector (notes 7.1.1-7.1.2, errata 6-7) against eigenvalues, OpenCV and closed-form scenes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slam_service.frontend.harris import (
    HarrisError,
    gaussian_gradient,
    harris_corners,
    harris_response,
    harris_response_from_tensor,
    multiscale_harris_corners,
    multiscale_harris_response,
    structure_tensor,
)


def _squares_image(h: int = 120, w: int = 160, blur: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """White rectangles on black; returns the image and the exact corner positions (pixel-centre coords)."""
    img = np.zeros((h, w), np.float32)
    corners = []
    for r0, c0, r1, c1 in [(20, 30, 50, 70), (70, 90, 100, 140)]:
        img[r0:r1, c0:c1] = 1.0
        # a step between pixel r-1 and r sits at r - 0.5 in pixel-centre coordinates
        for r in (r0 - 0.5, r1 - 0.5):
            for c in (c0 - 0.5, c1 - 0.5):
                corners.append((c, r))
    img = cv2.GaussianBlur(img, (0, 0), blur)
    return (img * 255).astype(np.uint8), np.array(corners)


def test_response_equals_eigenvalue_form() -> None:
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((40, 50)) * 255).astype(np.uint8), (0, 0), 1.2)
    mxx, mxy, myy = structure_tensor(img, 1.0, 2.0)
    R = harris_response_from_tensor(mxx, mxy, myy, k=0.05)
    M = np.stack([np.stack([mxx, mxy], -1), np.stack([mxy, myy], -1)], -2).astype(np.float64)
    lam = np.linalg.eigvalsh(M)
    R_eig = lam[..., 0] * lam[..., 1] - 0.05 * (lam[..., 0] + lam[..., 1]) ** 2
    np.testing.assert_allclose(R, R_eig, rtol=1e-4, atol=1e-6 * np.abs(R_eig).max())


@pytest.mark.parametrize("sigma_d", [0.7, 1.0, 1.96, 3.2])
def test_the_gaussian_gradient_of_closed_forms(sigma_d: float) -> None:
    # f = x: fx = 1, fy = 0; f = x^2 + 3 y: the blur adds sigma^2 to x^2 and keeps y, the central
    # difference of x^2 is exactly 2x: fx = 2x, fy = 3 (away from the reflected borders)
    x = np.arange(40, dtype=np.float32)
    ramp = np.tile(x, (30, 1))
    quad = np.tile(x * x, (30, 1)) + 3.0 * np.arange(30, dtype=np.float32)[:, None]
    inner = (slice(12, -12), slice(16, -16))
    gx, gy = gaussian_gradient(ramp, sigma_d)
    np.testing.assert_allclose(gx[inner], 1.0, atol=1e-4)
    np.testing.assert_allclose(gy[inner], 0.0, atol=1e-4)
    qx, qy = gaussian_gradient(quad, sigma_d)
    np.testing.assert_allclose(qx[inner], np.broadcast_to(2 * x, quad.shape)[inner], atol=2e-3)  # float32
    np.testing.assert_allclose(qy[inner], 3.0, atol=2e-3)


def test_tensor_lower_right_is_fy_squared() -> None:
    # errata 6: a pure vertical gradient (f depends on y only) has Mxx = 0 and Myy > 0
    img = np.tile(np.linspace(0, 255, 40, dtype=np.float32)[:, None], (1, 30)).astype(np.uint8)
    mxx, mxy, myy = structure_tensor(img, 1.0, 1.5)
    inner = (slice(5, -5), slice(5, -5))
    assert np.abs(mxx[inner]).max() < 1e-9
    assert np.abs(mxy[inner]).max() < 1e-9
    assert myy[inner].min() > 0


def test_corners_of_rectangles_found_subpixel() -> None:
    img, truth = _squares_image()
    c = harris_corners(img, sigma_d=1.0, sigma_i=2.0, relative_threshold=0.05)
    assert len(c) >= len(truth)
    d = np.linalg.norm(c.uv[:, None, :] - truth[None, :, :], axis=-1)
    # every true corner has a detection within 2.5 px: the Harris peak of a blurred L-corner sits inside
    # the corner along its bisector (about 1.6 px per axis at sigma_i = 2, blur 1), the same for all eight
    nearest = d.min(axis=0)
    assert nearest.max() < 2.5
    assert nearest.max() - nearest.min() < 1e-3
    # the strongest len(truth) detections are all true corners
    assert d[: len(truth)].min(axis=1).max() < 2.5


def test_agrees_with_opencv_corner_harris_locations() -> None:
    rng = np.random.default_rng(7)
    img = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (0, 0), 2.0)
    ours = harris_corners(img, sigma_d=1.0, sigma_i=1.0, relative_threshold=0.05, max_corners=40)
    R_cv = cv2.cornerHarris(img.astype(np.float32), 3, 3, 0.04)
    # OpenCV's strongest local maxima
    dil = cv2.dilate(R_cv, np.ones((7, 7), np.uint8))
    mask = (R_cv >= dil) & (R_cv > 0.05 * R_cv.max())
    mask[:8], mask[-8:], mask[:, :8], mask[:, -8:] = False, False, False, False
    rows, cols = np.nonzero(mask)
    order = np.argsort(-R_cv[rows, cols])[:40]
    cv_uv = np.stack([cols[order], rows[order]], -1).astype(float)
    d = np.linalg.norm(ours.uv[:, None] - cv_uv[None], axis=-1).min(axis=1)
    # different windows (Gaussian vs 3x3 box) and derivative filters: most strong corners coincide
    assert np.mean(d < 2.0) > 0.7


def test_rotation_by_90_degrees_is_equivariant() -> None:
    img, _ = _squares_image()
    R = harris_response(img)
    R_rot = harris_response(np.ascontiguousarray(np.rot90(img)))
    np.testing.assert_allclose(np.rot90(R), R_rot, rtol=1e-4, atol=1e-7 * np.abs(R).max())


def test_scale_normalisation_makes_responses_comparable_across_scales() -> None:
    # errata 7: with M multiplied by s_D^2, the response of an image at scale s equals the response of
    # the image magnified by 2 at scale 2 s (at corresponding pixels); without it they differ by 2^4.
    rng = np.random.default_rng(3)
    small = cv2.GaussianBlur((rng.random((60, 80)) * 255).astype(np.float32), (0, 0), 2.0)
    big = cv2.resize(small, (160, 120), interpolation=cv2.INTER_CUBIC)
    r_small = multiscale_harris_response(small, sigma_d=1.5, gamma=1.4)
    r_big = multiscale_harris_response(big, sigma_d=3.0, gamma=1.4)
    rows, cols = np.mgrid[10:50:3, 10:70:3]
    a = r_small[rows, cols]
    b = r_big[2 * rows + 1, 2 * cols + 1]  # pixel centre (c, r) of small is (2c + 0.5, 2r + 0.5) of big
    b = 0.25 * (b + r_big[2 * rows, 2 * cols] + r_big[2 * rows + 1, 2 * cols] + r_big[2 * rows, 2 * cols + 1])
    ratio = np.median(b / np.where(np.abs(a) > 1e-12, a, np.nan))
    assert 0.7 < ratio < 1.4
    corr = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    assert corr > 0.9


def test_multiscale_scale_follows_image_scale() -> None:
    # a corner at image scale 2 should be selected at about twice the differentiation scale
    big, _ = _squares_image(240, 320, blur=4.0)
    small = cv2.resize(big, (160, 120), interpolation=cv2.INTER_AREA)
    kw = dict(sigma_0=1.0, scale_step=2**0.5, num_scales=6, relative_threshold=0.05, max_corners=8)
    s_big = np.median(multiscale_harris_corners(big, **kw).scale)
    s_small = np.median(multiscale_harris_corners(small, **kw).scale)
    assert 1.4 <= s_big / s_small <= 2.9


def test_bad_input_is_named() -> None:
    with pytest.raises(HarrisError, match="shape"):
        harris_response(np.zeros((4, 4, 2), np.uint8))
    with pytest.raises(HarrisError, match="k must be"):
        harris_response(np.zeros((10, 10), np.uint8), k=0.5)
    with pytest.raises(HarrisError, match="sigma"):
        harris_response(np.zeros((10, 10), np.uint8), sigma_d=0)
