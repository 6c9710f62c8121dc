"""Triangulation (notes 7.3): midpoint of two rays, linear DLT over n views, nonlinear refinement of
the reprojection error (Levenberg-Marquardt with the camera's analytic Jacobian; errata 9, 10), and an
exit code for each way a point can fail.

Poses are ``T_c_w`` (p_c = R_c_w p_w + t_c_w, errata 5). All functions are vectorised over a leading
batch of points; a single point has batch shape ().
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
StatusArray = NDArray[np.int8]

DEFAULT_MIN_PARALLAX_RAD = math.radians(1.0)
DEFAULT_MAX_REPROJECTION_ERROR_PX = 2.0
# DLT: the homogeneous solution is not unique when the second-smallest singular value of the
# (row-scaled) design matrix is this small relative to the largest (e.g. all views share one centre).
_DLT_RANK_TOL = 1e-9


class TriangulationError(ValueError):
    """Inputs of a triangulation function with the wrong shape or values."""


class TriangulationStatus(IntEnum):
    """Exit code of one triangulated point, in order of precedence (the first that applies wins)."""

    OK = 0
    ILL_CONDITIONED = 1  # no unique solution (rank-deficient system, point at infinity, non-finite)
    BEHIND_CAMERA = 2  # depth <= 0 in some view (errata 5)
    LOW_PARALLAX = 3  # largest angle between the viewing rays below the threshold
    HIGH_REPROJECTION_ERROR = 4  # some error above the threshold


@dataclass(frozen=True)
class TriangulationResult:
    """Points (..., 3) in the world frame, status codes (...,), per-view errors (..., n) and the
    parallax (...,) in radians (largest angle between two viewing rays at the point).

    Units of ``errors``: radians (angle between a ray and the direction to the point) for the midpoint,
    the input's units for the DLT, pixels for ``refine_point`` / ``triangulate``.
    """

    points: FloatArray
    status: StatusArray
    errors: FloatArray
    parallax: FloatArray

    @property
    def ok(self) -> BoolArray:
        """Mask of points with status OK."""
        return np.asarray(self.status == TriangulationStatus.OK, dtype=np.bool_)

    def status_at(self, *index: int) -> TriangulationStatus:
        """The status of one point as the enum (``result.status_at()`` for a single point)."""
        return TriangulationStatus(int(self.status[index]))


def _vec(a: ArrayLike, dim: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != dim:
        raise TriangulationError(f"{name} must have shape (..., {dim}), got {arr.shape}")
    return arr


def _classify(
    ill: BoolArray,
    behind: BoolArray,
    parallax: FloatArray,
    errors: FloatArray,
    min_parallax: float,
    max_error: float,
) -> StatusArray:
    """Status codes by precedence: ill-conditioned, behind, low parallax, high error, OK."""
    status = np.full(parallax.shape, TriangulationStatus.OK, dtype=np.int8)
    high = ~np.all(errors <= max_error, axis=-1) if errors.shape[-1] else np.zeros(parallax.shape, bool)
    for mask, code in (
        (high, TriangulationStatus.HIGH_REPROJECTION_ERROR),
        (~(parallax >= min_parallax), TriangulationStatus.LOW_PARALLAX),
        (behind, TriangulationStatus.BEHIND_CAMERA),
        (ill, TriangulationStatus.ILL_CONDITIONED),
    ):
        status = np.where(mask, np.int8(code), status).astype(np.int8)
    return status


def _max_parallax(rays: FloatArray) -> FloatArray:
    """Largest pairwise angle between rays (..., n, 3) (atan2 form: accurate at small angles)."""
    cross = np.linalg.norm(np.cross(rays[..., :, None, :], rays[..., None, :, :]), axis=-1)
    dot = np.einsum("...id,...jd->...ij", rays, rays)
    angles = np.arctan2(cross, dot)
    return np.asarray(np.max(angles, axis=(-1, -2)), dtype=np.float64)


def triangulate_midpoint(
    o1: ArrayLike,
    d1: ArrayLike,
    o2: ArrayLike,
    d2: ArrayLike,
    *,
    min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD,
    max_angle_error_rad: float = math.inf,
) -> TriangulationResult:
    """Midpoint of the closest points of the rays o1 + s d1 and o2 + t d2 (notes 7.3), vectorised over
    leading dimensions. BEHIND_CAMERA when s <= 0 or t <= 0; parallel rays give NaN, LOW_PARALLAX."""
    O1, D1, O2, D2 = (_vec(v, 3, n) for v, n in ((o1, "o1"), (d1, "d1"), (o2, "o2"), (d2, "d2")))
    O1, D1, O2, D2 = np.broadcast_arrays(O1, D1, O2, D2)
    # Minimise |o1 + s d1 - o2 - t d2|^2: the normal equations [[a, -b], [b, -c]] [s, t] = [-d, -e].
    w0 = O1 - O2
    a = np.sum(D1 * D1, axis=-1)
    b = np.sum(D1 * D2, axis=-1)
    c = np.sum(D2 * D2, axis=-1)
    d = np.sum(D1 * w0, axis=-1)
    e = np.sum(D2 * w0, axis=-1)
    denom = a * c - b * b  # = |d1 x d2|^2 >= 0, zero for parallel rays
    zero_direction = ~(a > 0) | ~(c > 0) | ~np.isfinite(a * c)
    degenerate = zero_direction | ~(denom > 1e-300 * a * c)
    safe = np.where(degenerate, 1.0, denom)
    s = np.where(degenerate, np.nan, (b * e - c * d) / safe)
    t = np.where(degenerate, np.nan, (a * e - b * d) / safe)
    p1 = O1 + s[..., None] * D1
    p2 = O2 + t[..., None] * D2
    points = 0.5 * (p1 + p2)
    with np.errstate(invalid="ignore"):
        u1 = D1 / np.sqrt(a)[..., None]
        u2 = D2 / np.sqrt(c)[..., None]
        parallax = np.arctan2(np.linalg.norm(np.cross(u1, u2), axis=-1), np.sum(u1 * u2, axis=-1))
        errors = np.stack(
            [_angle_between(points - O1, D1), _angle_between(points - O2, D2)],
            axis=-1,
        )
    behind = ~degenerate & ~((s > 0) & (t > 0))
    ill = zero_direction | (~np.all(np.isfinite(points), axis=-1) & ~degenerate)
    status = _classify(
        ill, behind, np.where(degenerate, 0.0, parallax), errors, min_parallax_rad, max_angle_error_rad
    )
    return TriangulationResult(points=points, status=status, errors=errors, parallax=parallax)


def _angle_between(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.asarray(
        np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1)), dtype=np.float64
    )


def _projections(views: ArrayLike) -> FloatArray:
    """(..., n, 3, 4) projection matrices from (..., n, 4, 4) poses T_c_w or (..., n, 3, 4) matrices."""
    V = np.asarray(views, dtype=np.float64)
    if V.ndim < 3 or V.shape[-2:] not in ((4, 4), (3, 4)):
        raise TriangulationError(f"views must be (..., n, 4, 4) T_c_w or (..., n, 3, 4) P, got {V.shape}")
    return V[..., :3, :]


def _centres(P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Camera centres C (P [C, 1] = 0) and sign(det M) of P = [M | p4] (H&Z 6.2.3: depth sign)."""
    M, p4 = P[..., :3], P[..., 3]
    det = np.linalg.det(M)
    if not np.all(np.abs(det) > 0.0):
        raise TriangulationError("a projection matrix has a singular left 3x3 block (camera at infinity)")
    C = -np.linalg.solve(M, p4[..., None])[..., 0]
    return np.asarray(C, dtype=np.float64), np.asarray(np.sign(det), dtype=np.float64)


