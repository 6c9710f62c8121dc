"""SO(3) and SE(3): hat/vee, exponential and logarithm maps, Jacobians, poses (notes 1.3; DESIGN
"Conventions").

A pose ``T_a_b`` (4x4) maps coordinates in b to a: ``p_a = T_a_b @ p_b``. Twists are ``(..., 6)``
ordered ``(omega, v)`` (rotation first), as gtsam's ``Pose3.Expmap`` / ``Logmap`` / ``AdjointMap``.
Vectorised over leading dimensions, ``float64`` out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.quaternion import _matrix_to_quat, quat_to_rotvec
from slam_service.geometry.rotations import ROTATION_TOL, is_rotation_matrix

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Below this angle (rad) ratios such as sin(t)/t use their Taylor series (truncation error < 1e-30).
_SMALL_ANGLE = 1e-6
# so3_log switches to the quaternion route when cos(angle) < this (angle > 2 pi / 3): there the axis
# from the skew part, divided by sin(angle), would lose digits as the angle nears pi.
_LOG_QUAT_COS = -0.5


class LieError(ValueError):
    """Bad input to a function of :mod:`slam_service.geometry.lie`."""


def _arr(x: ArrayLike, name: str, tail: tuple[int, ...]) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < len(tail) or a.shape[a.ndim - len(tail) :] != tail:
        raise LieError(f"{name} must have shape (..., {', '.join(map(str, tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise LieError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return a


def _first_bad(mask: BoolArray) -> str:
    return str(tuple(int(i) for i in np.argwhere(mask)[0])) if mask.ndim else "()"


def _check_so3(C: FloatArray, name: str, tol: float) -> None:
    ok = is_rotation_matrix(C, tol)
    if not np.all(ok):
        raise LieError(f"{name} at index {_first_bad(~ok)} is not a rotation matrix within tol={tol}")


def _check_se3(T: FloatArray, name: str, tol: float) -> None:
    ok = is_se3(T, tol)
    if not np.all(ok):
        raise LieError(
            f"{name} at index {_first_bad(~ok)} is not in SE(3) (rotation block within tol={tol}, "
            "last row exactly (0, 0, 0, 1))"
        )


def hat(v: ArrayLike) -> FloatArray:
    """Skew-symmetric matrix ``[v]x`` with ``hat(v) @ u = v x u``: (..., 3) -> (..., 3, 3)."""
    a = _arr(v, "v", (3,))
    S = np.zeros((*a.shape[:-1], 3, 3))
    S[..., 0, 1], S[..., 0, 2] = -a[..., 2], a[..., 1]
    S[..., 1, 0], S[..., 1, 2] = a[..., 2], -a[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -a[..., 1], a[..., 0]
    return S


def vee(S: ArrayLike, tol: float = 1e-9) -> FloatArray:
    """Inverse of :func:`hat`: (..., 3, 3) -> (..., 3); S must be skew within ``tol * (1 + max|S|)``."""
    M = _arr(S, "S", (3, 3))
    asym = np.abs(M + np.swapaxes(M, -1, -2)).max(axis=(-2, -1))
    bad = asym > tol * (1.0 + np.abs(M).max(axis=(-2, -1)))
    if np.any(bad):
        raise LieError(
            f"S at index {_first_bad(np.asarray(bad))} is not skew-symmetric (|S + S^T| too large)"
        )
    return 0.5 * np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], axis=-1
    )


def _coefficients(theta: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``A = sin t / t``, ``B = (1 - cos t) / t^2``, ``D = (t - sin t) / t^3``, stable at t -> 0."""
    small = theta < _SMALL_ANGLE
    th = np.where(small, 1.0, theta)
    t2 = theta * theta
    A = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(th) / th)
    # 1 - cos t = 2 sin^2(t/2): no cancellation for small t.
    B = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 0.5 * (np.sin(0.5 * th) / (0.5 * th)) ** 2)
    D_series = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    D = np.where(theta < 1e-3, D_series, (th - np.sin(th)) / (th * th * th))
    return A, B, D


def so3_exp(phi: ArrayLike) -> FloatArray:
    """Rotation matrix ``exp([phi]x) = I + A [phi]x + B [phi]x^2`` (Rodrigues; series near 0)."""
    p = _arr(phi, "phi", (3,))
    A, B, _ = _coefficients(np.linalg.norm(p, axis=-1))
    K = hat(p)
    return np.eye(3) + A[..., None, None] * K + B[..., None, None] * (K @ K)


