"""Hamilton quaternions stored ``(w, x, y, z)`` = the notes' ``a + bi + cj + dk`` (notes 1.3.2).

Errata 2 (rotation quaternion keeps its n_z term), 3 (product's last row ``ah + bg - cf + de``) and 4
(``q^-1 = q* / |q|^2``) are implemented. Vectorised over leading dimensions, ``float64`` out.
TUM / scipy store scalar-last ``(x, y, z, w)``: convert only at the boundary with
:func:`quat_wxyz_to_xyzw` / :func:`quat_xyzw_to_wxyz`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.rotations import ROTATION_TOL, is_rotation_matrix

FloatArray = NDArray[np.float64]

#: Below this angle between two quaternions (on S^3, radians) slerp falls back to normalised lerp:
#: there ``sin(t W) / sin(W) = t`` to within W^2 / 6 < 1e-16.
SLERP_LERP_THRESHOLD = 1e-8
# Below these the Taylor series replace ratios of small numbers (truncation error < 1e-30).
_SMALL_ANGLE = 1e-6


class QuaternionError(ValueError):
    """Bad input to a function of :mod:`slam_service.geometry.quaternion`."""


def _arr(x: ArrayLike, name: str, last: int) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != last:
        raise QuaternionError(f"{name} must have shape (..., {last}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise QuaternionError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return a


def _first_bad(mask: NDArray[np.bool_]) -> str:
    return str(tuple(int(i) for i in np.argwhere(mask)[0])) if mask.ndim else "()"


def quat_identity(shape: int | tuple[int, ...] = ()) -> FloatArray:
    """Identity quaternions ``(1, 0, 0, 0)`` of leading shape ``shape``."""
    lead = (shape,) if isinstance(shape, int) else tuple(shape)
    q = np.zeros((*lead, 4))
    q[..., 0] = 1.0
    return q


def quat_add(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Component-wise sum ``[a+e, b+f, c+g, d+h]`` (notes 1.3.2, quaternion addition)."""
    return _arr(q1, "q1", 4) + _arr(q2, "q2", 4)


