"""SO(3) / SE(3) maps against gtsam's Rot3 / Pose3 (twist order (omega, v)), scipy's Rotation,
scipy.linalg.expm of the 4x4 twist, finite differences and closed forms."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.geometry.lie import (
    LieError,
    hat,
    is_se3,
    make_se3,
    relative_se3,
    se3_adjoint,
    se3_compose,
    se3_covariance_through,
    se3_exp,
    se3_inverse,
    se3_log,
    so3_exp,
    so3_left_jacobian,
    so3_left_jacobian_inv,
    so3_log,
    transform_points,
    vee,
)

SETTINGS = settings(max_examples=200, deadline=None)
comp = st.floats(-10, 10, allow_nan=False)
vec3 = st.tuples(comp, comp, comp).map(np.array)
# Rotation vectors with angle below pi - 1e-3: there log is unique and well conditioned, so our result
# and gtsam's agree to 1e-12. Closer to pi the axis sign at pi and the conditioning of J_l^-1 make
# element-wise agreement meaningless; those cases are checked through exp(log(.)) instead.
rotvec = vec3.filter(lambda v: np.linalg.norm(v) < np.pi - 1e-3)
any_rotvec = (
    st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0, np.pi))
    .filter(lambda a: np.linalg.norm(a[:3]) > 1e-3)
    .map(lambda a: np.array(a[:3]) / np.linalg.norm(a[:3]) * a[3])
)
twist = st.tuples(rotvec, vec3).map(np.concatenate)
unit_quat = (
    st.tuples(*[st.floats(-1, 1)] * 4)
    .filter(lambda q: np.linalg.norm(q) > 1e-2)
    .map(lambda q: np.array(q) / np.linalg.norm(q))
)
pose = st.tuples(unit_quat, vec3).map(lambda a: make_se3(gtsam.Rot3.Quaternion(*a[0]).matrix(), a[1]))


def _twist_matrix(xi: np.ndarray) -> np.ndarray:
    X = np.zeros((4, 4))
    X[:3, :3] = hat(xi[:3])
    X[:3, 3] = xi[3:]
    return X


@SETTINGS
@given(vec3, vec3)
def test_hat_vee(v: np.ndarray, u: np.ndarray) -> None:
    S = hat(v)
    np.testing.assert_allclose(S @ u, np.cross(v, u), atol=1e-12)
    np.testing.assert_array_equal(S, -S.T)
    np.testing.assert_array_equal(S, gtsam.Rot3.Hat(v))
    np.testing.assert_array_equal(vee(S), v)


def test_hat_vee_vectorised_and_checks() -> None:
    v = np.random.default_rng(0).normal(size=(4, 5, 3))
    S = hat(v)
    assert S.shape == (4, 5, 3, 3)
    np.testing.assert_array_equal(vee(S), v)
    with pytest.raises(LieError, match="not skew"):
        vee(np.eye(3))
    with pytest.raises(LieError, match=r"v must have shape \(\.\.\., 3\)"):
        hat(np.zeros(4))


@SETTINGS
@given(vec3)
def test_so3_exp_matches_gtsam_and_scipy(phi: np.ndarray) -> None:
    C = so3_exp(phi)
    np.testing.assert_allclose(C, gtsam.Rot3.Expmap(phi).matrix(), atol=1e-12)
    np.testing.assert_allclose(C, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(C, scipy.linalg.expm(hat(phi)), atol=1e-11)


@SETTINGS
@given(rotvec)
def test_so3_log_matches_gtsam_and_scipy(phi: np.ndarray) -> None:
    C = so3_exp(phi)
    out = so3_log(C)
    np.testing.assert_allclose(out, phi, atol=1e-12)
    np.testing.assert_allclose(out, gtsam.Rot3.Logmap(gtsam.Rot3(C)), atol=1e-12)
    np.testing.assert_allclose(out, Rotation.from_matrix(C).as_rotvec(), atol=1e-12)


@SETTINGS
@given(unit_quat)
def test_so3_exp_log_round_trip_everywhere(q: np.ndarray) -> None:
    C = gtsam.Rot3.Quaternion(*q).matrix()
    phi = so3_log(C)
    assert np.linalg.norm(phi) <= np.pi + 1e-15
    np.testing.assert_allclose(so3_exp(phi), C, atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-300, 1e-12, 1e-9, 1e-7, 1e-6, 1e-3, 1.0, 2.0, 2.0944, 2.1,
                                   np.pi - 1e-3, np.pi - 1e-7, np.pi - 1e-12])  # fmt: skip
@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, -1), (1, 2, 3), (-1, 1, 0)])
def test_so3_log_edge_angles(angle: float, axis: tuple[int, int, int]) -> None:
    n = np.array(axis, float) / np.linalg.norm(axis)
    phi = angle * n
    C = so3_exp(phi)
    out = so3_log(C)
    # Near pi the rotation vector's direction is determined to ~eps / (pi - angle) by the
    # skew part, but the Shepperd route recovers it to ~eps.
    np.testing.assert_allclose(out, phi, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(so3_exp(out), C, atol=1e-15)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 2, 3), (0, -1, 1)])
def test_so3_log_at_pi(axis: tuple[int, int, int]) -> None:
    n = np.array(axis, float) / np.linalg.norm(axis)
    C = 2 * np.outer(n, n) - np.eye(3)  # rotation by pi: exactly symmetric
    out = so3_log(C)
    assert abs(np.linalg.norm(out) - np.pi) < 1e-15
    # at pi both signs are valid; ours puts the first non-zero component positive
    first = out[np.flatnonzero(np.abs(out) > 1e-12)[0]]
    assert first > 0
    np.testing.assert_allclose(so3_exp(out), C, atol=1e-15)
    ref = gtsam.Rot3.Logmap(gtsam.Rot3(C))
    assert min(np.abs(out - ref).max(), np.abs(out + ref).max()) < 1e-12


def test_so3_log_vectorised_mixed_branches_and_errors() -> None:
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(30, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    phi = (axes * np.linspace(0, np.pi - 1e-6, 30)[:, None]).reshape(5, 6, 3)
    out = so3_log(so3_exp(phi))
    assert out.shape == (5, 6, 3)
    np.testing.assert_allclose(out, phi, atol=1e-12)
    bad = so3_exp(phi)
    bad[2, 3] *= 1.1
    with pytest.raises(LieError, match=r"C at index \(2, 3\) is not a rotation"):
        so3_log(bad)
    with pytest.raises(LieError, match="NaN"):
        so3_log(np.full((3, 3), np.nan))


@SETTINGS
@given(rotvec)
def test_left_jacobian_matches_gtsam_and_finite_differences(phi: np.ndarray) -> None:
    J = so3_left_jacobian(phi)
    # gtsam's ExpmapDerivative is the right Jacobian: J_r(phi) = J_l(-phi) = J_l(phi)^T.
    np.testing.assert_allclose(J, gtsam.Rot3.ExpmapDerivative(phi).T, atol=1e-12)
    np.testing.assert_allclose(J, so3_exp(phi) @ gtsam.Rot3.ExpmapDerivative(phi), atol=1e-12)
    Ji = so3_left_jacobian_inv(phi)
    np.testing.assert_allclose(Ji, gtsam.Rot3.LogmapDerivative(phi).T, atol=1e-10)
    np.testing.assert_allclose(J @ Ji, np.eye(3), atol=1e-11)
    # exp(phi + d) = exp(J_l d) exp(phi) to first order (central differences).
    h = 1e-6
    C0 = so3_exp(phi)
    fd = np.stack(
        [
            (so3_log(so3_exp(phi + h * e) @ C0.T) - so3_log(so3_exp(phi - h * e) @ C0.T)) / (2 * h)
            for e in np.eye(3)
        ],
        axis=1,
    )
    np.testing.assert_allclose(fd, J, atol=1e-7)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-4, 1e-3, 2e-3, 0.5, 3.0, np.pi, 4.0, 6.0])
def test_left_jacobian_small_and_large_angles(angle: float) -> None:
    phi = angle * np.array([0.48, 0.6, 0.64])
    J, Ji = so3_left_jacobian(phi), so3_left_jacobian_inv(phi)
    np.testing.assert_allclose(J @ Ji, np.eye(3), atol=1e-13)
    # J_l = integral_0^1 exp(s K) ds: the top-right block of expm([[K, I], [0, 0]]) (Van Loan).
    M = np.zeros((6, 6))
    M[:3, :3], M[:3, 3:] = hat(phi), np.eye(3)
    np.testing.assert_allclose(J, scipy.linalg.expm(M)[:3, 3:], atol=1e-14)
    np.testing.assert_allclose(np.linalg.inv(J), Ji, atol=1e-12)


def test_left_jacobian_inv_singular_at_two_pi() -> None:
    with pytest.raises(LieError, match="singular"):
        so3_left_jacobian_inv([2 * np.pi, 0.0, 0.0])
    Js = so3_left_jacobian(np.random.default_rng(2).normal(size=(7, 3)))
    assert Js.shape == (7, 3, 3)


@SETTINGS
@given(twist)
def test_se3_exp_log_match_gtsam(xi: np.ndarray) -> None:
    T = se3_exp(xi)
    G = gtsam.Pose3.Expmap(xi)
    np.testing.assert_allclose(T, G.matrix(), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), gtsam.Pose3.Logmap(G), atol=1e-12)
    np.testing.assert_allclose(se3_log(T), xi, atol=1e-11 * (1 + float(np.linalg.norm(xi))))


@SETTINGS
@given(twist)
def test_gtsam_pose3_expmap_is_the_true_exponential(xi: np.ndarray) -> None:
    """gtsam 4.3's Pose3.Expmap is the matrix exponential of the twist (not a decoupled chart)."""
    E = scipy.linalg.expm(_twist_matrix(xi))
    np.testing.assert_allclose(gtsam.Pose3.Expmap(xi).matrix(), E, atol=1e-10 * (1 + float(np.abs(xi).max())))
    np.testing.assert_allclose(se3_exp(xi), E, atol=1e-10 * (1 + float(np.abs(xi).max())))