def _view_geometry(P: FloatArray, X: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Depths (..., n) (signed, H&Z 6.2.3) and parallax (...,) of points X (..., 3) in views P."""
    C, sign = _centres(P)
    Xh = np.concatenate([X, np.ones((*X.shape[:-1], 1))], axis=-1)
    w = np.einsum("...nj,...j->...n", P[..., 2, :], Xh)
    depth = sign * w / np.linalg.norm(P[..., 2, :3], axis=-1)
    rays = X[..., None, :] - C
    return depth, _max_parallax(rays)


def triangulate_dlt(
    views: ArrayLike,
    points: ArrayLike,
    *,
    min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD,
    max_error: float = math.inf,
) -> TriangulationResult:
    """Linear (DLT) triangulation over n >= 2 views: x P_3 - P_1 = 0, y P_3 - P_2 = 0, solved by SVD.

    ``views`` are T_c_w (n, 4, 4) with normalised image coordinates ``points`` (..., n, 2), or
    projection matrices P (n, 3, 4) (e.g. K [R | t] with pixels). Errors are in the units of ``points``.
    """
    P = _projections(views)
    x = _vec(points, 2, "points")
    if x.ndim < 2 or x.shape[-2] < 2:
        raise TriangulationError(f"points must be (..., n, 2) with n >= 2 views, got {x.shape}")
    if P.shape[-3] != x.shape[-2]:
        raise TriangulationError(f"{P.shape[-3]} views but points for {x.shape[-2]} views")
    P = np.broadcast_to(P, (*x.shape[:-2], *P.shape[-3:]))
    rows = np.stack(
        [x[..., 0, None] * P[..., 2, :] - P[..., 0, :], x[..., 1, None] * P[..., 2, :] - P[..., 1, :]],
        axis=-2,
    )  # (..., n, 2, 4)
    A = rows.reshape(*rows.shape[:-3], -1, 4)
    finite = np.all(np.isfinite(A), axis=(-1, -2))
    A = np.where(finite[..., None, None], A, 0.0)
    _u, sv, vt = np.linalg.svd(A)
    Xh = vt[..., -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[..., :3] / Xh[..., 3:]
    ill = ~finite | ~(sv[..., -2] > _DLT_RANK_TOL * sv[..., 0]) | ~(np.abs(Xh[..., 3]) > 1e-14)
    X = np.where(ill[..., None], np.nan, X)
    depth, parallax = _view_geometry(P, np.where(ill[..., None], 0.0, X))
    proj = np.einsum("...nij,...j->...ni", P, np.concatenate([X, np.ones((*X.shape[:-1], 1))], axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = np.linalg.norm(proj[..., :2] / proj[..., 2:] - x, axis=-1)
    behind = ~np.all(depth > 0.0, axis=-1)
    status = _classify(ill, behind, parallax, errors, min_parallax_rad, max_error)
    return TriangulationResult(points=X, status=status, errors=errors, parallax=parallax)


def _residuals(
    camera: CameraModel, R: FloatArray, t: FloatArray, X: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """r = z - h(X) (..., n, 2), J = -dh/dX (..., n, 2, 3) (errata 9) and the depths (..., n)."""
    p_c = np.einsum("...nij,...j->...ni", R, X) + t
    pixels, J_c = camera.project_jacobian(p_c)
    J = -np.einsum("...ij,...jk->...ik", J_c, R)
    return z - pixels, J, p_c[..., 2]


def refine_point(
    camera: CameraModel,
    T_c_w: ArrayLike,
    pixels: ArrayLike,
    point0: ArrayLike,
    *,
    max_iterations: int = 30,
    min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD,
    max_reprojection_error_px: float = DEFAULT_MAX_REPROJECTION_ERROR_PX,
) -> TriangulationResult:
    """Minimise the reprojection error sum |z_i - h_i(X)|^2 over X by Levenberg-Marquardt (notes 6.2):
    (J^T J + mu I) dx = -J^T r with r = z - h(X), J = -dh/dX (errata 9); mu shrinks after a step that
    lowers the cost and grows after one that does not (errata 10).

    T_c_w (n, 4, 4) or (..., n, 4, 4), pixels (..., n, 2) observed by ``camera``, point0 (..., 3).
    """
    T = np.asarray(T_c_w, dtype=np.float64)
    if T.ndim < 3 or T.shape[-2:] != (4, 4):
        raise TriangulationError(f"T_c_w must be (..., n, 4, 4), got {T.shape}")
    z = _vec(pixels, 2, "pixels")
    X = _vec(point0, 3, "point0").copy()
    if z.ndim < 2 or z.shape[-2] != T.shape[-3] or z.shape[:-2] != X.shape[:-1]:
        raise TriangulationError(
            f"shapes do not match: T_c_w {T.shape}, pixels {z.shape} (..., n, 2), point0 {X.shape} (..., 3)"
        )
    if max_iterations < 1:
        raise TriangulationError(f"max_iterations must be >= 1, got {max_iterations}")
    batch = X.shape[:-1]
    R = np.broadcast_to(T[..., :3, :3], (*batch, *T.shape[-3:-2], 3, 3))
    t = np.broadcast_to(T[..., :3, 3], (*batch, T.shape[-3], 3))

    def cost_of(r: FloatArray) -> FloatArray:
        c = np.sum(r * r, axis=(-1, -2))
        return np.where(np.isfinite(c), c, np.inf)

    r, J, _ = _residuals(camera, R, t, X, z)
    cost = cost_of(r)
    H = np.einsum("...nki,...nkj->...ij", J, J)
    diag = np.einsum("...ii->...i", H)
    mu = 1e-3 * np.where(np.isfinite(diag).all(axis=-1), diag.max(axis=-1, initial=0.0), 1.0)
    active = np.isfinite(cost) & (cost > 0.0)
    eye = np.eye(3)
    for _ in range(max_iterations):
        if not active.any():
            break
        H = np.einsum("...nki,...nkj->...ij", J, J)
        g = np.einsum("...nki,...nk->...i", J, r)
        Hs = np.where(np.isfinite(H), H, 0.0) + mu[..., None, None] * eye
        gs = np.where(np.isfinite(g), g, 0.0)
        dx = -np.linalg.solve(Hs, gs[..., None])[..., 0]
        X_new = np.where(active[..., None], X + dx, X)
        r_new, J_new, _ = _residuals(camera, R, t, X_new, z)
        cost_new = cost_of(r_new)
        accept = active & (cost_new < cost)
        X = np.where(accept[..., None], X_new, X)
        r = np.where(accept[..., None, None], r_new, r)
        J = np.where(accept[..., None, None, None], J_new, J)
        small_step = np.linalg.norm(dx, axis=-1) <= 1e-12 * (1.0 + np.linalg.norm(X, axis=-1))
        small_gain = accept & (cost - cost_new <= 1e-15 * cost)
        cost = np.where(accept, cost_new, cost)
        mu = np.where(accept, mu / 3.0, mu * 2.0)
        active = active & ~small_step & ~small_gain & (mu < 1e30)
    errors = np.linalg.norm(r, axis=-1)
    H = np.einsum("...nki,...nkj->...ij", J, J)
    with np.errstate(invalid="ignore"):
        finite_H = np.all(np.isfinite(H), axis=(-1, -2))
        ev = np.linalg.eigvalsh(np.where(finite_H[..., None, None], H, 0.0))
    P = T[..., :3, :]
    depth, parallax = _view_geometry(np.broadcast_to(P, (*batch, *P.shape[-3:])), X)
    behind = ~np.all(depth > 0.0, axis=-1)
    # A point behind a camera has no pixel there (NaN residual): report it as BEHIND_CAMERA, not as
    # ill-conditioned.
    ill = ~behind & (~np.isfinite(cost) | ~finite_H | ~(ev[..., 0] > 1e-14 * ev[..., -1]))
    status = _classify(ill, behind, parallax, errors, min_parallax_rad, max_reprojection_error_px)
    return TriangulationResult(points=X, status=status, errors=errors, parallax=parallax)


def triangulate(
    camera: CameraModel,
    T_c_w: ArrayLike,
    pixels: ArrayLike,
    *,
    max_iterations: int = 30,
    min_parallax_rad: float = DEFAULT_MIN_PARALLAX_RAD,
    max_reprojection_error_px: float = DEFAULT_MAX_REPROJECTION_ERROR_PX,
) -> TriangulationResult:
    """Pixels (..., n, 2) seen from T_c_w (n, 4, 4): unproject, DLT on normalised coordinates, then
    ``refine_point``. Pixels that do not unproject give ILL_CONDITIONED."""
    z = _vec(pixels, 2, "pixels")
    rays, ok = camera.unproject(z)
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = rays[..., :2] / rays[..., 2:]
    lin = triangulate_dlt(T_c_w, xy, min_parallax_rad=min_parallax_rad)
    start = np.where(np.isfinite(lin.points), lin.points, 0.0)
    ref = refine_point(
        camera,
        T_c_w,
        z,
        start,
        max_iterations=max_iterations,
        min_parallax_rad=min_parallax_rad,
        max_reprojection_error_px=max_reprojection_error_px,
    )
    bad_start = ~np.all(ok, axis=-1) | (lin.status == TriangulationStatus.ILL_CONDITIONED)
    status = np.where(bad_start, np.int8(TriangulationStatus.ILL_CONDITIONED), ref.status).astype(np.int8)
    points = np.where(bad_start[..., None], np.nan, ref.points)
    return TriangulationResult(points=points, status=status, errors=ref.errors, parallax=ref.parallax)
