"""A ground robot's wheel odometry and GPS fused by the EKF, with dead reckoning beside it (notes 3.1.2,
4; errata 11): the filter of ``make demo`` and of ``benchmarks/fusion_ground.py``.

State (x, y, yaw) of the body in the fixes' frame; each odometry sample is the input of the step from
the previous one (``UnicycleOdometry``), each fix updates (x, y) once the odometry has reached its time
(``GpsPosition`` with the fix's sigma).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.filters.ekf import ExtendedKalmanFilter
from slam_service.filters.models import GpsPosition, ModelError, UnicycleOdometry, wrap_heading
from slam_service.messages import GpsSample, OdometrySample

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GroundRobotEstimate:
    """(x, y, yaw) of the body at each odometry sample: the EKF's and dead reckoning's."""

    t_ns: NDArray[np.int64]
    ekf: FloatArray  # (N, 3)
    dead_reckoning: FloatArray  # (N, 3)
    fixes_used: int


def fuse_odometry_gps(
    odometry: Sequence[OdometrySample],
    gps: Sequence[GpsSample],
    x0: ArrayLike,
    P0: ArrayLike,
    sigma_v: float,
    sigma_omega: float,
) -> GroundRobotEstimate:
    """Run the EKF (and dead reckoning) from (x0, P0) over the odometry samples, updating with each fix
    (its own sigma) as soon as the odometry reaches its time."""
    if not odometry:
        raise ModelError("odometry: at least one sample is needed")
    x_0 = np.asarray(x0, dtype=np.float64)
    motion = UnicycleOdometry(sigma_v, sigma_omega)
    ekf = ExtendedKalmanFilter(motion, x_0, np.asarray(P0, dtype=np.float64), normalise=wrap_heading)
    dead = x_0.copy()
    gi = 0
    t_prev = odometry[0].t_ns
    t, est, dr = [], [], []
    for s in odometry:
        dt = (s.t_ns - t_prev) * 1e-9
        t_prev = s.t_ns
        u = np.array([s.v, s.omega])
        if dt > 0:
            ekf.predict(u, dt)
            dead = wrap_heading(motion.f(dead, u, dt))
        while gi < len(gps) and gps[gi].t_ns <= s.t_ns:
            ekf.update(np.asarray(gps[gi].p_w)[:2], GpsPosition(gps[gi].sigma))
            gi += 1
        t.append(s.t_ns)
        est.append(ekf.x.copy())
        dr.append(dead.copy())
    return GroundRobotEstimate(np.array(t, np.int64), np.array(est), np.array(dr), gi)
