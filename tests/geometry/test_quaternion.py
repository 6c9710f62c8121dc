"""Hamilton quaternions (w, x, y, z) (notes 1.3.2, errata 2-4) against the i, j, k multiplication table,
scipy's Rotation / Slerp (scalar-last xyzw, converted here) and gtsam's Rot3."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from slam_service.geometry.quaternion import (
    QuaternionError,
    quat_add,
    quat_canonical,
    quat_conjugate,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_from_rotvec,
    quat_identity,
    quat_inverse,
    quat_multiply,
    quat_norm,
    quat_normalize,
    quat_rotate,
    quat_slerp,
    quat_to_axis_angle,
    quat_to_matrix,
    quat_to_rotvec,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
)

SETTINGS = settings(max_examples=200, deadline=None)
comp = st.floats(-10, 10, allow_nan=False)
any_quat = st.tuples(comp, comp, comp, comp).map(np.array)
# General (non-unit) quaternions away from 0, and unit quaternions.
nonzero_quat = any_quat.filter(lambda q: np.linalg.norm(q) > 1e-3)
unit_quat = nonzero_quat.map(lambda q: q / np.linalg.norm(q))
vec3 = st.tuples(comp, comp, comp).map(np.array)
# Rotation vectors with angle below pi - 1e-6, where the rotation vector is unique.
rotvec = vec3.filter(lambda v: np.linalg.norm(v) < np.pi - 1e-6)


def _scipy(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(quat_wxyz_to_xyzw(q))


def _same_rotation(q1: np.ndarray, q2: np.ndarray, atol: float) -> None:
    """q and -q are the same rotation."""
    d = min(np.abs(q1 - q2).max(), np.abs(q1 + q2).max())
    assert d <= atol, (q1, q2, d)


# Products of the basis 1, i, j, k (Hamilton: i^2 = j^2 = k^2 = ijk = -1) as (sign, index).
_TABLE = {
    (0, 0): (1, 0), (0, 1): (1, 1), (0, 2): (1, 2), (0, 3): (1, 3),
    (1, 0): (1, 1), (1, 1): (-1, 0), (1, 2): (1, 3), (1, 3): (-1, 2),
    (2, 0): (1, 2), (2, 1): (-1, 3), (2, 2): (-1, 0), (2, 3): (1, 1),
    (3, 0): (1, 3), (3, 1): (1, 2), (3, 2): (-1, 1), (3, 3): (-1, 0),
}  # fmt: skip


def _product_from_table(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Expand (a + bi + cj + dk)(e + fi + gj + hk) term by term, as the notes do."""
    out = np.zeros(4)
    for m, n in itertools.product(range(4), range(4)):
        sign, k = _TABLE[(m, n)]
        out[k] += sign * p[m] * q[n]
    return out


@SETTINGS
@given(any_quat, any_quat)
def test_multiply_matches_multiplication_table(p: np.ndarray, q: np.ndarray) -> None:
    np.testing.assert_allclose(quat_multiply(p, q), _product_from_table(p, q), rtol=1e-12, atol=1e-12)


def test_errata_3_last_row() -> None:
    a, b, c, d, e, f, g, h = 2.0, 3.0, 5.0, 7.0, 11.0, 13.0, 17.0, 19.0
    z = quat_multiply([a, b, c, d], [e, f, g, h])[3]
    assert z == a * h + b * g - c * f + d * e  # errata 3
    assert z != a * h + h * g - c * f + d * e  # the notes' misprint
    # ij = k, ji = -k: the product does not commute
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    np.testing.assert_array_equal(quat_multiply(i, j), k)
    np.testing.assert_array_equal(quat_multiply(j, i), -k)


@SETTINGS
@given(unit_quat, unit_quat)
def test_multiply_composes_rotations_like_scipy_and_gtsam(p: np.ndarray, q: np.ndarray) -> None:
    pq = quat_multiply(p, q)
    ref = (_scipy(p) * _scipy(q)).as_quat()
    _same_rotation(pq, quat_xyzw_to_wxyz(ref), 1e-12)
    g = gtsam.Rot3.Quaternion(*p).compose(gtsam.Rot3.Quaternion(*q))
    np.testing.assert_allclose(quat_to_matrix(pq), g.matrix(), atol=1e-12)


