"""Wheel odometry and GPS in the window, as the smoother calls them (DESIGN.md, "Sensor fusion").

``odometry_window`` puts a factor between consecutive keyframes, ``gps_window`` the alignment E(0) and
a fix on each keyframe that has one; this module holds the two for one backend and routes the smoother's
calls to them (a keyframe's samples and factors, keyframes leaving, the estimate, a rebuild after a
gtsam error, the output frame and the report). Either sensor works with any rig: the factors are on the
camera poses through the camera's extrinsic in the body ``T_b_c``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.gps_window import GpsWindow
from slam_service.backend.graph import Batch, FactorLedger
from slam_service.backend.odometry_window import OdometryWindow
from slam_service.config import BackendConfig
from slam_service.messages import KeyframeMsg

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AidingSetup:
    """Which of odometry and GPS a backend fuses, with the pose of the rig's camera (stereo: the rectified
    left one) in the body, and of the odometry frame in the body (None: the body itself)."""

    T_b_c: ArrayLike
    odometry: bool = False
    gps: bool = False
    T_b_o: ArrayLike | None = None


class Aiding:
    """The odometry and GPS parts of one backend's window (module docstring)."""

    def __init__(self, setup: AidingSetup, config: BackendConfig) -> None:
        self.odometry = OdometryWindow(config.odometry, setup.T_b_c, setup.T_b_o) if setup.odometry else None
        self.gps = GpsWindow(config.gps, setup.T_b_c, self.odometry) if setup.gps else None

    @property
    def metric(self) -> bool:
        """True when odometry gives the map its scale (a mono rig then needs no scale prior)."""
        return self.odometry is not None

    def add_keyframe(
        self,
        batch: Batch,
        msg: KeyframeMsg,
        prev: int | None,
        staying: set[int],
        T_w_c: Mapping[int, FloatArray],
    ) -> None:
        """Keep the keyframe's samples; the odometry factor from ``prev`` and the fixes decided now, on
        keyframes that stay in the window in this update."""
        kf, t_ns = int(msg.kf_id), int(msg.t_ns)
        if self.odometry is not None:
            self.odometry.record(kf, t_ns, msg.samples)
            self.odometry.add_keyframe(batch, kf, prev)
        if self.gps is not None:
            self.gps.record(kf, t_ns, msg.samples)
            self.gps.add_keyframe(batch, staying, T_w_c)

    def forget(
        self, batch: Batch, ledger: FactorLedger, window_kfs: set[int], T_w_c: Mapping[int, FloatArray]
    ) -> None:
        """The window slid: only ``window_kfs`` are left (``T_w_c``: the estimates the others left with)."""
        if self.odometry is not None:
            self.odometry.forget(window_kfs)
        if self.gps is not None:
            self.gps.forget(batch, ledger, window_kfs, T_w_c)

    def set_estimate(self, values: gtsam.Values, window_kfs: list[int]) -> None:
        if self.gps is not None:
            self.gps.set_estimate(values, window_kfs)

    def rebuild(self, batch: Batch, window_kfs: list[int]) -> None:
        """Recovery: the factors (and E(0)) of the window."""
        for part in (self.odometry, self.gps):
            if part is not None:
                part.rebuild(batch, window_kfs)

    def T_out_w(self) -> FloatArray:
        """The output frame from W: the fixes' frame E once aligned, else W (identity)."""
        return self.gps.T_out_w() if self.gps is not None else np.eye(4)

    def report(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.odometry is not None:
            out["odometry"] = self.odometry.report()
        if self.gps is not None:
            out["gps"] = self.gps.report()
        return out
