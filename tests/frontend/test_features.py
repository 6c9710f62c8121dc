"""Feature detectors: coverage, determinism, and repeatability under a known homography (OpenCV oracle)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slam_service.config import DetectorConfig
from slam_service.frontend.features import (
    FeatureDetector,
    FeatureError,
    _sift_levels,
    bucket,
    intensity_centroid_angle,
)

DETECTORS = ["orb", "sift", "harris", "harris-multiscale"]


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for octave in range(1, 5):
        s = 2**octave
        noise = rng.random((h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)[:h, :w] / octave
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def _rotate(img: np.ndarray, deg: float) -> tuple[np.ndarray, np.ndarray]:
    h, w = img.shape
    A = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), deg, 1.0)
    return cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT), A


@pytest.mark.parametrize("name", DETECTORS)
def test_detects_bucketed_and_deterministic(name: str) -> None:
    img = _texture(480, 640)
    det = FeatureDetector(DetectorConfig(name=name, max_features=300))
    f1 = det.detect(img)
    f2 = FeatureDetector(DetectorConfig(name=name, max_features=300)).detect(img)
    assert 100 <= len(f1) <= 300
    np.testing.assert_array_equal(f1.uv, f2.uv)
    np.testing.assert_array_equal(f1.descriptors, f2.descriptors)
    assert f1.descriptors.shape == (len(f1), 128 if name == "sift" else 32)
    # coverage: at least 80 % of the 8x6 grid cells hold a feature
    cells = {(int(u * 8 / 640), int(v * 6 / 480)) for u, v in f1.uv}
    assert len(cells) >= 0.8 * 48


@pytest.mark.parametrize("name", DETECTORS)
def test_matches_survive_rotation(name: str) -> None:
    img = _texture(seed=2)
    rot, A = _rotate(img, 20.0)
    det = FeatureDetector(DetectorConfig(name=name, max_features=500))
    fa, fb = det.detect(img), det.detect(rot)
    norm = cv2.NORM_HAMMING if fa.binary else cv2.NORM_L2
    matches = cv2.BFMatcher(norm, crossCheck=True).match(fa.descriptors, fb.descriptors)
    ia = np.array([m.queryIdx for m in matches])
    ib = np.array([m.trainIdx for m in matches])
    pred = fa.uv[ia] @ A[:, :2].T + A[:, 2]
    err = np.linalg.norm(pred - fb.uv[ib], axis=1)
    correct = int((err < 3.0).sum())
    # rotation invariance: a healthy number of matches land where the known rotation puts them
    assert correct >= 40, f"{name}: only {correct} correct matches of {len(matches)}"


def test_bucket_round_robin_over_cells() -> None:
    rng = np.random.default_rng(0)
    # 1000 strong points crowded in one corner cell, 40 weak ones spread out
    crowd = rng.uniform(0, 20, (1000, 2))
    spread = rng.uniform(0, 320, (40, 2)) * [1, 0.75]
    uv = np.vstack([crowd, spread])
    resp = np.concatenate([np.full(1000, 10.0), np.full(40, 1.0)])
    keep = bucket(uv, resp, 320, 240, 8, 6, 100)
    assert len(keep) == 100
    assert set(range(1000, 1040)) <= set(keep.tolist())  # every spread point kept before the crowd


def test_intensity_centroid_angle_equals_the_sum_over_the_disc() -> None:
    """The oracle: the moments summed pixel by pixel over the disc (edge pixels repeated beyond the
    border), for points inside, at and beyond the border."""
    rng = np.random.default_rng(12)
    img = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    uv = rng.uniform([-20.0, -20.0], [180.0, 140.0], (400, 2))
    r = 15
    dy, dx = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    disc = dx * dx + dy * dy <= r * r
    dx, dy = dx[disc], dy[disc]
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64)[:, None] + dx[None], 0, 159)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64)[:, None] + dy[None], 0, 119)
    vals = img[v, u].astype(np.float64)
    expected = np.degrees(np.arctan2(vals @ dy, vals @ dx)) % 360.0
    got = intensity_centroid_angle(img, uv, radius=r)
    np.testing.assert_allclose((got - expected + 180.0) % 360.0 - 180.0, 0.0, atol=1e-9)


def test_intensity_centroid_angle_of_a_ramp() -> None:
    # brightness increasing to the right: centroid to the right, angle 0; downwards: 90 deg
    ramp = np.tile(np.arange(64, dtype=np.uint8) * 4, (64, 1))
    a = intensity_centroid_angle(ramp, np.array([[32.0, 32.0]]))
    assert abs(((a[0] + 180) % 360) - 180) < 1.0
    a = intensity_centroid_angle(np.ascontiguousarray(ramp.T), np.array([[32.0, 32.0]]))
    assert abs(a[0] - 90.0) < 1.0


def test_bad_config_and_image() -> None:
    with pytest.raises(ValueError, match="max_features"):
        FeatureDetector(DetectorConfig(max_features=0))
    with pytest.raises(FeatureError, match="uint8"):
        FeatureDetector().detect(np.zeros((50, 50), np.float32))


def _unpack_sift_octave(packed: int) -> int:
    """OpenCV's own unpackOctave (sift.dispatch.cpp), spelled out: the low byte as a signed octave."""
    octave = packed & 255
    return octave if octave < 128 else (-128 | octave)


def test_sift_octaves_become_pyramid_levels() -> None:
    img = _texture(480, 640, seed=7)
    kps = cv2.SIFT.create(nfeatures=4000).detect(img, None)  # the detector asks SIFT for 2 x max_features
    feats = FeatureDetector(DetectorConfig(name="sift", max_features=2000)).detect(img)
    octaves = {_unpack_sift_octave(k.octave) for k in kps}
    assert -1 in octaves and 0 in octaves  # the upsampled octave (low byte 255) occurs
    by_uv = {(round(k.pt[0], 3), round(k.pt[1], 3)): _unpack_sift_octave(k.octave) for k in kps}
    per_octave = np.log(2.0) / np.log(1.2)  # levels of the 1.2 pyramid per octave
    for (u, v), level in zip(feats.uv.tolist(), feats.octave.tolist(), strict=True):
        o = by_uv[(round(u, 3), round(v, 3))]
        assert level == round(max(o, 0) * per_octave)  # -1 (finer than the image) is level 0
    assert 0 <= feats.octave.min() and feats.octave.max() <= 8 * per_octave


def test_sift_level_of_each_packed_octave() -> None:
    # packed = octave + (layer << 8) + (round((xi + 0.5) * 255) << 16), as OpenCV's SIFT writes it
    octaves = np.array([-1, 0, 1, 2, 3], np.int64)
    packed = (octaves & 0xFF) + (2 << 8) + (77 << 16)
    assert [_unpack_sift_octave(int(p)) for p in packed] == octaves.tolist()
    levels = _sift_levels(packed, 1.2)
    assert levels.tolist() == [0, 0, round(np.log(2) / np.log(1.2)), round(2 * np.log(2) / np.log(1.2)), 11]
    assert 1.2 ** levels[2] == pytest.approx(2.0, rel=0.05)  # level 4 of the 1.2 pyramid ~ one octave