@SETTINGS
@given(nonzero_quat, nonzero_quat, nonzero_quat)
def test_associativity_and_norm_multiplicativity(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> None:
    lhs = quat_multiply(quat_multiply(p, q), r)
    rhs = quat_multiply(p, quat_multiply(q, r))
    scale = float(np.linalg.norm(p) * np.linalg.norm(q) * np.linalg.norm(r))
    np.testing.assert_allclose(lhs, rhs, atol=1e-13 * scale)
    np.testing.assert_allclose(quat_norm(quat_multiply(p, q)), quat_norm(p) * quat_norm(q), rtol=1e-13)


@SETTINGS
@given(nonzero_quat)
def test_inverse_of_non_unit_quaternion(q: np.ndarray) -> None:
    """Errata 4: q^-1 = q* / |q|^2, so q ⊗ q^-1 = q^-1 ⊗ q = 1 for any non-zero q."""
    qi = quat_inverse(q)
    np.testing.assert_allclose(quat_multiply(q, qi), quat_identity(), atol=1e-13)
    np.testing.assert_allclose(quat_multiply(qi, q), quat_identity(), atol=1e-13)
    np.testing.assert_allclose(quat_conjugate(q), [q[0], -q[1], -q[2], -q[3]], atol=0)
    u = quat_normalize(q)
    np.testing.assert_allclose(quat_inverse(u), quat_conjugate(u), atol=1e-15)


def test_inverse_is_not_conjugate_for_non_unit() -> None:
    q = np.array([1.0, 2.0, 3.0, 4.0])
    assert not np.allclose(quat_inverse(q), quat_conjugate(q))
    np.testing.assert_allclose(quat_inverse(q), quat_conjugate(q) / 30.0, atol=1e-16)


def test_add_identity_and_shapes() -> None:
    np.testing.assert_array_equal(quat_add([1, 2, 3, 4], [10, 20, 30, 40]), [11, 22, 33, 44])
    assert quat_identity().tolist() == [1.0, 0.0, 0.0, 0.0]
    assert quat_identity(5).shape == (5, 4) and quat_identity((2, 3)).shape == (2, 3, 4)
    rng = np.random.default_rng(0)
    p, q = rng.normal(size=(6, 1, 4)), rng.normal(size=(7, 4))
    pq = quat_multiply(p, q)
    assert pq.shape == (6, 7, 4)
    np.testing.assert_allclose(pq[4, 2], quat_multiply(p[4, 0], q[2]), atol=0)


def test_zero_and_bad_quaternions_raise() -> None:
    with pytest.raises(QuaternionError, match="zero norm"):
        quat_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(QuaternionError, match=r"zero norm.*\(1,\)"):
        quat_inverse([[1.0, 0, 0, 0], [0.0, 0, 0, 0]])
    with pytest.raises(QuaternionError, match="q1 must have shape"):
        quat_multiply([1.0, 0, 0], [1.0, 0, 0, 0])
    with pytest.raises(QuaternionError, match="NaN"):
        quat_to_matrix([np.nan, 0, 0, 1])
    with pytest.raises(QuaternionError, match="axis has zero norm"):
        quat_from_axis_angle([0.0, 0, 0], 1.0)
    with pytest.raises(QuaternionError, match="not a rotation"):
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]))


@SETTINGS
@given(nonzero_quat)
def test_canonical_matches_scipy(q: np.ndarray) -> None:
    # scipy normalises first: components below the norm's resolution vanish there and decide nothing
    assume(np.all((q == 0) | (np.abs(q) > 1e-12 * np.linalg.norm(q))))
    c = quat_canonical(q)
    ref = quat_xyzw_to_wxyz(Rotation.from_quat(quat_wxyz_to_xyzw(q)).as_quat(canonical=True))
    np.testing.assert_allclose(c / np.linalg.norm(c), ref, atol=1e-14)
    assert c[0] >= 0 and np.array_equal(np.abs(c), np.abs(q))


def test_canonical_ties_at_w_zero() -> None:
    np.testing.assert_array_equal(quat_canonical([0.0, -1.0, 2.0, 0.0]), [0.0, 1.0, -2.0, 0.0])
    np.testing.assert_array_equal(quat_canonical([-0.0, 0.0, -1.0, 2.0]), [0.0, 0.0, 1.0, -2.0])
    np.testing.assert_array_equal(quat_canonical([-2.0, 1.0, 0.0, 0.0]), [2.0, -1.0, 0.0, 0.0])