def so3_log(C: ArrayLike, tol: float = ROTATION_TOL) -> FloatArray:
    """Rotation vector (angle in [0, pi]) of C: from the skew part for angles below 2pi/3, and via the
    quaternion (Shepperd) above, which stays accurate up to pi. At exactly pi the sign is that of
    the canonical quaternion (first non-zero component of the axis positive)."""
    R = _arr(C, "C", (3, 3))
    _check_so3(R, "C", tol)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    cos_t = np.clip(0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0), -1.0, 1.0)
    sin_t = 0.5 * np.linalg.norm(w, axis=-1)
    theta = np.arctan2(sin_t, cos_t)
    small = theta < _SMALL_ANGLE
    t2 = theta * theta
    # theta / (2 sin theta) times w = 2 sin(theta) axis.
    k = np.where(
        small,
        0.5 * (1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0),
        theta / np.where(small | (sin_t == 0.0), 1.0, 2.0 * sin_t),
    )
    out = w * k[..., None]
    near_pi = cos_t < _LOG_QUAT_COS
    if np.any(near_pi):
        out[near_pi] = quat_to_rotvec(_matrix_to_quat(R[near_pi]))
    return out


def so3_left_jacobian(phi: ArrayLike) -> FloatArray:
    """Left Jacobian ``J_l = I + B [phi]x + D [phi]x^2`` of SO(3): ``exp(phi + d) ~ exp(J_l d) exp(phi)``."""
    p = _arr(phi, "phi", (3,))
    _, B, D = _coefficients(np.linalg.norm(p, axis=-1))
    K = hat(p)
    return np.eye(3) + B[..., None, None] * K + D[..., None, None] * (K @ K)


def so3_left_jacobian_inv(phi: ArrayLike) -> FloatArray:
    """``J_l^-1 = I - [phi]x / 2 + E [phi]x^2``, ``E = 1/t^2 - cot(t/2) / (2t)``; singular at t = 2 pi k."""
    p = _arr(phi, "phi", (3,))
    theta = np.linalg.norm(p, axis=-1)
    s_half = np.sin(0.5 * theta)
    singular = (theta > 1.0) & (np.abs(s_half) < 1e-9)
    if np.any(singular):
        raise LieError(f"phi at index {_first_bad(np.asarray(singular))} has angle 2 pi k: J_l is singular")
    small = theta < 1e-3
    th = np.where(small, 1.0, theta)
    t2 = theta * theta
    E = np.where(
        small,
        1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0,
        1.0 / (th * th) - np.cos(0.5 * th) / (np.where(small, 1.0, s_half) * 2.0 * th),
    )
    K = hat(p)
    return np.eye(3) - 0.5 * K + E[..., None, None] * (K @ K)


def make_se3(R: ArrayLike, t: ArrayLike, tol: float = ROTATION_TOL) -> FloatArray:
    """4x4 pose ``[[R, t], [0, 1]]``; R (..., 3, 3) must be a rotation within tol, t (..., 3)."""
    Ra = _arr(R, "R", (3, 3))
    ta = _arr(t, "t", (3,))
    _check_so3(Ra, "R", tol)
    lead = np.broadcast_shapes(Ra.shape[:-2], ta.shape[:-1])
    T = np.zeros((*lead, 4, 4))
    T[..., :3, :3] = Ra
    T[..., :3, 3] = ta
    T[..., 3, 3] = 1.0
    return T


def is_se3(T: ArrayLike, tol: float = ROTATION_TOL) -> BoolArray:
    """True where the rotation block is a rotation within tol and the last row is exactly (0, 0, 0, 1)."""
    M = np.asarray(T, dtype=np.float64)
    if M.ndim < 2 or M.shape[-2:] != (4, 4):
        raise LieError(f"T must have shape (..., 4, 4), got {M.shape}")
    bottom = np.all(M[..., 3, :] == np.array([0.0, 0.0, 0.0, 1.0]), axis=-1)
    finite = np.all(np.isfinite(M[..., :3, 3]), axis=-1)
    return np.asarray(is_rotation_matrix(M[..., :3, :3], tol) & bottom & finite)