@SETTINGS
@given(pose)
def test_se3_exp_log_round_trip_everywhere(T: np.ndarray) -> None:
    xi = se3_log(T)
    assert np.linalg.norm(xi[:3]) <= np.pi + 1e-15
    np.testing.assert_allclose(se3_exp(xi), T, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-9, np.pi - 1e-7, np.pi])
def test_se3_exp_log_edges(angle: float) -> None:
    xi = np.concatenate([angle * np.array([0.0, 0.6, 0.8]), [1.0, -2.0, 3.0]])
    T = se3_exp(xi)
    np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-14)
    np.testing.assert_allclose(se3_exp(se3_log(T)), T, atol=1e-13)
    if angle < np.pi:
        np.testing.assert_allclose(se3_log(T), xi, atol=1e-9)
    np.testing.assert_array_equal(se3_exp(np.zeros(6)), np.eye(4))
    np.testing.assert_array_equal(se3_log(np.eye(4)), np.zeros(6))


@SETTINGS
@given(pose, pose, vec3)
def test_pose_algebra_matches_gtsam(T1: np.ndarray, T2: np.ndarray, p: np.ndarray) -> None:
    G1, G2 = gtsam.Pose3(T1), gtsam.Pose3(T2)
    np.testing.assert_allclose(se3_inverse(T1), G1.inverse().matrix(), atol=1e-12)
    np.testing.assert_allclose(se3_inverse(T1), np.linalg.inv(T1), atol=1e-12)
    np.testing.assert_allclose(se3_compose(T1, T2), G1.compose(G2).matrix(), atol=1e-12)
    np.testing.assert_allclose(relative_se3(T1, T2), G1.between(G2).matrix(), atol=1e-12)
    np.testing.assert_allclose(transform_points(T1, p), G1.transformFrom(p), atol=1e-12)
    np.testing.assert_allclose(transform_points(T1, p), (T1 @ np.append(p, 1.0))[:3], atol=1e-12)
    A = se3_adjoint(T1)
    np.testing.assert_allclose(A, G1.AdjointMap(), atol=1e-12)
    assert is_se3(T1) and is_se3(se3_compose(T1, T2))