@SETTINGS
@given(nonzero_quat, vec3)
def test_rotate_matches_matrix_scipy_and_gtsam(q: np.ndarray, v: np.ndarray) -> None:
    out = quat_rotate(q, v)
    tol = 1e-13 * (1 + float(np.linalg.norm(v)))
    np.testing.assert_allclose(out, quat_to_matrix(q) @ v, atol=tol)
    np.testing.assert_allclose(out, _scipy(q).apply(v), atol=tol)
    np.testing.assert_allclose(out, gtsam.Rot3.Quaternion(*quat_normalize(q)).rotate(v), atol=tol)
    np.testing.assert_allclose(np.linalg.norm(out), np.linalg.norm(v), atol=tol)


def test_rotate_vectorised() -> None:
    rng = np.random.default_rng(1)
    q, v = rng.normal(size=(5, 1, 4)), rng.normal(size=(8, 3))
    out = quat_rotate(q, v)
    assert out.shape == (5, 8, 3)
    np.testing.assert_allclose(out, np.einsum("aij,bj->abi", quat_to_matrix(q[:, 0]), v), atol=1e-14)


@SETTINGS
@given(vec3.filter(lambda a: np.linalg.norm(a) > 1e-3), st.floats(-10, 10))
def test_axis_angle_matches_scipy(axis: np.ndarray, angle: float) -> None:
    q = quat_from_axis_angle(axis, angle)
    n = axis / np.linalg.norm(axis)
    _same_rotation(q, quat_xyzw_to_wxyz(Rotation.from_rotvec(n * angle).as_quat()), 1e-12)
    assert abs(np.linalg.norm(q) - 1) < 1e-15
    ax2, ang2 = quat_to_axis_angle(q)
    assert 0.0 <= ang2 <= np.pi
    np.testing.assert_allclose(quat_to_matrix(quat_from_axis_angle(ax2, ang2)), quat_to_matrix(q), atol=1e-13)
    ref = Rotation.from_rotvec(n * angle).magnitude()
    assert abs(ang2 - ref) < 1e-12


def test_axis_angle_errata_2_and_edges() -> None:
    a = 0.7
    # Errata 2: the n_z sin(a/2) term is present.
    np.testing.assert_allclose(quat_from_axis_angle([0, 0, 1], a), [np.cos(a / 2), 0, 0, np.sin(a / 2)])
    np.testing.assert_allclose(quat_from_axis_angle([0, 0, 5.0], a), [np.cos(a / 2), 0, 0, np.sin(a / 2)])
    axis, angle = quat_to_axis_angle(quat_identity())
    assert angle == 0.0 and axis.tolist() == [1.0, 0.0, 0.0]
    axis, angle = quat_to_axis_angle([0.0, 0.0, -1.0, 0.0])  # pi about -y == pi about +y
    assert angle == np.pi and axis.tolist() == [0.0, 1.0, 0.0]
    axis, angle = quat_to_axis_angle(quat_from_axis_angle([1, 2, 3], 1e-9))
    np.testing.assert_allclose(axis, np.array([1, 2, 3]) / np.sqrt(14), atol=1e-7)
    assert abs(angle - 1e-9) < 1e-22
    # axis and angle broadcast: many angles about one axis, one angle about many axes
    many = quat_from_axis_angle([0, 0, 1], np.array([0.1, 0.2]))
    np.testing.assert_allclose(many[1], quat_from_axis_angle([0, 0, 1], 0.2), atol=0)
    assert quat_from_axis_angle(np.eye(3), 0.3).shape == (3, 4)
    assert quat_from_axis_angle(np.eye(3)[:, None], np.ones(4)).shape == (3, 4, 4)
    axes, angles = quat_to_axis_angle(np.stack([quat_identity(), [0.0, 1.0, 0.0, 0.0]]))
    assert axes.shape == (2, 3) and angles.tolist() == [0.0, np.pi]


@SETTINGS
@given(rotvec)
def test_rotvec_matches_scipy_and_round_trips(rv: np.ndarray) -> None:
    q = quat_from_rotvec(rv)
    _same_rotation(q, quat_xyzw_to_wxyz(Rotation.from_rotvec(rv).as_quat()), 1e-12)
    np.testing.assert_allclose(quat_to_rotvec(q), rv, atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(q), Rotation.from_rotvec(rv).as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(q), gtsam.Rot3.Quaternion(*q).axisAngle()[0].point3()
                               * gtsam.Rot3.Quaternion(*q).axisAngle()[1], atol=1e-11)  # fmt: skip