def se3_inverse(T: ArrayLike, tol: float = ROTATION_TOL, *, check: bool = True) -> FloatArray:
    """Closed-form inverse ``[[R^T, -R^T t], [0, 1]]``; T must be in SE(3) (see :func:`is_se3`).
    ``check=False`` skips that test for a caller that just made T rigid (it costs more than the inverse)."""
    M = _arr(T, "T", (4, 4))
    if check:
        _check_se3(M, "T", tol)
    Rt = np.swapaxes(M[..., :3, :3], -1, -2)
    out = np.zeros_like(M)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ M[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def se3_compose(T1: ArrayLike, T2: ArrayLike) -> FloatArray:
    """``T1 @ T2`` (e.g. ``T_a_c = T_a_b @ T_b_c``), leading dimensions broadcast."""
    return _arr(T1, "T1", (4, 4)) @ _arr(T2, "T2", (4, 4))


def relative_se3(T_a: ArrayLike, T_b: ArrayLike) -> FloatArray:
    """Relative pose ``T_a^-1 @ T_b`` (e.g. ``T_w_a``, ``T_w_b`` -> ``T_a_b``)."""
    return se3_inverse(T_a) @ _arr(T_b, "T_b", (4, 4))


def transform_points(T: ArrayLike, p: ArrayLike) -> FloatArray:
    """``R p + t`` for a pose (or any affine 4x4 with last row (0, 0, 0, 1)).

    If ``p.ndim == T.ndim``, p is (..., N, 3): N points per pose. Otherwise p is (..., 3) and its
    leading dimensions broadcast against T's (one point per pose, or one pose for all points).
    """
    M = _arr(T, "T", (4, 4))
    P = _arr(p, "p", (3,))
    if np.any(M[..., 3, :] != np.array([0.0, 0.0, 0.0, 1.0])):
        raise LieError("T's last row must be exactly (0, 0, 0, 1)")
    R, t = M[..., :3, :3], M[..., :3, 3]
    if P.ndim == M.ndim:
        return P @ np.swapaxes(R, -1, -2) + t[..., None, :]
    return (R @ P[..., None])[..., 0] + t


def se3_exp(xi: ArrayLike) -> FloatArray:
    """Exponential map of a twist ``(omega, v)``: ``[[exp(omega), J_l(omega) v], [0, 1]]`` (= gtsam
    ``Pose3.Expmap``)."""
    x = _arr(xi, "xi", (6,))
    omega, v = x[..., :3], x[..., 3:]
    T = np.zeros((*x.shape[:-1], 4, 4))
    T[..., :3, :3] = so3_exp(omega)
    T[..., :3, 3] = (so3_left_jacobian(omega) @ v[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def se3_log(T: ArrayLike, tol: float = ROTATION_TOL) -> FloatArray:
    """Twist ``(omega, v)`` with ``se3_exp(xi) = T``: ``omega = so3_log(R)``, ``v = J_l^-1(omega) t``
    (= gtsam ``Pose3.Logmap``)."""
    M = _arr(T, "T", (4, 4))
    _check_se3(M, "T", tol)
    omega = so3_log(M[..., :3, :3], tol)
    v = (so3_left_jacobian_inv(omega) @ M[..., :3, 3, None])[..., 0]
    return np.concatenate([omega, v], axis=-1)


def se3_adjoint(T: ArrayLike) -> FloatArray:
    """6x6 adjoint ``[[R, 0], [[t]x R, R]]`` in (omega, v) order: ``T exp(xi) T^-1 = exp(Ad_T xi)``
    (= gtsam ``Pose3.AdjointMap``)."""
    M = _arr(T, "T", (4, 4))
    R, t = M[..., :3, :3], M[..., :3, 3]
    A = np.zeros((*M.shape[:-2], 6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = hat(t) @ R
    return A


def se3_covariance_through(C: ArrayLike, T_c_b: ArrayLike) -> FloatArray:
    """Covariance (6x6, (omega, v), right perturbation) of T_w_b = T_w_c T_c_b given that of T_w_c: a
    perturbation T_w_c exp(xi) is T_w_b exp(Ad(T_b_c) xi), so C_b = Ad(T_b_c) C Ad(T_b_c)^T."""
    A = se3_adjoint(se3_inverse(T_c_b))
    return np.asarray(A @ _arr(C, "C", (6, 6)) @ np.swapaxes(A, -1, -2), dtype=np.float64)
