"""PID controller (notes 5.1, DESIGN errata 12), vectorised over independent channels.

u = kp e + I + D with e = setpoint - measurement:
- P: proportional to the current error (alone it leaves a steady-state error on a type-0 plant);
- I: ki * integral of e dt, which is what removes the steady-state error (errata 12); anti-windup
  either clamps the integral to [integral_min, integral_max] (``AntiWindup.CLAMP``) or in addition
  stops integrating while the output is saturated and the error pushes further into saturation
  (``AntiWindup.CONDITIONAL``);
- D: -kd * d(measurement)/dt (derivative on measurement: a setpoint step gives no derivative kick);
  it damps the response, it does not speed it up (errata 12). The rate may be passed directly
  (e.g. a gyro for a heading loop) or is a backward difference of the measurement, optionally
  low-passed with time constant ``derivative_tau``;
- the output is saturated to [output_min, output_max].
Every update takes its own dt, so the controller is correct at any (and varying) rate.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class PidError(ValueError):
    """Bad PID gains, limits or inputs."""


class AntiWindup(enum.Enum):
    """How the integral term is kept from winding up while the actuator saturates."""

    NONE = "none"
    CLAMP = "clamp"
    CONDITIONAL = "conditional"


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angle wrapped to (-pi, pi]."""
    arr = np.asarray(a, dtype=np.float64)
    return np.asarray(np.pi - np.mod(np.pi - arr, 2.0 * np.pi))


@dataclass(frozen=True)
class PidGains:
    """Gains and limits (scalars or arrays broadcast over the channels)."""

    kp: float | FloatArray = 1.0
    ki: float | FloatArray = 0.0
    kd: float | FloatArray = 0.0
    output_min: float | FloatArray = -np.inf
    output_max: float | FloatArray = np.inf
    integral_min: float | FloatArray = -np.inf
    integral_max: float | FloatArray = np.inf
    anti_windup: AntiWindup = AntiWindup.CONDITIONAL
    derivative_tau: float = 0.0  # [s] first-order low-pass on the measured derivative (0 = none)
    angular: bool = False  # errors and measurement differences wrapped to (-pi, pi]

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            if np.any(np.asarray(getattr(self, name)) < 0):
                raise PidError(f"PidGains.{name} must be >= 0, got {getattr(self, name)}")
        if np.any(np.asarray(self.output_min) > np.asarray(self.output_max)):
            raise PidError(f"PidGains: output_min {self.output_min} > output_max {self.output_max}")
        if np.any(np.asarray(self.integral_min) > np.asarray(self.integral_max)):
            raise PidError(f"PidGains: integral_min {self.integral_min} > integral_max {self.integral_max}")
        if self.derivative_tau < 0:
            raise PidError(f"PidGains.derivative_tau must be >= 0, got {self.derivative_tau}")
        if not isinstance(self.anti_windup, AntiWindup):
            raise PidError(f"PidGains.anti_windup must be an AntiWindup, got {self.anti_windup!r}")


@dataclass
class PidTerms:
    """The three terms and the saturated output of the last update (for inspection and tests)."""

    p: FloatArray
    i: FloatArray
    d: FloatArray
    output: FloatArray
    saturated: NDArray[np.bool_]


class Pid:
    """Discrete PID with dt-aware integration, derivative on measurement and anti-windup (notes 5.1)."""

    def __init__(self, gains: PidGains, shape: tuple[int, ...] = ()) -> None:
        self.gains = gains
        self.shape = shape
        self.reset()

    def reset(self) -> None:
        """Forget the integral and the previous measurement."""
        self.integral: FloatArray = np.zeros(self.shape)
        self._prev_meas: FloatArray | None = None
        self._rate: FloatArray = np.zeros(self.shape)
        self.last: PidTerms | None = None

    def update(
        self,
        setpoint: ArrayLike,
        measurement: ArrayLike,
        dt: float,
        measurement_rate: ArrayLike | None = None,
    ) -> FloatArray:
        """One control step of length dt [s]; returns the saturated output."""
        g = self.gains
        if not np.isfinite(dt) or dt <= 0:
            raise PidError(f"Pid.update: dt must be a positive finite number of seconds, got {dt}")
        r = np.broadcast_to(np.asarray(setpoint, dtype=np.float64), self.shape)
        y = np.broadcast_to(np.asarray(measurement, dtype=np.float64), self.shape)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(y))):
            raise PidError("Pid.update: setpoint and measurement must be finite")
        e = wrap_angle(r - y) if g.angular else r - y

        # Derivative on measurement (no kick on setpoint steps).
        if measurement_rate is not None:
            rate = np.broadcast_to(np.asarray(measurement_rate, dtype=np.float64), self.shape)
        elif self._prev_meas is None:
            rate = np.zeros(self.shape)
        else:
            dy = y - self._prev_meas
            raw = (wrap_angle(dy) if g.angular else dy) / dt
            a = dt / (g.derivative_tau + dt)  # exact-in-the-limit first-order filter, a = 1 without one
            rate = self._rate + a * (raw - self._rate)
        self._prev_meas = np.array(y)
        self._rate = np.array(rate)
        p = g.kp * e
        d = -np.asarray(g.kd) * rate

        # Integrate, then decide whether the integration is kept (conditional integration).
        candidate = np.clip(self.integral + np.asarray(g.ki) * e * dt, g.integral_min, g.integral_max)
        if g.anti_windup is AntiWindup.NONE:
            candidate = self.integral + np.asarray(g.ki) * e * dt
        elif g.anti_windup is AntiWindup.CONDITIONAL:
            u_try = p + candidate + d
            pushing = ((u_try > g.output_max) & (e > 0)) | ((u_try < g.output_min) & (e < 0))
            candidate = np.where(pushing, self.integral, candidate)
        self.integral = np.asarray(candidate, dtype=np.float64)
        u_raw = p + self.integral + d
        out = np.clip(u_raw, g.output_min, g.output_max)
        self.last = PidTerms(
            p=np.asarray(p), i=self.integral.copy(), d=np.asarray(d), output=out, saturated=out != u_raw
        )
        return np.asarray(out, dtype=np.float64)