@pytest.mark.parametrize("scale", [0.0, 1e-300, 1e-12, 1e-9, 1e-7, 1e-6, 2e-6, 1e-4])
def test_rotvec_small_angles_relative_accuracy(scale: float) -> None:
    rv = scale * np.array([0.3, -0.5, 0.8])
    q = quat_from_rotvec(rv)
    # closed forms: w = cos(t/2), vector part sin(t/2)/t * rv
    t = np.linalg.norm(rv)
    np.testing.assert_allclose(q[0], np.cos(t / 2), rtol=1e-16)
    np.testing.assert_allclose(q[1:], rv * 0.5 * np.sinc(t / (2 * np.pi)), rtol=1e-15, atol=0)
    np.testing.assert_allclose(quat_to_rotvec(q), rv, rtol=1e-15, atol=0)
    # a non-unit, non-canonical copy gives the same rotation vector
    np.testing.assert_allclose(quat_to_rotvec(-3.0 * q), rv, rtol=1e-15, atol=0)


def test_rotvec_at_pi() -> None:
    rv = np.pi * np.array([0.0, 0.6, 0.8])
    q = quat_from_rotvec(rv)
    assert abs(q[0]) < 1e-16
    out = quat_to_rotvec(q)
    # q and -q: the sign at exactly pi is the canonical one; both are the same rotation.
    assert min(np.abs(out - rv).max(), np.abs(out + rv).max()) < 1e-15
    np.testing.assert_allclose(quat_to_rotvec([0.0, 0.0, 0.6, 0.8]), rv, atol=1e-15)


def _matrix_edge_cases() -> list[np.ndarray]:
    cases = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for ax in ([1, 1, 0], [1, -2, 3], [0, 1, 1]):
        n = np.array(ax, float) / np.linalg.norm(ax)
        for ang in (np.pi, np.pi - 1e-7, 1e-9, 1e-300, 2.0):
            cases.append(Rotation.from_rotvec(n * ang).as_matrix())
    return cases


