"""Pinhole cameras with radial-tangential or equidistant distortion (notes 2.1, 2.2; DESIGN errata 5).

Conventions (DESIGN.md): the camera frame is x right, y down, z forward; pixel (0, 0) is the centre of
the top-left pixel (as in OpenCV), so the image covers u in [-0.5, width - 0.5). Pixels are
``u = fu x_d + s y_d + cu``, ``v = fv y_d + cv`` for distorted normalised coordinates (x_d, y_d).

Every function is vectorised over leading dimensions: points ``(..., 3)``, pixels ``(..., 2)``.
Only numpy is used here (OpenCV, gtsam and pycolmap are oracles in the tests and live in other modules).

One module on purpose, though over 500 lines: the camera model and its two distortions, with projection,
unprojection and their Jacobians, are one thing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Newton inverse of the distortion: a point is converged when the distortion of the estimate matches
# the input to this many units of normalised coordinates (about 5e-10 px at f = 500 px).
_UNDISTORT_TOL = 1e-12
_UNDISTORT_MAX_ITER = 60
_MAX_HALVINGS = 30
_UNDISTORT_CHUNK = 65536


class CameraError(ValueError):
    """Invalid camera parameters or array shapes given to the camera model."""


def _smallest_positive_root(coeffs_low_to_high: list[float]) -> float:
    """Smallest positive real root of sum_i c_i t^i (the constant term is 1), or +inf if none."""
    c = list(coeffs_low_to_high)
    # A leading coefficient this small puts its roots beyond 1e90 (no limit in practice) and would
    # overflow the companion matrix (1 / c_lead = inf for subnormal c_lead).
    while len(c) > 1 and abs(c[-1]) < 1e-280:
        c.pop()
    if len(c) <= 1:
        return math.inf
    roots = np.roots(np.array(c[::-1], dtype=np.float64))
    best = math.inf
    for root in roots:
        # A (near-)double root, where the derivative touches zero, comes out with a tiny imaginary part.
        if abs(root.imag) <= 1e-9 * max(1.0, abs(root.real)) and root.real > 0.0:
            best = min(best, float(root.real))
    return best


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise CameraError(f"{name} must be finite, got {value!r}")


@dataclass(frozen=True)
class RadTan:
    """Radial-tangential distortion (OpenCV's k1, k2, p1, p2, k3; EuRoC 'radial-tangential').

    x_d = x R + 2 p1 x y + p2 (r^2 + 2 x^2), y_d = y R + p1 (r^2 + 2 y^2) + 2 p2 x y with
    R = 1 + k1 r^2 + k2 r^4 + k3 r^6; the notes' k1, k2 radial model (2.1) is p1 = p2 = k3 = 0.
    """

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "p1", "p2", "k3"):
            _check_finite(f"RadTan.{name}", getattr(self, name))

    @cached_property
    def r_max(self) -> float:
        """Largest undistorted radius of the valid region: the first r > 0 where
        d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 1 + 3 k1 r^2 + 5 k2 r^4 + 7 k3 r^6 <= 0, or +inf."""
        s = _smallest_positive_root([1.0, 3.0 * self.k1, 5.0 * self.k2, 7.0 * self.k3])
        return math.sqrt(s) if math.isfinite(s) else math.inf

    def as_array(self) -> FloatArray:
        """OpenCV order (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)


@dataclass(frozen=True)
class Equidistant:
    """Kannala-Brandt equidistant fisheye (OpenCV fisheye, gtsam Cal3Fisheye).

    theta = atan(r), theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8),
    (x_d, y_d) = (theta_d / r) (x, y).
    """

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0

    def __post_init__(self) -> None:
        for name in ("k1", "k2", "k3", "k4"):
            _check_finite(f"Equidistant.{name}", getattr(self, name))

    @cached_property
    def theta_max(self) -> float:
        """Largest incidence angle of the valid region: min(pi/2, first theta > 0 where
        d theta_d / d theta = 1 + 3 k1 t^2 + 5 k2 t^4 + 7 k3 t^6 + 9 k4 t^8 <= 0)."""
        t = _smallest_positive_root([1.0, 3.0 * self.k1, 5.0 * self.k2, 7.0 * self.k3, 9.0 * self.k4])
        return min(math.pi / 2.0, math.sqrt(t)) if math.isfinite(t) else math.pi / 2.0

    def as_array(self) -> FloatArray:
        """OpenCV fisheye order (k1, k2, k3, k4)."""
        return np.array([self.k1, self.k2, self.k3, self.k4], dtype=np.float64)

    def theta_d(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        """theta_d(theta) and its derivative d theta_d / d theta."""
        t2 = theta * theta
        poly = 1.0 + t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4)))
        dpoly = 1.0 + t2 * (3.0 * self.k1 + t2 * (5.0 * self.k2 + t2 * (7.0 * self.k3 + t2 * 9.0 * self.k4)))
        return theta * poly, dpoly


Distortion = RadTan | Equidistant | None


def _as_points(points: ArrayLike, dim: int, what: str) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != dim:
        raise CameraError(f"{what} must have shape (..., {dim}), got {arr.shape}")
    return arr


def _radtan(d: RadTan, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
    r2 = x * x + y * y
    radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3))
    xy = x * y
    xd = x * radial + 2.0 * d.p1 * xy + d.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * xy
    return xd, yd


def _radtan_jac(
    d: RadTan, x: FloatArray, y: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Distorted (x_d, y_d) and the Jacobian entries a = dxd/dx, b = dxd/dy, c = dyd/dx, e = dyd/dy."""
    r2 = x * x + y * y
    radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3))
    dradial = d.k1 + r2 * (2.0 * d.k2 + r2 * 3.0 * d.k3)  # dR / d(r^2)
    xy = x * y
    xd = x * radial + 2.0 * d.p1 * xy + d.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * xy
    a = radial + 2.0 * x * x * dradial + 2.0 * d.p1 * y + 6.0 * d.p2 * x
    b = 2.0 * xy * dradial + 2.0 * d.p1 * x + 2.0 * d.p2 * y
    c = 2.0 * xy * dradial + 2.0 * d.p1 * x + 2.0 * d.p2 * y
    e = radial + 2.0 * y * y * dradial + 6.0 * d.p1 * y + 2.0 * d.p2 * x
    return xd, yd, a, b, c, e


def _equidistant_jac(
    d: Equidistant, x: FloatArray, y: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Distorted (x_d, y_d), Jacobian entries a, b, c, e (as in _radtan_jac) and theta = atan(r)."""
    r = np.hypot(x, y)
    theta = np.arctan(r)
    td, dtd = d.theta_d(theta)
    positive = r > 0.0
    r_safe = np.where(positive, r, 1.0)
    g = np.where(positive, td / r_safe, 1.0)  # theta_d / r -> 1 as r -> 0
    # J = g I + (g'(r) / r) [x y]^T [x y]; g'(r) / r = (theta_d' r / (1 + r^2) - theta_d) / r^3, whose
    # series at r -> 0 is 2 (k1 - 1/3). The product with x x^T stays accurate to rounding (see tests).
    small = r < 1e-5
    r_big = np.where(small, 1.0, r)
    h = np.where(small, 2.0 * (d.k1 - 1.0 / 3.0), (dtd * r_big / (1.0 + r_big * r_big) - td) / r_big**3)
    a = g + h * x * x
    b = h * x * y
    e = g + h * y * y
    return g * x, g * y, a, b, b, e, theta


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera with K = [[fu, s, cu], [0, fv, cv], [0, 0, 1]] and an optional distortion."""

    width: int
    height: int
    fu: float
    fv: float
    cu: float
    cv: float
    skew: float = 0.0
    distortion: RadTan | Equidistant | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value <= 0:
                raise CameraError(f"CameraModel.{name} must be a positive int, got {value!r}")
        for name in ("fu", "fv", "cu", "cv", "skew"):
            _check_finite(f"CameraModel.{name}", float(getattr(self, name)))
        if not (self.fu > 0.0 and self.fv > 0.0):
            raise CameraError(f"CameraModel focal lengths must be > 0, got fu={self.fu}, fv={self.fv}")
        if self.distortion is not None and not isinstance(self.distortion, RadTan | Equidistant):
            raise CameraError(
                f"CameraModel.distortion must be RadTan, Equidistant or None, got {self.distortion!r}"
            )

    # --- intrinsics -------------------------------------------------------------------------------------

    @property
    def K(self) -> FloatArray:
        """The 3x3 calibration matrix (notes 2.1)."""
        return np.array(
            [[self.fu, self.skew, self.cu], [0.0, self.fv, self.cv], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def _to_pixels(self, xd: FloatArray, yd: FloatArray) -> FloatArray:
        return np.stack([self.fu * xd + self.skew * yd + self.cu, self.fv * yd + self.cv], axis=-1)

    def _from_pixels(self, pixels: FloatArray) -> tuple[FloatArray, FloatArray]:
        yd = (pixels[..., 1] - self.cv) / self.fv
        xd = (pixels[..., 0] - self.cu - self.skew * yd) / self.fu
        return xd, yd

    def in_image(self, pixels: ArrayLike) -> BoolArray:
        """True where u in [-0.5, width - 0.5) and v in [-0.5, height - 0.5) (pixel-centre convention)."""
        px = _as_points(pixels, 2, "pixels")
        u, v = px[..., 0], px[..., 1]
        return np.asarray(
            (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5), dtype=np.bool_
        )

    # --- distortion in normalised coordinates --------------------------------------------------------

    def _distort_jac(
        self, x: FloatArray, y: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
        """Distorted coordinates, the 2x2 Jacobian entries and the valid-region mask."""
        d = self.distortion
        if d is None:
            one, zero = np.ones_like(x), np.zeros_like(x)
            return x, y, one, zero, zero, one, np.asarray(np.isfinite(x) & np.isfinite(y))
        if isinstance(d, RadTan):
            xd, yd, a, b, c, e = _radtan_jac(d, x, y)
            region = np.hypot(x, y) < d.r_max
        else:
            xd, yd, a, b, c, e, theta = _equidistant_jac(d, x, y)
            region = theta < d.theta_max
        # The map is locally invertible only where its Jacobian determinant is positive.
        region = np.asarray(region & (a * e - b * c > 0.0), dtype=np.bool_)
        return xd, yd, a, b, c, e, region

    def distort(self, xy: ArrayLike) -> FloatArray:
        """Apply the distortion to normalised coordinates (..., 2) (notes 2.1, 'Applying Distortion')."""
        arr = _as_points(xy, 2, "xy")
        x, y = arr[..., 0], arr[..., 1]
        d = self.distortion
        if d is None:
            return arr.copy()
        if isinstance(d, RadTan):
            xd, yd = _radtan(d, x, y)
        else:
            xd, yd, *_ = _equidistant_jac(d, x, y)
        return np.stack([xd, yd], axis=-1)

    def undistort(self, xy_d: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Numeric inverse of the distortion (notes 2.2): (xy, valid); NaN and False where Newton does
        not converge or the solution lies outside the distortion's valid region."""
        arr = _as_points(xy_d, 2, "xy_d")
        shape = arr.shape[:-1]
        flat = arr.reshape(-1, 2)
        d = self.distortion
        if d is None:
            ok = np.all(np.isfinite(flat), axis=-1)
            return arr.copy(), ok.reshape(shape)
        out = np.empty_like(flat)
        ok = np.empty(flat.shape[0], dtype=np.bool_)
        # Chunks that stay in cache: the Newton loop makes a dozen temporaries per iteration.
        for i in range(0, flat.shape[0], _UNDISTORT_CHUNK):
            chunk = flat[i : i + _UNDISTORT_CHUNK]
            if isinstance(d, RadTan):
                x, y, ok_c = self._undistort_radtan(d, chunk[:, 0], chunk[:, 1])
            else:
                x, y, ok_c = self._undistort_equidistant(d, chunk[:, 0], chunk[:, 1])
            out[i : i + _UNDISTORT_CHUNK, 0] = np.where(ok_c, x, np.nan)
            out[i : i + _UNDISTORT_CHUNK, 1] = np.where(ok_c, y, np.nan)
            ok[i : i + _UNDISTORT_CHUNK] = ok_c
        return out.reshape((*shape, 2)), ok.reshape(shape)

    def _undistort_radtan(
        self, d: RadTan, xd: FloatArray, yd: FloatArray
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Newton on distort(x) = x_d with backtracking that keeps iterates inside r < r_max.

        Converged means |distort(x) - x_d| <= tol at the returned x, with a positive Jacobian
        determinant and r < r_max there (the valid region)."""
        finite = np.isfinite(xd) & np.isfinite(yd)
        xd0 = np.where(finite, xd, 0.0)
        yd0 = np.where(finite, yd, 0.0)
        # Start from one fixed-point step x = (x_d - tangential(x_d)) / radial(x_d) (OpenCV's first
        # iteration), or from x_d where the radial factor is not positive there.
        r2 = xd0 * xd0 + yd0 * yd0
        radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3))
        good = radial > 0.1
        inv = np.where(good, 1.0 / np.where(good, radial, 1.0), 1.0)
        tan_x = np.where(good, 2.0 * d.p1 * xd0 * yd0 + d.p2 * (r2 + 2.0 * xd0 * xd0), 0.0)
        tan_y = np.where(good, d.p1 * (r2 + 2.0 * yd0 * yd0) + 2.0 * d.p2 * xd0 * yd0, 0.0)
        x, y = (xd0 - tan_x) * inv, (yd0 - tan_y) * inv
        if math.isfinite(d.r_max):  # start inside the valid region
            r0 = np.hypot(x, y)
            shrink = r0 >= 0.9 * d.r_max
            scale = np.where(shrink, 0.9 * d.r_max / np.where(shrink, r0, 1.0), 1.0)
            x, y = x * scale, y * scale
        tol = _UNDISTORT_TOL * np.maximum(1.0, np.hypot(xd0, yd0))
        ok = np.zeros(xd.shape, dtype=np.bool_)
        active = np.flatnonzero(finite)
        xa, ya, xda, yda, tola = x[active], y[active], xd0[active], yd0[active], tol[active]
        fx, fy, a, b, c, e = _radtan_jac(d, xa, ya)
        for _ in range(_UNDISTORT_MAX_ITER):
            ex, ey = fx - xda, fy - yda
            err = np.hypot(ex, ey)
            det = a * e - b * c
            done = err <= tola
            if done.any():
                ok[active[done]] = (det[done] > 0.0) & (np.hypot(xa[done], ya[done]) < d.r_max)
            keep = ~done & (np.abs(det) > 1e-300)
            if not keep.all():
                active = active[keep]
                xa, ya, xda, yda, tola = (v[keep] for v in (xa, ya, xda, yda, tola))
                ex, ey, err, a, b, c, e, det = (v[keep] for v in (ex, ey, err, a, b, c, e, det))
            if active.size == 0:
                break
            dx = (e * ex - b * ey) / det
            dy = (a * ey - c * ex) / det
            step = np.ones_like(dx)
            for _h in range(_MAX_HALVINGS):
                xn, yn = xa - step * dx, ya - step * dy
                fx, fy, a, b, c, e = _radtan_jac(d, xn, yn)
                errn = np.hypot(fx - xda, fy - yda)
                bad = ~((errn < err) & (np.hypot(xn, yn) < d.r_max))
                if not bad.any():
                    break
                step = np.where(bad, 0.5 * step, step)
            x[active], y[active] = xn, yn
            if bad.any():
                # No step lowers the residual inside the region: the point is stuck and stays invalid.
                active = active[~bad]
                xa, ya, xda, yda, tola = (v[~bad] for v in (xn, yn, xda, yda, tola))
                fx, fy, a, b, c, e = (v[~bad] for v in (fx, fy, a, b, c, e))
            else:
                xa, ya = xn, yn
        return x, y, ok

    def _undistort_equidistant(
        self, d: Equidistant, xd: FloatArray, yd: FloatArray
    ) -> tuple[FloatArray, FloatArray, BoolArray]:
        """Safeguarded Newton on theta_d(theta) = |x_d| over [0, theta_max] (bisection when Newton
        leaves the bracket), then r = tan(theta) and (x, y) = (r / theta_d) (x_d, y_d).

        theta_d is increasing on [0, theta_max), so the root is unique there and the Jacobian
        determinant of the distortion, (theta_d / r) theta_d'(theta) / (1 + r^2), is positive."""
        target = np.hypot(xd, yd)
        finite = np.isfinite(target)
        target = np.where(finite, target, 0.0)
        theta_hi = d.theta_max
        td_hi, _ = d.theta_d(np.array([theta_hi]))
        reachable = finite & (target < td_hi[0])
        tol = _UNDISTORT_TOL * np.maximum(1.0, target)
        # theta_d(theta) = theta + O(k theta^3): theta_d itself is a close start.
        theta = np.minimum(target, 0.999 * theta_hi)
        ok = np.zeros(target.shape, dtype=np.bool_)
        active = np.flatnonzero(reachable)
        th, tg, tl = theta[active], target[active], tol[active]
        lo, hi = np.zeros_like(th), np.full_like(th, theta_hi)
        for _ in range(4 * _UNDISTORT_MAX_ITER):
            f, df = d.theta_d(th)
            res = f - tg
            done = np.abs(res) <= tl
            if done.any():
                theta[active[done]] = th[done]
                ok[active[done]] = th[done] < theta_hi
                keep = ~done
                active = active[keep]
                th, tg, tl, lo, hi, res, df = (v[keep] for v in (th, tg, tl, lo, hi, res, df))
            if active.size == 0:
                break
            lo = np.where(res < 0.0, th, lo)
            hi = np.where(res > 0.0, th, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                newton = th - res / df
            inside = (newton > lo) & (newton < hi) & np.isfinite(newton)
            th = np.where(inside, newton, 0.5 * (lo + hi))
        with np.errstate(invalid="ignore", over="ignore"):
            r = np.tan(theta)
            positive = target > 0.0
            scale = np.where(positive, r / np.where(positive, target, 1.0), 1.0)
        return xd * scale, yd * scale, ok

    # --- projection --------------------------------------------------------------------------------------

    def _project(
        self, points_c: ArrayLike, jacobian: bool
    ) -> tuple[FloatArray, BoolArray, FloatArray | None]:
        p = _as_points(points_c, 3, "points_c")
        X, Y, Z = p[..., 0], p[..., 1], p[..., 2]
        front = Z > 0.0  # errata 5: z <= 0 is behind the camera
        z = np.where(front, Z, 1.0)
        x, y = X / z, Y / z
        xd, yd, a, b, c, e, region = self._distort_jac(x, y)
        ok = front & region
        pixels = self._to_pixels(xd, yd)
        pixels = np.where(ok[..., None], pixels, np.nan)
        valid = np.asarray(ok & self.in_image(pixels), dtype=np.bool_)
        if not jacobian:
            return pixels, valid, None
        # d pixel / d p = [[fu, s], [0, fv]] * D * [[1/z, 0, -x/z], [0, 1/z, -y/z]]
        inv_z = 1.0 / z
        j_u_x = self.fu * a + self.skew * c
        j_u_y = self.fu * b + self.skew * e
        j_v_x = self.fv * c
        j_v_y = self.fv * e
        J = np.empty((*p.shape[:-1], 2, 3), dtype=np.float64)
        J[..., 0, 0] = j_u_x * inv_z
        J[..., 0, 1] = j_u_y * inv_z
        J[..., 0, 2] = -(j_u_x * x + j_u_y * y) * inv_z
        J[..., 1, 0] = j_v_x * inv_z
        J[..., 1, 1] = j_v_y * inv_z
        J[..., 1, 2] = -(j_v_x * x + j_v_y * y) * inv_z
        J = np.where(ok[..., None, None], J, np.nan)
        return pixels, valid, J

    def project(self, points_c: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Pixels (..., 2) of camera-frame points (..., 3) and a validity mask (notes 2.1, errata 5).

        valid = z > 0, inside the distortion's valid region and inside the image. Pixels are NaN
        where z <= 0 or outside the valid region (there is no meaningful pixel); points in front of
        the camera that fall outside the image keep their pixel but are not valid.
        """
        pixels, valid, _ = self._project(points_c, jacobian=False)
        return pixels, valid

    def project_jacobian(self, points_c: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Pixels (..., 2) and the analytic Jacobian d pixel / d point_c (..., 2, 3) (NaN where the
        pixel is NaN, see ``project``)."""
        pixels, _valid, J = self._project(points_c, jacobian=True)
        assert J is not None
        return pixels, J

    def unproject(self, pixels: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """Unit rays (..., 3) of pixels (..., 2) and a validity mask (notes 2.2).

        valid is False (and the ray NaN) where the Newton inverse of the distortion does not converge
        or its solution lies outside the valid region. Pixels outside the image are still unprojected
        (use ``in_image`` to test that).
        """
        px = _as_points(pixels, 2, "pixels")
        xd, yd = self._from_pixels(px)
        xy, ok = self.undistort(np.stack([xd, yd], axis=-1))
        rays = np.concatenate([xy, np.ones((*xy.shape[:-1], 1))], axis=-1)
        rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        return rays, ok

    # --- conversions ---------------------------------------------------------------------------------

    def to_opencv(self) -> tuple[FloatArray, FloatArray]:
        """(K, dist) for OpenCV: dist = (k1, k2, p1, p2, k3) for radtan and no distortion, (k1..k4) for
        the fisheye module. Raises CameraError for skew != 0: OpenCV's projectPoints / undistortPoints
        read only fx, fy, cx, cy from K, so a skewed K would be silently wrong there."""
        if self.skew != 0.0:
            raise CameraError(f"OpenCV ignores K[0, 1]: cannot convert a camera with skew={self.skew}")
        d = self.distortion
        dist = np.zeros(5, dtype=np.float64) if d is None else d.as_array()
        return self.K, dist

    @classmethod
    def from_opencv(
        cls, K: ArrayLike, dist: ArrayLike | None, width: int, height: int, fisheye: bool = False
    ) -> CameraModel:
        """A camera from OpenCV's K and dist (4, 5, 8, 12 or 14 coefficients; those past k3 must be 0),
        or from the fisheye module's K and (k1, k2, k3, k4) when ``fisheye``. K[0, 1] becomes the skew."""
        Km = np.asarray(K, dtype=np.float64)
        if Km.shape != (3, 3):
            raise CameraError(f"K must be 3x3, got shape {Km.shape}")
        if not np.allclose(Km[2], [0.0, 0.0, 1.0]) or Km[1, 0] != 0.0:
            raise CameraError(f"K must be upper triangular with last row (0, 0, 1), got {Km.tolist()}")
        coeffs = np.zeros(0) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
        distortion: RadTan | Equidistant | None
        if fisheye:
            if coeffs.size != 4:
                raise CameraError(f"fisheye dist must have 4 coefficients (k1..k4), got {coeffs.size}")
            distortion = Equidistant(*(float(c) for c in coeffs))
        elif coeffs.size == 0:
            distortion = None
        else:
            if coeffs.size not in (4, 5, 8, 12, 14):
                raise CameraError(f"OpenCV dist must have 4, 5, 8, 12 or 14 coefficients, got {coeffs.size}")
            if np.any(coeffs[5:] != 0.0):
                raise CameraError(
                    f"only k1, k2, p1, p2, k3 are supported; dist[5:] must be 0, got {coeffs[5:].tolist()}"
                )
            full = np.zeros(5)
            full[: min(5, coeffs.size)] = coeffs[:5]
            distortion = RadTan(*(float(c) for c in full))
        return cls(
            width=int(width),
            height=int(height),
            fu=float(Km[0, 0]),
            fv=float(Km[1, 1]),
            cu=float(Km[0, 2]),
            cv=float(Km[1, 2]),
            skew=float(Km[0, 1]),
            distortion=distortion,
        )

    def scaled(self, s: float) -> CameraModel:
        """The camera of an image resized by s (image pyramids): pixel corners scale by s, so with the
        pixel-centre convention u' = s (u + 0.5) - 0.5; width' = round(s width)."""
        if not (math.isfinite(s) and s > 0.0):
            raise CameraError(f"scale must be finite and > 0, got {s!r}")
        width, height = round(self.width * s), round(self.height * s)
        if width < 1 or height < 1:
            raise CameraError(f"scale {s} makes a {self.width}x{self.height} image empty")
        return replace(
            self,
            width=width,
            height=height,
            fu=self.fu * s,
            fv=self.fv * s,
            cu=s * (self.cu + 0.5) - 0.5,
            cv=s * (self.cv + 0.5) - 0.5,
            skew=self.skew * s,
        )


def project_world(camera: CameraModel, T_c_w: ArrayLike, points_w: ArrayLike) -> tuple[FloatArray, BoolArray]:
    """Project world points (..., 3) with p_c = R_c_w p_w + t_c_w (errata 5); T_c_w is (4, 4) or
    (..., 4, 4) broadcasting against the points."""
    T = np.asarray(T_c_w, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise CameraError(f"T_c_w must have shape (..., 4, 4), got {T.shape}")
    p = _as_points(points_w, 3, "points_w")
    points_c = np.einsum("...ij,...j->...i", T[..., :3, :3], p) + T[..., :3, 3]
    return camera.project(points_c)