def quat_multiply(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Hamilton product ``q1 ⊗ q2`` (notes 1.3.2 with errata 3: last row ``ah + bg - cf + de``)."""
    p, q = _arr(q1, "q1", 4), _arr(q2, "q2", 4)
    a, b, c, d = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    e, f, g, h = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            a * e - b * f - c * g - d * h,
            a * f + b * e + c * h - d * g,
            a * g - b * h + c * e + d * f,
            a * h + b * g - c * f + d * e,
        ],
        axis=-1,
    )


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate ``[a, -b, -c, -d]`` (notes 1.3.2)."""
    return _arr(q, "q", 4) * np.array([1.0, -1.0, -1.0, -1.0])


def quat_norm(q: ArrayLike) -> FloatArray:
    """Euclidean norm ``|q|`` over the last axis."""
    return np.asarray(np.linalg.norm(_arr(q, "q", 4), axis=-1))


def quat_inverse(q: ArrayLike) -> FloatArray:
    """General inverse ``q* / |q|^2`` (errata 4; equals the conjugate only for unit q)."""
    a = _arr(q, "q", 4)
    n2 = np.sum(a * a, axis=-1)
    small = n2 < np.finfo(np.float64).tiny
    if np.any(small):
        raise QuaternionError(f"q has zero norm (|q|^2 underflows) at index {_first_bad(small)}")
    return quat_conjugate(a) / n2[..., None]


def quat_normalize(q: ArrayLike) -> FloatArray:
    """``q / |q|``; raises QuaternionError for a zero quaternion."""
    a = _arr(q, "q", 4)
    n = np.linalg.norm(a, axis=-1)
    zero = n == 0.0
    if np.any(zero):
        raise QuaternionError(f"q has zero norm at index {_first_bad(zero)}; it has no direction")
    return a / n[..., None]


def quat_canonical(q: ArrayLike) -> FloatArray:
    """Sign convention ``w >= 0`` (q and -q are the same rotation); ties at w = 0 make the first
    non-zero of x, y, z positive (as scipy's ``canonical=True``). Does not normalise."""
    a = _arr(q, "q", 4)
    nonzero = a != 0.0
    first = np.argmax(nonzero, axis=-1)  # first non-zero component (0 when all are zero)
    lead = np.take_along_axis(a, first[..., None], axis=-1)[..., 0]
    return np.where((lead < 0.0)[..., None], -a, a) + 0.0


def quat_rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """Rotate v by q as ``q ⊗ [0, v] ⊗ q^-1`` (notes 1.3.2); a non-unit q rotates by ``q/|q|``."""
    qa = _arr(q, "q", 4)
    va = _arr(v, "v", 3)
    pure = np.concatenate([np.zeros((*va.shape[:-1], 1)), va], axis=-1)
    return quat_multiply(quat_multiply(qa, pure), quat_inverse(qa))[..., 1:]


def quat_from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> FloatArray:
    """``[cos(a/2), n sin(a/2)]`` with ``n = axis/|axis|`` (notes 1.3.2, errata 2); not canonicalised."""
    ax = _arr(axis, "axis", 3)
    ang = np.asarray(angle, dtype=np.float64)
    if not np.all(np.isfinite(ang)):
        raise QuaternionError("angle contains NaN or inf")
    n = np.linalg.norm(ax, axis=-1)
    zero = n == 0.0
    if np.any(zero):
        raise QuaternionError(f"axis has zero norm at index {_first_bad(zero)}")
    lead = np.broadcast_shapes(ax.shape[:-1], ang.shape)
    unit = np.broadcast_to(ax / n[..., None], (*lead, 3))
    half = np.broadcast_to(0.5 * ang, lead)
    return np.concatenate([np.cos(half)[..., None], unit * np.sin(half)[..., None]], axis=-1)


def quat_to_axis_angle(q: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(unit axis, angle in [0, pi]) of q (normalised, w >= 0); angle 0 gives axis (1, 0, 0)."""
    u = quat_canonical(quat_normalize(q))
    v = u[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, u[..., 0])
    safe = np.where(s > 0.0, s, 1.0)
    axis = np.where((s > 0.0)[..., None], v / safe[..., None], np.array([1.0, 0.0, 0.0]))
    return axis, angle


def quat_from_rotvec(rv: ArrayLike) -> FloatArray:
    """Quaternion ``[cos(|r|/2), r sin(|r|/2)/|r|]`` of a rotation vector (Taylor series near 0)."""
    r = _arr(rv, "rv", 3)
    th = np.linalg.norm(r, axis=-1)
    small = th < _SMALL_ANGLE
    safe = np.where(small, 1.0, th)
    th2 = th * th
    k = np.where(small, 0.5 - th2 / 48.0 + th2 * th2 / 3840.0, np.sin(0.5 * th) / safe)
    return np.concatenate([np.cos(0.5 * th)[..., None], r * k[..., None]], axis=-1)


def quat_to_rotvec(q: ArrayLike) -> FloatArray:
    """Rotation vector (angle in [0, pi] times axis) of q, normalised and w >= 0 (Taylor near 0)."""
    u = quat_canonical(quat_normalize(q))
    w, v = u[..., 0], u[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    small = s < _SMALL_ANGLE
    # 2 atan2(s, w) / s; where s is tiny (so w ~ 1) the series of atan(x)/x with x = s/w.
    w_safe = np.where(small, w, 1.0)
    x2 = (s / w_safe) ** 2
    k_small = (2.0 / w_safe) * (1.0 - x2 / 3.0 + x2 * x2 / 5.0)
    k = np.where(small, k_small, 2.0 * np.arctan2(s, w) / np.where(small, 1.0, s))
    return v * k[..., None]


def _matrix_to_quat(R: FloatArray) -> FloatArray:
    """Shepperd / Markley: the row of the symmetric K with the largest diagonal, normalised, w >= 0."""
    c = R
    tr = c[..., 0, 0] + c[..., 1, 1] + c[..., 2, 2]
    K = np.empty((*R.shape[:-2], 4, 4))
    K[..., 0, 0] = 1.0 + tr
    K[..., 1, 1] = 1.0 + 2.0 * c[..., 0, 0] - tr
    K[..., 2, 2] = 1.0 + 2.0 * c[..., 1, 1] - tr
    K[..., 3, 3] = 1.0 + 2.0 * c[..., 2, 2] - tr
    K[..., 0, 1] = K[..., 1, 0] = c[..., 2, 1] - c[..., 1, 2]
    K[..., 0, 2] = K[..., 2, 0] = c[..., 0, 2] - c[..., 2, 0]
    K[..., 0, 3] = K[..., 3, 0] = c[..., 1, 0] - c[..., 0, 1]
    K[..., 1, 2] = K[..., 2, 1] = c[..., 0, 1] + c[..., 1, 0]
    K[..., 1, 3] = K[..., 3, 1] = c[..., 0, 2] + c[..., 2, 0]
    K[..., 2, 3] = K[..., 3, 2] = c[..., 1, 2] + c[..., 2, 1]
    # Row i of K is 4 q_i q: the largest diagonal (max of trace, C00, C11, C22) divides by the
    # largest |q_i| >= 1/2, so no cancellation.
    i = np.argmax(np.diagonal(K, axis1=-2, axis2=-1), axis=-1)
    row = np.take_along_axis(K, i[..., None, None], axis=-2)[..., 0, :]
    return quat_canonical(row / np.linalg.norm(row, axis=-1, keepdims=True))


def quat_from_matrix(C: ArrayLike, tol: float = ROTATION_TOL) -> FloatArray:
    """Unit quaternion (w >= 0) of a rotation matrix, Shepperd's method as in Markley (2008).

    ``C`` must be a rotation within ``tol`` (see :func:`~slam_service.geometry.rotations.project_to_so3`).
    """
    R = np.asarray(C, dtype=np.float64)
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise QuaternionError(f"C must have shape (..., 3, 3), got {R.shape}")
    if not np.all(np.isfinite(R)):
        raise QuaternionError("C contains NaN or inf")
    ok = is_rotation_matrix(R, tol)
    if not np.all(ok):
        raise QuaternionError(f"C at index {_first_bad(~ok)} is not a rotation matrix within tol={tol}")
    return _matrix_to_quat(R)


def quat_to_matrix(q: ArrayLike) -> FloatArray:
    """Rotation matrix of ``q/|q|`` (the matrix of ``v -> q ⊗ [0, v] ⊗ q^-1``, notes 1.3.2)."""
    u = quat_normalize(q)
    w, x, y, z = u[..., 0], u[..., 1], u[..., 2], u[..., 3]
    C = np.empty((*u.shape[:-1], 3, 3))
    C[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    C[..., 0, 1] = 2.0 * (x * y - w * z)
    C[..., 0, 2] = 2.0 * (x * z + w * y)
    C[..., 1, 0] = 2.0 * (x * y + w * z)
    C[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    C[..., 1, 2] = 2.0 * (y * z - w * x)
    C[..., 2, 0] = 2.0 * (x * z - w * y)
    C[..., 2, 1] = 2.0 * (y * z + w * x)
    C[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return C


def quat_slerp(q0: ArrayLike, q1: ArrayLike, t: ArrayLike) -> FloatArray:
    """Spherical linear interpolation from q0 (t = 0) to q1 (t = 1) along the shorter arc.

    q0, q1 are normalised; q1 is negated when ``q0 . q1 < 0``. q0[..., :], q1[..., :] and t broadcast
    over the leading dimensions. Below ``SLERP_LERP_THRESHOLD`` the normalised lerp is used.
    """
    a = quat_normalize(q0)
    b = quat_normalize(q1)
    tt = np.asarray(t, dtype=np.float64)
    if not np.all(np.isfinite(tt)):
        raise QuaternionError("t contains NaN or inf")
    b = np.where((np.sum(a * b, axis=-1) < 0.0)[..., None], -b, b)
    # Angle between a and b on S^3, accurate for small and large angles (unlike arccos(a . b)).
    omega = 2.0 * np.arctan2(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    omega, tt = np.broadcast_arrays(omega, tt)
    small = omega < SLERP_LERP_THRESHOLD
    sin_om = np.where(small, 1.0, np.sin(omega))
    k0 = np.where(small, 1.0 - tt, np.sin((1.0 - tt) * omega) / sin_om)
    k1 = np.where(small, tt, np.sin(tt * omega) / sin_om)
    out = k0[..., None] * a + k1[..., None] * b
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def quat_wxyz_to_xyzw(q: ArrayLike) -> FloatArray:
    """Scalar-first ``(w, x, y, z)`` to scalar-last ``(x, y, z, w)`` (TUM, scipy)."""
    a = _arr(q, "q", 4)
    return np.concatenate([a[..., 1:], a[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q: ArrayLike) -> FloatArray:
    """Scalar-last ``(x, y, z, w)`` (TUM, scipy) to scalar-first ``(w, x, y, z)``."""
    a = _arr(q, "q", 4)
    return np.concatenate([a[..., 3:], a[..., :3]], axis=-1)