@SETTINGS
@given(pose, twist)
def test_adjoint_property(T: np.ndarray, xi: np.ndarray) -> None:
    """T exp(xi) T^-1 = exp(Ad_T xi)."""
    lhs = T @ se3_exp(xi) @ se3_inverse(T)
    np.testing.assert_allclose(
        se3_exp(se3_adjoint(T) @ xi), lhs, atol=1e-10 * (1 + float(np.abs(T).max())) ** 2
    )


def test_covariance_through_a_fixed_transform_matches_monte_carlo() -> None:
    """Sample T_w_c exp(xi), xi ~ N(0, C); the logs of T_w_b^-1 (T_w_c exp(xi) T_c_b) have covariance C_b."""
    rng = np.random.default_rng(11)
    L = rng.normal(scale=0.01, size=(6, 6))
    C = L @ L.T + 1e-6 * np.eye(6)
    T_w_c = se3_exp(rng.normal(size=6))
    T_c_b = se3_exp(np.array([0.3, -0.2, 0.5, 0.1, 0.05, -0.2]))
    xi = rng.multivariate_normal(np.zeros(6), C, size=20000)
    T_w_b = T_w_c @ T_c_b
    samples = np.array([se3_log(se3_inverse(T_w_b) @ T_w_c @ se3_exp(x) @ T_c_b) for x in xi])
    C_b = se3_covariance_through(C, T_c_b)
    np.testing.assert_allclose(np.cov(samples.T), C_b, atol=0.05 * np.abs(C_b).max())
    # through the identity nothing changes
    np.testing.assert_allclose(se3_covariance_through(C, np.eye(4)), C, atol=1e-18)


