"""The tracker's pose prior from the IMU (DESIGN.md, "Sensor fusion": the backend's ``NavState`` predicted
with the current bias estimate, to the tracker as its pose prior; ORB-SLAM3's ``PredictStateIMU``).

The predictor holds the navigation state of the last processed frame: its camera pose ``T_w_c``, the body
velocity ``v_w`` and the time. Each new frame's pose is that state moved by the IMU samples between the
two frames, preintegrated in the body with the bias estimate (``backend/factors/imu.py``), in the gravity
of the backend's window (``R_w_g``: the map's W need not be gravity-aligned).

The state follows what is known best:

- a keyframe the backend has estimated resets it to the keyframe's pose, velocity and bias (the window's
  estimate; the keyframe is the newest frame when its update arrives);
- any other frame the tracker placed keeps the tracker's pose (vision, or the prediction itself when
  the images gave nothing) and the velocity the IMU predicted for it (no image measures a velocity).

Until the backend has initialised the IMU there is no state and no prediction: the tracker keeps its
constant-velocity model. The IMU alone drifts quadratically in time, so a prediction further than
``max_bridge_s`` from the last frame the images placed is refused.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors.imu import imu_params, predict, preintegrate
from slam_service.backend.factors.kind import FactorError
from slam_service.config import ImuConfig
from slam_service.messages import ImuSample

FloatArray = NDArray[np.float64]

__all__ = ["ImuPrediction", "ImuPredictor", "NavState"]


@dataclass(frozen=True)
class NavState:
    """A frame's navigation state: camera pose ``T_w_c`` and body (IMU) velocity ``v_w`` [m/s] at ``t_ns``."""

    t_ns: int
    T_w_c: FloatArray
    v_w: FloatArray


@dataclass(frozen=True)
class ImuPrediction:
    """A frame's state predicted by the IMU, and how long [s] it has been since the images last placed a
    frame (the IMU alone covered that)."""

    state: NavState
    blind_s: float


class ImuPredictor:
    """Predicts each frame's camera pose from the previous frame's state and the IMU (module docstring)."""

    def __init__(self, config: ImuConfig, T_b_c: ArrayLike, max_bridge_s: float) -> None:
        """``T_b_c``: the tracker's camera in the IMU body frame; ``max_bridge_s``: the longest time the
        IMU alone is trusted to predict."""
        T = np.asarray(T_b_c, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"ImuPredictor: T_b_c must be a finite 4x4 pose, got shape {T.shape}")
        if not max_bridge_s > 0.0:
            raise ValueError(f"ImuPredictor: max_bridge_s must be > 0, got {max_bridge_s}")
        self.T_b_c = T
        self.max_bridge_s = float(max_bridge_s)
        self.params = imu_params(config)  # gtsam's z-up G; the window's R_w_g turns it into W
        self._t: list[int] = []
        self._samples: list[ImuSample] = []
        self._state: NavState | None = None
        self._bias = gtsam.imuBias.ConstantBias()
        self._R_w_g = np.eye(3)
        self._seen_ns: int | None = None  # the last frame the images placed

    @property
    def active(self) -> bool:
        """True once a state exists (the backend has initialised the IMU)."""
        return self._state is not None

    @property
    def state(self) -> NavState | None:
        return self._state

    def add(self, sample: ImuSample) -> None:
        """One IMU sample, in time order (the pipeline checks the order); a repeated time is ignored."""
        if self._t and sample.t_ns <= self._t[-1]:
            return
        self._t.append(sample.t_ns)
        self._samples.append(sample)

    def reset(self, t_ns: int, T_w_c: ArrayLike, v_w: ArrayLike, bias: ArrayLike, R_w_g: ArrayLike) -> None:
        """The backend's estimate of the frame at ``t_ns``: pose, velocity, bias (accelerometer then
        gyroscope, (6,)) and the gravity rotation ``R_w_g`` (the z-up gravity frame in W)."""
        b = np.asarray(bias, dtype=np.float64).reshape(6)
        self._bias = gtsam.imuBias.ConstantBias(b[:3], b[3:])
        self._R_w_g = np.asarray(R_w_g, dtype=np.float64).reshape(3, 3).copy()
        self._set(NavState(int(t_ns), np.array(T_w_c, dtype=np.float64), np.array(v_w, dtype=np.float64)))
        self._seen_ns = int(t_ns)

    def advance(self, state: NavState, seen: bool) -> None:
        """The tracker placed the frame at ``state.T_w_c``; ``seen``: by the images (not the prediction)."""
        self._set(state)
        if seen:
            self._seen_ns = state.t_ns

    def predict(self, t_ns: int) -> ImuPrediction | None:
        """The state at ``t_ns`` predicted from the last frame's; None without a state, without samples
        that reach from the last frame, or beyond ``max_bridge_s`` since the images last placed a frame."""
        s = self._state
        if s is None or t_ns <= s.t_ns or not self._t or self._t[0] > s.t_ns:
            return None
        assert self._seen_ns is not None
        blind_s = (t_ns - self._seen_ns) * 1e-9
        if blind_s > self.max_bridge_s:
            return None
        a = max(bisect.bisect_right(self._t, s.t_ns) - 1, 0)
        b = bisect.bisect_right(self._t, t_ns)
        try:
            pim = preintegrate(self._samples[a:b], s.t_ns, t_ns, self.params, self._bias)
        except FactorError:
            return None
        # in the gravity frame G (z up), where gtsam's preintegration has its gravity, then back to W
        T_g_w = np.eye(4)
        T_g_w[:3, :3] = self._R_w_g.T
        T_g_c, v_g = predict(pim, T_g_w @ s.T_w_c, self._R_w_g.T @ s.v_w, self._bias, self.T_b_c)
        T_w_c = T_g_c.copy()
        T_w_c[:3, :] = self._R_w_g @ T_g_c[:3, :]
        return ImuPrediction(NavState(int(t_ns), T_w_c, self._R_w_g @ v_g), blind_s)

    def _set(self, state: NavState) -> None:
        self._state = state
        # the next prediction starts here: keep the last sample at or before it, for interpolation
        a = max(bisect.bisect_right(self._t, state.t_ns) - 1, 0)
        if a:
            del self._t[:a], self._samples[:a]