@SETTINGS
@given(unit_quat)
def test_matrix_conversions_match_scipy_and_gtsam(q: np.ndarray) -> None:
    C = quat_to_matrix(q)
    np.testing.assert_allclose(C, _scipy(q).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(C, gtsam.Rot3.Quaternion(*q).matrix(), atol=1e-14)
    q2 = quat_from_matrix(C)
    assert q2[0] >= 0
    # Round trip. The sign is compared loosely: near w = 0 rounding decides which of q, -q has w >= 0.
    _same_rotation(q2, q, 1e-14)
    if abs(q[0]) > 1e-12:
        np.testing.assert_allclose(q2, quat_canonical(q), atol=1e-14)
    ref = Rotation.from_matrix(C).as_quat(canonical=True)
    _same_rotation(q2, quat_xyzw_to_wxyz(ref), 1e-14)
    # Eigen order (x, y, z, w). gtsam's stub resolves toQuaternion's return type to the
    # static method Rot3.Quaternion, hence the ignore.
    g = gtsam.Rot3(C).toQuaternion().coeffs()  # type: ignore[attr-defined]
    _same_rotation(q2, quat_xyzw_to_wxyz(g), 1e-14)
    np.testing.assert_allclose(quat_to_matrix(q2), C, atol=1e-14)


@pytest.mark.parametrize("C", _matrix_edge_cases())
def test_matrix_edge_cases(C: np.ndarray) -> None:
    q = quat_from_matrix(C)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
    np.testing.assert_allclose(quat_to_matrix(q), C, atol=1e-15)
    ref = Rotation.from_matrix(C).as_quat(canonical=True)
    np.testing.assert_allclose(q, quat_xyzw_to_wxyz(ref), atol=1e-15)


def test_matrix_conversions_vectorised_and_non_unit() -> None:
    rng = np.random.default_rng(2)
    q = rng.normal(size=(3, 4, 4))
    C = quat_to_matrix(q)  # normalises first
    assert C.shape == (3, 4, 3, 3)
    np.testing.assert_allclose(C[1, 2], quat_to_matrix(q[1, 2] / np.linalg.norm(q[1, 2])), atol=1e-15)
    np.testing.assert_allclose(quat_from_matrix(C), quat_canonical(quat_normalize(q)), atol=1e-14)


def _scipy_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    key = Rotation.from_quat(np.stack([quat_wxyz_to_xyzw(q0), quat_wxyz_to_xyzw(q1)]))
    return quat_xyzw_to_wxyz(Slerp([0.0, 1.0], key)(t).as_quat())


@SETTINGS
@given(unit_quat, unit_quat, st.floats(0, 1))
def test_slerp_matches_scipy_and_gtsam(q0: np.ndarray, q1: np.ndarray, t: float) -> None:
    # a relative rotation of (nearly) pi has two shortest arcs: the libraries may pick either
    assume(abs(float(np.dot(q0, q1))) > 1e-3)
    out = quat_slerp(q0, q1, t)
    _same_rotation(out, _scipy_slerp(q0, q1, np.array(t)), 1e-12)
    g = gtsam.Rot3.Quaternion(*q0).slerp(t, gtsam.Rot3.Quaternion(*q1))
    np.testing.assert_allclose(quat_to_matrix(out), g.matrix(), atol=1e-12)
    assert abs(np.linalg.norm(out) - 1) < 1e-15


@SETTINGS
@given(unit_quat, unit_quat)
def test_slerp_endpoints_and_constant_speed(q0: np.ndarray, q1: np.ndarray) -> None:
    ts = np.linspace(0, 1, 11)
    out = quat_slerp(q0, q1, ts)
    assert out.shape == (11, 4)
    np.testing.assert_allclose(out[0], q0, atol=1e-15)
    _same_rotation(out[-1], q1, 1e-13)
    # constant angular speed along the shorter arc: equal steps of at most pi / 10
    steps = np.linalg.norm(quat_to_rotvec(quat_multiply(quat_inverse(out[:-1]), out[1:])), axis=-1)
    np.testing.assert_allclose(steps, steps[0], atol=1e-9)
    assert steps[0] <= np.pi / 10 + 1e-12


def test_slerp_antipodal_nearly_parallel_and_shortest_path() -> None:
    q = quat_normalize([0.3, -0.2, 0.9, 0.1])
    ts = np.linspace(0, 1, 5)
    # q and -q are the same rotation: the interpolation stays put instead of going round 2 pi.
    np.testing.assert_allclose(quat_slerp(q, -q, ts), np.broadcast_to(q, (5, 4)), atol=1e-15)
    np.testing.assert_allclose(quat_slerp(q, q, ts), np.broadcast_to(q, (5, 4)), atol=1e-15)
    # nearly parallel (angle 1e-10 < SLERP_LERP_THRESHOLD): lerp fallback, still unit and on the arc
    q1 = quat_multiply(q, quat_from_rotvec([2e-10, 0, 0]))
    out = quat_slerp(q, q1, 0.5)
    np.testing.assert_allclose(out, quat_multiply(q, quat_from_rotvec([1e-10, 0, 0])), atol=1e-16)
    # a rotation of 3 rad reached with a negative dot product goes the short way (0.5 * (2 pi - 3))
    q2 = quat_multiply(q, -quat_from_rotvec([0, 0, 3.0]))
    assert np.dot(q, q2) < 0
    mid = quat_slerp(q, q2, 0.5)
    np.testing.assert_allclose(quat_to_rotvec(quat_multiply(quat_inverse(q), mid)), [0, 0, 1.5], atol=1e-14)
    _same_rotation(mid, _scipy_slerp(q, q2, np.array(0.5)), 1e-14)


def test_slerp_broadcasting() -> None:
    rng = np.random.default_rng(3)
    q0, q1 = quat_normalize(rng.normal(size=(6, 4))), quat_normalize(rng.normal(size=(6, 4)))
    t = rng.uniform(size=6)
    out = quat_slerp(q0, q1, t)
    assert out.shape == (6, 4)
    for i in range(6):
        np.testing.assert_allclose(out[i], quat_slerp(q0[i], q1[i], t[i]), atol=1e-15)
    assert quat_slerp(q0[0], q1[0], rng.uniform(size=(2, 3))).shape == (2, 3, 4)
    with pytest.raises(QuaternionError, match="t contains NaN"):
        quat_slerp(q0, q1, np.nan)


@SETTINGS
@given(any_quat)
def test_scalar_order_conversions(q: np.ndarray) -> None:
    xyzw = quat_wxyz_to_xyzw(q)
    np.testing.assert_array_equal(xyzw, [q[1], q[2], q[3], q[0]])
    np.testing.assert_array_equal(quat_xyzw_to_wxyz(xyzw), q)
    if np.linalg.norm(q) > 1e-3:
        ref = Rotation.from_quat(q, scalar_first=True).as_quat()  # scipy's own reordering
        np.testing.assert_allclose(quat_normalize(xyzw), ref, atol=1e-15)