def test_transform_points_shapes() -> None:
    rng = np.random.default_rng(3)
    T = se3_exp(rng.normal(size=(4, 6)))
    pts = rng.normal(size=(4, 10, 3))
    out = transform_points(T, pts)  # N points per pose
    assert out.shape == (4, 10, 3)
    np.testing.assert_allclose(out[2], pts[2] @ T[2, :3, :3].T + T[2, :3, 3], atol=1e-14)
    one = transform_points(T, pts[:, 0])  # one point per pose
    assert one.shape == (4, 3)
    np.testing.assert_allclose(one, out[:, 0], atol=1e-14)
    single = transform_points(T[0], pts[0])  # one pose, N points
    np.testing.assert_allclose(single, out[0], atol=1e-14)
    allpairs = transform_points(T, pts[None, 0])  # every pose applied to the same N points
    assert allpairs.shape == (4, 10, 3)
    np.testing.assert_allclose(allpairs[3], transform_points(T[3], pts[0]), atol=1e-14)
    assert transform_points(T[0], pts).shape == (4, 10, 3)  # one pose, batch of point sets
    with pytest.raises(LieError, match="last row"):
        transform_points(np.ones((4, 4)), pts[0])
    with pytest.raises(LieError, match="p must have shape"):
        transform_points(T[0], np.zeros((5, 2)))


def test_make_se3_is_se3_and_errors() -> None:
    rng = np.random.default_rng(4)
    R = Rotation.random(3, random_state=rng).as_matrix()
    T = make_se3(R, rng.normal(size=(3,)))  # broadcast one t over three rotations
    assert T.shape == (3, 4, 4) and is_se3(T).all()
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0, 0, 1], (3, 4)))
    assert not is_se3(np.diag([1.0, 1.0, -1.0, 1.0]))
    bottom = np.eye(4)
    bottom[3, 0] = 1e-3
    assert not is_se3(bottom)
    with pytest.raises(LieError, match="R at index"):
        make_se3(2 * np.eye(3), np.zeros(3))
    with pytest.raises(LieError, match="t must have shape"):
        make_se3(np.eye(3), np.zeros(4))
    with pytest.raises(LieError, match="not in SE"):
        se3_inverse(bottom)
    with pytest.raises(LieError, match="not in SE"):
        se3_log(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(LieError, match="xi must have shape"):
        se3_exp(np.zeros(3))
    Ts = se3_exp(rng.normal(size=(2, 5, 6)))
    assert se3_inverse(Ts).shape == (2, 5, 4, 4)
    np.testing.assert_allclose(
        se3_compose(Ts, se3_inverse(Ts)), np.broadcast_to(np.eye(4), Ts.shape), atol=1e-14
    )
    np.testing.assert_allclose(
        relative_se3(Ts[:, :1], Ts)[:, 0], np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-14
    )
    assert se3_adjoint(Ts).shape == (2, 5, 6, 6) and se3_log(Ts).shape == (2, 5, 6)
