"""Umeyama SE(3) / Sim(3) alignment against closed forms (known transforms) and evo's
``geometry.umeyama_alignment``; degenerate inputs raise."""

from __future__ import annotations

import numpy as np
import pytest
from evo.core import geometry as evo_geometry
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.eval.alignment import Alignment, AlignmentError, align, apply_alignment, umeyama
from slam_service.messages import Trajectory

SETTINGS = settings(max_examples=200, deadline=None)
seeds = st.integers(0, 2**32 - 1)


def _traj(points: np.ndarray, seed: int) -> Trajectory:
    n = points.shape[0]
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.random(n, random_state=np.random.default_rng(seed)).as_matrix()
    T[:, :3, 3] = points
    T[:, 3, 3] = 1.0
    return Trajectory(t_ns=np.arange(n) * 10**8, poses=T)


@SETTINGS
@given(seed=seeds, n=st.integers(3, 60), with_scale=st.booleans())
def test_recovers_a_known_transform_exactly(seed: int, n: int, with_scale: bool) -> None:
    rng = np.random.default_rng(seed)
    src = rng.normal(scale=10.0, size=(n, 3))
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.normal(scale=100.0, size=3)
    s = float(rng.uniform(0.2, 5.0)) if with_scale else 1.0
    dst = s * src @ R.T + t
    R_hat, t_hat, s_hat = umeyama(src, dst, with_scale)
    np.testing.assert_allclose(R_hat, R, atol=1e-9)
    np.testing.assert_allclose(t_hat, t, atol=1e-7)
    assert s_hat == pytest.approx(s, rel=1e-10)
    assert np.linalg.det(R_hat) == pytest.approx(1.0, abs=1e-12)


@SETTINGS
@given(seed=seeds, n=st.integers(3, 60), with_scale=st.booleans(), planar=st.booleans())
def test_agrees_with_evo_on_noisy_and_planar_points(
    seed: int, n: int, with_scale: bool, planar: bool
) -> None:
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3))
    if planar:
        src[:, 2] = 0.0  # rank-2 covariance: still a unique rotation
    dst = rng.normal(size=(n, 3)) + 0.5 * src @ Rotation.random(random_state=rng).as_matrix().T
    try:
        r_e, t_e, s_e = evo_geometry.umeyama_alignment(src.T, dst.T, with_scale)
    except evo_geometry.GeometryException:
        with pytest.raises(AlignmentError):
            umeyama(src, dst, with_scale)
        return
    R, t, s = umeyama(src, dst, with_scale)
    np.testing.assert_allclose(R, r_e, atol=1e-8)
    np.testing.assert_allclose(t, t_e, atol=1e-8)
    assert s == pytest.approx(s_e, rel=1e-9)


def test_reflection_is_never_returned() -> None:
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: best proper rotation, det +1
    R, _, _ = umeyama(src, dst, False)
    assert np.linalg.det(R) == pytest.approx(1.0)
    r_e, _, _ = evo_geometry.umeyama_alignment(src.T, dst.T, False)
    np.testing.assert_allclose(R, r_e, atol=1e-10)


@pytest.mark.parametrize("with_scale", [False, True])
def test_degenerate_inputs_raise(with_scale: bool) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(AlignmentError, match="at least 3 points"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)), with_scale)
    line = np.outer(np.linspace(0, 10, 50), [1.0, 2.0, -0.5])
    with pytest.raises(AlignmentError, match="collinear"):
        umeyama(line, line + rng.normal(scale=1e-3, size=line.shape) * np.array([1, 0, 0]), with_scale)
    with pytest.raises(AlignmentError, match="collinear"):
        umeyama(line, line + 1.0, with_scale)
    with pytest.raises(AlignmentError, match="coincident"):
        umeyama(np.ones((5, 3)), rng.normal(size=(5, 3)), with_scale)
    with pytest.raises(AlignmentError, match=r"\(N, 3\)"):
        umeyama(np.zeros((5, 2)), np.zeros((5, 2)), with_scale)
    bad = rng.normal(size=(5, 3))
    bad[2, 1] = np.nan
    with pytest.raises(AlignmentError, match="NaN"):
        umeyama(bad, bad, with_scale)


@SETTINGS
@given(seed=seeds, method=st.sampled_from(["se3", "sim3"]))
def test_align_maps_the_estimate_onto_the_reference(seed: int, method: str) -> None:
    rng = np.random.default_rng(seed)
    ref = _traj(rng.normal(scale=5.0, size=(30, 3)), seed)
    S = Alignment("sim3", Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3), 1.7)
    # est = S^-1 applied to ref: positions (R^T (p - t)) / s, rotations R^T R_i.
    inv = Alignment("sim3", S.R.T, -(S.R.T @ S.t) / S.s, 1.0 / S.s)
    est = apply_alignment(ref, inv)
    aligned, a = align(est, ref, method)  # type: ignore[arg-type]
    if method == "sim3":
        assert a.s == pytest.approx(1.7, rel=1e-10)
        np.testing.assert_allclose(aligned.poses, ref.poses, atol=1e-9)
        np.testing.assert_allclose(
            a.matrix @ np.append(est.positions[4], 1.0), np.append(ref.positions[4], 1.0)
        )
    else:
        assert a.s == 1.0
        np.testing.assert_allclose(
            aligned.poses[:, :3, :3], ref.poses[:, :3, :3], atol=1e-9
        )  # rotation exact
    np.testing.assert_array_equal(aligned.t_ns, est.t_ns)


def test_align_none_and_errors() -> None:
    ref = _traj(np.random.default_rng(1).normal(size=(10, 3)), 1)
    aligned, a = align(ref, ref, "none")
    assert a.method == "none" and a.s == 1.0
    np.testing.assert_array_equal(aligned.poses, ref.poses)
    with pytest.raises(AlignmentError, match="associated first"):
        align(ref, Trajectory(t_ns=ref.t_ns[:5], poses=ref.poses[:5]), "se3")
    with pytest.raises(AlignmentError, match="unknown alignment"):
        align(ref, ref, "affine")  # type: ignore[arg-type]
