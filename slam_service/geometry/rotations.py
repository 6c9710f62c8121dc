"""Rotation matrices and ZYX (yaw, pitch, roll) Euler angles (method notes 1.3, 1.3.1; DESIGN errata 1, 14).

All functions are vectorised over leading dimensions and return ``float64``. A rotation matrix
``C_a_b`` maps coordinates in b to coordinates in a: ``p_a = C_a_b @ p_b`` (errata 1).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Default tolerance of :func:`is_rotation_matrix` (max |C^T C - I| and |det C - 1|).
ROTATION_TOL = 1e-6
#: Default gimbal-lock tolerance of :func:`matrix_to_euler_zyx`, in radians of ``pi/2 - |pitch|``.
GIMBAL_LOCK_TOL = 1e-9


class RotationError(ValueError):
    """Bad input to a function of :mod:`slam_service.geometry.rotations`."""


def _finite(x: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise RotationError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return a


def _matrices(C: ArrayLike, name: str = "C") -> FloatArray:
    a = _finite(C, name)
    if a.ndim < 2 or a.shape[-2:] != (3, 3):
        raise RotationError(f"{name} must have shape (..., 3, 3), got {a.shape}")
    return a


def _check_rotation(C: FloatArray, name: str, tol: float) -> None:
    ok = is_rotation_matrix(C, tol)
    if not np.all(ok):
        idx = tuple(int(i) for i in np.argwhere(~ok)[0]) if ok.ndim else ()
        raise RotationError(
            f"{name}{list(idx) if idx else ''} is not a rotation matrix within tol={tol} "
            "(|C^T C - I| or |det C - 1| too large; see project_to_so3)"
        )


def _wrap_pi(a: FloatArray) -> FloatArray:
    """Map atan2 output from [-pi, pi] to (-pi, pi] and -0.0 to 0.0 (errata 14)."""
    return np.where(a <= -np.pi, np.pi, a) + 0.0


def C_x(phi: ArrayLike) -> FloatArray:
    """Elementary rotation about x by ``phi`` (roll), notes 1.3.1: (...,) -> (..., 3, 3)."""
    a = _finite(phi, "phi")
    c, s = np.cos(a), np.sin(a)
    C = np.zeros((*a.shape, 3, 3))
    C[..., 0, 0] = 1.0
    C[..., 1, 1], C[..., 1, 2] = c, -s
    C[..., 2, 1], C[..., 2, 2] = s, c
    return C


def C_y(theta: ArrayLike) -> FloatArray:
    """Elementary rotation about y by ``theta`` (pitch), notes 1.3.1: (...,) -> (..., 3, 3)."""
    a = _finite(theta, "theta")
    c, s = np.cos(a), np.sin(a)
    C = np.zeros((*a.shape, 3, 3))
    C[..., 1, 1] = 1.0
    C[..., 0, 0], C[..., 0, 2] = c, s
    C[..., 2, 0], C[..., 2, 2] = -s, c
    return C


def C_z(psi: ArrayLike) -> FloatArray:
    """Elementary rotation about z by ``psi`` (yaw), notes 1.3.1: (...,) -> (..., 3, 3)."""
    a = _finite(psi, "psi")
    c, s = np.cos(a), np.sin(a)
    C = np.zeros((*a.shape, 3, 3))
    C[..., 2, 2] = 1.0
    C[..., 0, 0], C[..., 0, 1] = c, -s
    C[..., 1, 0], C[..., 1, 1] = s, c
    return C


def euler_zyx_to_matrix(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> FloatArray:
    """``C = C_z(yaw) C_y(pitch) C_x(roll)`` (notes 1.3.1); the three inputs broadcast together."""
    y, p, r = np.broadcast_arrays(_finite(yaw, "yaw"), _finite(pitch, "pitch"), _finite(roll, "roll"))
    return C_z(y) @ C_y(p) @ C_x(r)


def matrix_to_euler_zyx(
    C: ArrayLike, gimbal_tol: float = GIMBAL_LOCK_TOL, tol: float = ROTATION_TOL
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(yaw, pitch, roll) with ``C = C_z(yaw) C_y(pitch) C_x(roll)`` (notes 1.3.1, errata 14).

    yaw, roll in (-pi, pi], pitch in [-pi/2, pi/2]. Where ``pi/2 - |pitch| <= gimbal_tol`` (gimbal
    lock) only yaw - roll (pitch = +pi/2) or yaw + roll (pitch = -pi/2) is defined: roll is 0 and
    yaw carries the whole angle. Elsewhere roll is computed from the well-conditioned entries of
    ``C_z(yaw)^T C`` so the angles reproduce C to rounding even close to the singularity.
    ``C`` must be a rotation within ``tol`` (RotationError otherwise).
    """
    R = _matrices(C)
    _check_rotation(R, "C", tol)
    c_pitch = np.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = np.arctan2(-R[..., 2, 0], c_pitch)
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    cy, sy = np.cos(yaw), np.sin(yaw)
    # Row 1 of C_z(yaw)^T C = C_y C_x is (0, cos roll, -sin roll) for any pitch.
    roll = np.arctan2(sy * R[..., 0, 2] - cy * R[..., 1, 2], cy * R[..., 1, 1] - sy * R[..., 0, 1])
    locked = np.abs(pitch) >= np.pi / 2 - gimbal_tol
    # With roll = 0, C = C_z(yaw) C_y(pitch), so C01 = -sin(yaw), C11 = cos(yaw) for either sign.
    yaw_locked = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    yaw = np.where(locked, yaw_locked, yaw)
    roll = np.where(locked, 0.0, roll)
    return _wrap_pi(yaw), pitch + 0.0, _wrap_pi(roll)


def is_gimbal_lock(C: ArrayLike, tol: float = GIMBAL_LOCK_TOL) -> BoolArray:
    """True where ``pi/2 - |pitch| <= tol`` for the ZYX angles of C (notes 1.3.1, errata 14)."""
    R = _matrices(C)
    pitch = np.arctan2(-R[..., 2, 0], np.hypot(R[..., 0, 0], R[..., 1, 0]))
    return np.asarray(np.abs(pitch) >= np.pi / 2 - tol)


def is_rotation_matrix(C: ArrayLike, tol: float = ROTATION_TOL) -> BoolArray:
    """True where ``max|C^T C - I| <= tol`` and ``|det C - 1| <= tol`` (notes 1.3); NaN gives False.

    Returns a bool array of the leading shape (0-d for one matrix).
    """
    R = np.asarray(C, dtype=np.float64)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise RotationError(f"C must have shape (..., 3, 3), got {R.shape}")
    with np.errstate(invalid="ignore"):  # NaN input: comparisons below give False
        err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
        det = np.linalg.det(R)
    return np.asarray((err <= tol) & (np.abs(det - 1.0) <= tol))


def project_to_so3(M: ArrayLike) -> FloatArray:
    """Nearest rotation to M in the Frobenius norm, ``U diag(1, 1, det(U V^T)) V^T`` from the SVD.

    Unique when M has rank >= 2 (for rank-deficient M one of the nearest rotations is returned).
    """
    A = _matrices(M, "M")
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt
