"""Umeyama alignment of an estimated trajectory to a reference, SE(3) or Sim(3).

Umeyama, "Least-squares estimation of transformation parameters between two point patterns", IEEE
PAMI 13(4), 1991, eqs. 34-43: the (R, t, s) minimising ``sum |dst_i - (s R src_i + t)|^2``. As evo's
``PosePath3D.align`` the fit uses the positions only, and the aligned pose is
``[R R_i, s R t_i + t]`` (the scale acts on positions; rotations stay rotations).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.messages import Trajectory

FloatArray = NDArray[np.float64]
AlignMethod = Literal["se3", "sim3", "none"]

#: The points are degenerate (collinear or coincident) when the second singular value of their
#: cross-covariance is below this fraction of the first: the rotation about the line is undefined.
DEGENERACY_RTOL = 1e-10


class AlignmentError(ValueError):
    """Alignment impossible: too few points, degenerate (collinear) points, or bad input."""


@dataclass(frozen=True)
class Alignment:
    """``p_ref ~ s R p_est + t`` (``method`` "none": identity, s = 1)."""

    method: AlignMethod
    R: FloatArray = field(default_factory=lambda: np.eye(3))
    t: FloatArray = field(default_factory=lambda: np.zeros(3))
    s: float = 1.0

    @property
    def matrix(self) -> FloatArray:
        """The 4x4 similarity ``[[s R, t], [0, 1]]``."""
        S = np.eye(4)
        S[:3, :3] = self.s * self.R
        S[:3, 3] = self.t
        return S


def umeyama(src: ArrayLike, dst: ArrayLike, with_scale: bool) -> tuple[FloatArray, FloatArray, float]:
    """(R, t, s) with ``dst ~ s R src + t`` for (N, 3) point sets, N >= 3, not collinear (Umeyama 1991)."""
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape:
        raise AlignmentError(f"src and dst must both be (N, 3), got {x.shape} and {y.shape}")
    n = x.shape[0]
    if n < 3:
        raise AlignmentError(f"Umeyama alignment needs at least 3 points, got {n}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise AlignmentError("src or dst contains NaN or inf")
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    xc = x - mean_x
    yc = y - mean_y
    sigma_x = float(np.sum(xc * xc)) / n  # eq. 36
    cov = yc.T @ xc / n  # eq. 38: (1/n) sum (y_i - mu_y)(x_i - mu_x)^T
    U, d, Vt = np.linalg.svd(cov)
    if not d[0] > 0.0 or d[1] <= DEGENERACY_RTOL * d[0]:
        raise AlignmentError(
            f"degenerate point sets (singular values of the cross-covariance {d[0]:.3g}, {d[1]:.3g}, "
            f"{d[2]:.3g}): coincident or collinear points leave the rotation undetermined"
        )
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2] = -1.0  # eq. 43: a rotation, not a reflection
    R = (U * S) @ Vt  # eq. 40
    s = float(np.sum(d * S) / sigma_x) if with_scale else 1.0  # eq. 42
    t = mean_y - s * (R @ mean_x)  # eq. 41
    return R, t, s


def apply_alignment(traj: Trajectory, alignment: Alignment) -> Trajectory:
    """Poses ``[R R_i, s R t_i + t]`` (evo: scale the positions, then left-multiply [R, t])."""
    P = traj.poses
    out = np.zeros_like(P)
    out[:, :3, :3] = alignment.R @ P[:, :3, :3]
    out[:, :3, 3] = alignment.s * (P[:, :3, 3] @ alignment.R.T) + alignment.t
    out[:, 3, 3] = 1.0
    return Trajectory(t_ns=traj.t_ns.copy(), poses=out)


def align(est: Trajectory, ref: Trajectory, method: AlignMethod = "se3") -> tuple[Trajectory, Alignment]:
    """Align associated (equally long) est to ref: ``se3`` (R, t), ``sim3`` (R, t, s) or ``none``."""
    if len(est) != len(ref):
        raise AlignmentError(f"est and ref must be associated first: {len(est)} vs {len(ref)} poses")
    if method == "none":
        a = Alignment("none")
    elif method in ("se3", "sim3"):
        R, t, s = umeyama(est.positions, ref.positions, with_scale=method == "sim3")
        a = Alignment(method, R, t, s)
    else:
        raise AlignmentError(f"unknown alignment method {method!r} (se3, sim3, none)")
    return apply_alignment(est, a), a
