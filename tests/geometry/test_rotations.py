"""Elementary rotations, ZYX Euler angles and SO(3) checks (notes 1.3.1, errata 14) against scipy's
Rotation, gtsam's Rot3 (Ypr(y, p, r) = Rz Ry Rx) and scipy.linalg.polar."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import ArrayLike
from scipy.spatial.transform import Rotation

from slam_service.geometry.rotations import (
    GIMBAL_LOCK_TOL,
    C_x,
    C_y,
    C_z,
    RotationError,
    euler_zyx_to_matrix,
    is_gimbal_lock,
    is_rotation_matrix,
    matrix_to_euler_zyx,
    project_to_so3,
)

SETTINGS = settings(max_examples=200, deadline=None)
angle = st.floats(-np.pi, np.pi, allow_nan=False)
yaw_roll = st.floats(-np.pi, np.pi, allow_nan=False, exclude_min=True)
# Away from the singularity the angles themselves are well conditioned (error ~ eps / cos(pitch)).
pitch_regular = st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)
quats = st.tuples(*[st.floats(-1, 1)] * 4).filter(lambda q: np.linalg.norm(q) > 1e-2)


def _wrap_diff(a: ArrayLike, b: ArrayLike) -> float:
    """|a - b| modulo 2 pi."""
    return float(abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))))


@SETTINGS
@given(angle)
def test_elementary_rotations_match_scipy_and_gtsam(a: float) -> None:
    for fn, ax, g in ((C_x, "x", gtsam.Rot3.Rx), (C_y, "y", gtsam.Rot3.Ry), (C_z, "z", gtsam.Rot3.Rz)):
        C = fn(a)
        assert C.shape == (3, 3)
        np.testing.assert_allclose(C, Rotation.from_euler(ax, a).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(C, g(a).matrix(), atol=1e-15)


def test_elementary_rotations_vectorised() -> None:
    a = np.random.default_rng(0).uniform(-4, 4, size=(5, 7))
    for fn in (C_x, C_y, C_z):
        C = fn(a)
        assert C.shape == (5, 7, 3, 3) and C.dtype == np.float64
        np.testing.assert_array_equal(C[2, 3], fn(a[2, 3]))


@SETTINGS
@given(angle, st.floats(-np.pi / 2, np.pi / 2), angle)
def test_euler_to_matrix_matches_scipy_zyx_and_gtsam_ypr(y: float, p: float, r: float) -> None:
    C = euler_zyx_to_matrix(y, p, r)
    np.testing.assert_allclose(C, C_z(y) @ C_y(p) @ C_x(r), atol=0)
    # scipy 'ZYX' (upper case = intrinsic) is Rz(y) Ry(p) Rx(r).
    np.testing.assert_allclose(C, Rotation.from_euler("ZYX", [y, p, r]).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(C, gtsam.Rot3.Ypr(y, p, r).matrix(), atol=1e-12)


@SETTINGS
@given(yaw_roll, pitch_regular, yaw_roll)
def test_euler_round_trip_regular(y: float, p: float, r: float) -> None:
    y2, p2, r2 = matrix_to_euler_zyx(euler_zyx_to_matrix(y, p, r))
    assert abs(p2 - p) < 1e-12
    assert _wrap_diff(y2, y) < 1e-12 and _wrap_diff(r2, r) < 1e-12


@SETTINGS
@given(quats)
def test_matrix_to_euler_matches_scipy_and_gtsam(q: tuple[float, float, float, float]) -> None:
    C = Rotation.from_quat(q).as_matrix()
    y, p, r = matrix_to_euler_zyx(C)
    assert -np.pi < y <= np.pi and -np.pi < r <= np.pi and -np.pi / 2 <= p <= np.pi / 2
    # At gimbal lock roll is set to 0, which moves C by up to cos(pitch) <= GIMBAL_LOCK_TOL.
    atol = 1e-14 + (2 * GIMBAL_LOCK_TOL if is_gimbal_lock(C) else 0.0)
    np.testing.assert_allclose(euler_zyx_to_matrix(y, p, r), C, atol=atol)
    if np.cos(p) > 1e-3:  # scipy and gtsam split yaw/roll differently at gimbal lock
        ys, ps, rs = Rotation.from_matrix(C).as_euler("ZYX")
        assert abs(p - ps) < 1e-11 and _wrap_diff(y, ys) < 1e-11 and _wrap_diff(r, rs) < 1e-11
        rg, pg, yg = gtsam.Rot3(C).rpy()
        assert abs(p - pg) < 1e-11 and _wrap_diff(y, yg) < 1e-11 and _wrap_diff(r, rg) < 1e-11


@SETTINGS
@given(yaw_roll, yaw_roll, st.sampled_from([1.0, -1.0]))
def test_gimbal_lock_round_trip(y: float, r: float, sign: float) -> None:
    """Errata 14: at pitch = +pi/2 only yaw - roll is defined, at -pi/2 only yaw + roll; roll = 0."""
    C = euler_zyx_to_matrix(y, sign * np.pi / 2, r)
    assert is_gimbal_lock(C)
    y2, p2, r2 = matrix_to_euler_zyx(C)
    assert r2 == 0.0 and p2 == sign * np.pi / 2
    assert -np.pi < y2 <= np.pi
    assert _wrap_diff(y2, y - sign * r) < 1e-12
    np.testing.assert_allclose(euler_zyx_to_matrix(y2, p2, r2), C, atol=1e-14)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_gimbal_lock_tolerance_edges(sign: float) -> None:
    # Just inside the tolerance: locked; roll = 0 and the matrix is reproduced to ~tolerance.
    p_in = sign * (np.pi / 2 - GIMBAL_LOCK_TOL / 2)
    C = euler_zyx_to_matrix(0.4, p_in, 0.3)
    assert is_gimbal_lock(C)
    y, p, r = matrix_to_euler_zyx(C)
    assert r == 0.0
    np.testing.assert_allclose(euler_zyx_to_matrix(y, p, r), C, atol=2 * GIMBAL_LOCK_TOL)
    # Outside: not locked; yaw and roll are separately recovered and reproduce C to rounding.
    p_out = sign * (np.pi / 2 - 1e-6)
    C = euler_zyx_to_matrix(0.4, p_out, 0.3)
    assert not is_gimbal_lock(C)
    y, p, r = matrix_to_euler_zyx(C)
    assert abs(y - 0.4) < 1e-8 and abs(r - 0.3) < 1e-8 and abs(p - p_out) < 1e-12
    np.testing.assert_allclose(euler_zyx_to_matrix(y, p, r), C, atol=1e-15)


def test_yaw_roll_range_is_half_open_at_minus_pi() -> None:
    C = np.diag([-1.0, -1.0, 1.0])  # yaw = pi
    C_neg = C.copy()
    C_neg[1, 0] = -0.0  # atan2(-0.0, -1) = -pi must still come back as +pi
    for M in (C, C_neg):
        y, p, r = matrix_to_euler_zyx(M)
        assert y == np.pi and p == 0.0 and r == 0.0
    y, p, r = matrix_to_euler_zyx(np.diag([1.0, -1.0, -1.0]))  # roll = pi
    assert r == np.pi and y == 0.0 and p == 0.0


def test_identity_and_vectorised_euler() -> None:
    y, p, r = matrix_to_euler_zyx(np.eye(3))
    assert (y, p, r) == (0.0, 0.0, 0.0)
    rng = np.random.default_rng(3)
    angles = rng.uniform(-1, 1, size=(3, 4, 6))
    C = euler_zyx_to_matrix(*angles)
    assert C.shape == (4, 6, 3, 3)
    out = np.stack(matrix_to_euler_zyx(C))
    np.testing.assert_allclose(out, angles, atol=1e-13)
    C[1, 2] = euler_zyx_to_matrix(0.1, np.pi / 2, 0.2)
    lock = is_gimbal_lock(C)
    assert lock.shape == (4, 6) and lock.sum() == 1 and lock[1, 2]
    # broadcasting of the three angle inputs
    assert euler_zyx_to_matrix(np.zeros(5), 0.1, 0.2).shape == (5, 3, 3)


def test_matrix_to_euler_rejects_bad_input() -> None:
    with pytest.raises(RotationError, match="shape"):
        matrix_to_euler_zyx(np.eye(4))
    with pytest.raises(RotationError, match="NaN"):
        matrix_to_euler_zyx(np.full((3, 3), np.nan))
    with pytest.raises(RotationError, match="not a rotation"):
        matrix_to_euler_zyx(2 * np.eye(3))
    with pytest.raises(RotationError, match="yaw"):
        euler_zyx_to_matrix(np.inf, 0.0, 0.0)


def test_is_rotation_matrix() -> None:
    rots = Rotation.random(10, random_state=np.random.default_rng(4)).as_matrix()
    assert is_rotation_matrix(rots).all() and is_rotation_matrix(rots).shape == (10,)
    assert is_rotation_matrix(np.eye(3))
    assert not is_rotation_matrix(np.diag([1.0, 1.0, -1.0]))  # reflection: orthogonal, det -1
    assert not is_rotation_matrix(1.01 * np.eye(3))
    assert not is_rotation_matrix(np.full((3, 3), np.nan))
    perturbed = rots[0] + 1e-5
    assert not is_rotation_matrix(perturbed) and is_rotation_matrix(perturbed, tol=1e-3)
    with pytest.raises(RotationError, match="shape"):
        is_rotation_matrix(np.eye(2))


@SETTINGS
@given(quats, st.integers(0, 2**32 - 1))
def test_project_to_so3_matches_polar_decomposition(q: tuple[float, float, float, float], seed: int) -> None:
    R = Rotation.from_quat(q).as_matrix()
    M = R + 0.05 * np.random.default_rng(seed).normal(size=(3, 3))
    P = project_to_so3(M)
    assert is_rotation_matrix(P, tol=1e-12)
    if np.linalg.det(M) > 0:  # the orthogonal polar factor is then the nearest rotation
        U, _ = scipy.linalg.polar(M)
        np.testing.assert_allclose(P, U, atol=1e-12)
    np.testing.assert_allclose(project_to_so3(R), R, atol=1e-14)


def test_project_to_so3_of_reflection_and_batches() -> None:
    rng = np.random.default_rng(5)
    # det < 0: the orthogonal polar factor diag(1, 1, -1) is a reflection; the nearest rotation also
    # flips the direction of the smallest singular value (x, singular value 1).
    M = np.diag([1.0, 2.0, -3.0])
    P = project_to_so3(M)
    np.testing.assert_allclose(P, np.diag([-1.0, 1.0, -1.0]), atol=1e-15)
    others = Rotation.random(2000, random_state=rng).as_matrix()
    assert np.linalg.norm(M - P) <= np.linalg.norm(M - others, axis=(1, 2)).min()
    batch = rng.normal(size=(4, 5, 3, 3))
    Pb = project_to_so3(batch)
    assert Pb.shape == batch.shape and is_rotation_matrix(Pb, 1e-12).all()
    np.testing.assert_allclose(Pb[3, 1], project_to_so3(batch[3, 1]), atol=1e-15)
    with pytest.raises(RotationError, match="M"):
        project_to_so3(np.full((3, 3), np.inf))
