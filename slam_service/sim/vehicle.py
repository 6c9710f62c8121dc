"""Vehicles that follow waypoints under PID control: a ground robot and a quadrotor (notes 3.1, 5.1).

The dense ground truth comes from integrating the continuous dynamics of ``dynamics.py`` with RK4 at
the output rate, the controller running at ``control_hz`` (a divisor of the output rate) with its
command held in between (zero-order hold). Velocity, acceleration, body rate and angular acceleration
are evaluated from the state through the model (they are the states' true derivatives, not finite
differences); thrust and torques pass through first-order actuator lags so that the acceleration is
continuous, which makes the IMU of ``sensors.py`` integrable back to the trajectory.
Frames (DESIGN "Conventions"): B is the body (= IMU) frame, W is gravity-aligned with z up.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.lie import hat, so3_exp, so3_left_jacobian_inv, so3_log, vee
from slam_service.geometry.quaternion import quat_from_matrix, quat_normalize, quat_to_matrix
from slam_service.geometry.rotations import C_z
from slam_service.messages import Trajectory
from slam_service.sim.dynamics import GroundRobot, GroundRobotParams, Quadrotor, QuadrotorParams, rk4_step
from slam_service.sim.pid import Pid, PidGains, wrap_angle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class VehicleError(ValueError):
    """Bad waypoints, rates or trajectory queries, or a vehicle that did not reach its waypoints."""


# Quintic Hermite basis on s in [0, 1]: rows are powers s^0..s^5, columns the weights of
# (p0, h v0, h^2 a0, p1, h v1, h^2 a1).
_QUINTIC = np.array(
    [
        [1, 0, 0, 0, 0, 0],
        [0, 1, 0, 0, 0, 0],
        [0, 0, 0.5, 0, 0, 0],
        [-10, -6, -1.5, 10, -4, 0.5],
        [15, 8, 1.5, -15, 7, -1],
        [-6, -3, -0.5, 6, -3, 0.5],
    ],
    dtype=np.float64,
)
# Cubic Hermite basis: rows s^0..s^3, columns (y0, h y0', y1, h y1').
_CUBIC = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [-3, -2, 3, -1], [2, 1, -2, 1]], dtype=np.float64)


def _powers(s: FloatArray, degree: int, deriv: int) -> FloatArray:
    """(..., degree + 1) row of d^deriv/ds^deriv [1, s, ..., s^degree]."""
    out = np.zeros((*s.shape, degree + 1))
    for k in range(deriv, degree + 1):
        c = float(np.prod(np.arange(k - deriv + 1, k + 1)))
        out[..., k] = c * s ** (k - deriv)
    return out


@dataclass
class VehicleTrajectory:
    """Dense ground truth of the body frame B (= IMU frame) in W (gravity-aligned, z up).

    p_w, v_w, a_w: position, velocity and acceleration of the body origin in W; R_w_b: attitude;
    omega_b: body angular rate in B; alpha_b: its time derivative (in B). All (N, ...) float64.
    """

    t_ns: IntArray
    p_w: FloatArray
    v_w: FloatArray
    a_w: FloatArray
    R_w_b: FloatArray
    omega_b: FloatArray
    alpha_b: FloatArray
    waypoint_hits_ns: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        n = self.t_ns.shape[0]
        for name, tail in (
            ("p_w", (3,)),
            ("v_w", (3,)),
            ("a_w", (3,)),
            ("R_w_b", (3, 3)),
            ("omega_b", (3,)),
            ("alpha_b", (3,)),
        ):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (n, *tail):
                raise VehicleError(f"VehicleTrajectory.{name}: expected shape {(n, *tail)}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise VehicleError(f"VehicleTrajectory.{name} contains NaN or inf")
            setattr(self, name, arr)
        if n > 1 and np.any(np.diff(self.t_ns) <= 0):
            k = int(np.argmax(np.diff(self.t_ns) <= 0))
            raise VehicleError(f"VehicleTrajectory.t_ns must increase strictly (index {k + 1})")
        self.waypoint_hits_ns = np.asarray(self.waypoint_hits_ns, dtype=np.int64).reshape(-1)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def t_s(self) -> FloatArray:
        """(N,) timestamps in seconds."""
        return self.t_ns.astype(np.float64) * 1e-9

    def T_w_b(self) -> FloatArray:
        """(N, 4, 4) poses of B in W."""
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3] = self.R_w_b
        T[:, :3, 3] = self.p_w
        T[:, 3, 3] = 1.0
        return T

    def to_trajectory(self) -> Trajectory:
        """The poses as a ``messages.Trajectory`` of ``T_w_b``."""
        return Trajectory(self.t_ns.copy(), self.T_w_b())

    def at(self, t_ns: ArrayLike) -> VehicleTrajectory:
        """The trajectory at times t_ns (inside [t_ns[0], t_ns[-1]]), interpolated between samples.

        Position: quintic Hermite on (p, v, a) at both ends, with v and a its exact derivatives.
        Attitude: R_i exp(phi(s)), phi a cubic Hermite with phi'(0) = omega_i, phi'(1) = J_r(phi_1)^-1
        omega_{i+1}; omega: cubic Hermite on (omega, alpha), alpha its derivative. Sample times
        return the samples exactly.
        """
        tq = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if len(self) < 2:
            raise VehicleError("VehicleTrajectory.at needs at least two samples")
        if tq.size and (tq.min() < self.t_ns[0] or tq.max() > self.t_ns[-1]):
            raise VehicleError(
                f"VehicleTrajectory.at: times must lie in [{self.t_ns[0]}, {self.t_ns[-1]}] ns, "
                f"got [{tq.min()}, {tq.max()}]"
            )
        i = np.clip(np.searchsorted(self.t_ns, tq, side="right") - 1, 0, len(self) - 2)
        h_ns = self.t_ns[i + 1] - self.t_ns[i]
        s = (tq - self.t_ns[i]).astype(np.float64) / h_ns.astype(np.float64)
        h = h_ns.astype(np.float64) * 1e-9
        hc = h[:, None]

        # Position, velocity, acceleration: quintic Hermite and its derivatives.
        p0, v0, a0 = self.p_w[i], hc * self.v_w[i], hc**2 * self.a_w[i]
        p1, v1, a1 = self.p_w[i + 1], hc * self.v_w[i + 1], hc**2 * self.a_w[i + 1]
        coeffs = np.stack([p0, v0, a0, p1, v1, a1], axis=1)  # (Q, 6, 3)
        weights = [_powers(s, 5, d) @ _QUINTIC for d in range(3)]
        p = np.einsum("qk,qkj->qj", weights[0], coeffs)
        v = np.einsum("qk,qkj->qj", weights[1], coeffs) / hc
        a = np.einsum("qk,qkj->qj", weights[2], coeffs) / hc**2

        # Attitude: cubic Hermite in the tangent space at R_i.
        R0, R1 = self.R_w_b[i], self.R_w_b[i + 1]
        phi1 = so3_log(np.swapaxes(R0, -1, -2) @ R1)
        dphi0 = self.omega_b[i]
        dphi1 = np.einsum("qij,qj->qi", so3_left_jacobian_inv(-phi1), self.omega_b[i + 1])
        cub = _powers(s, 3, 0) @ _CUBIC
        phi = cub[:, 1:2] * hc * dphi0 + cub[:, 2:3] * phi1 + cub[:, 3:4] * hc * dphi1
        R = R0 @ so3_exp(phi)

        om_coeffs = np.stack(
            [self.omega_b[i], hc * self.alpha_b[i], self.omega_b[i + 1], hc * self.alpha_b[i + 1]], axis=1
        )
        om = np.einsum("qk,qkj->qj", cub, om_coeffs)
        al = np.einsum("qk,qkj->qj", _powers(s, 3, 1) @ _CUBIC, om_coeffs) / hc

        # Exactly at a sample: return the sample (no round-off from the basis or exp/log).
        j = np.searchsorted(self.t_ns, tq)
        exact = (j < len(self)) & (self.t_ns[np.minimum(j, len(self) - 1)] == tq)
        if np.any(exact):
            js = j[exact]
            p[exact], v[exact], a[exact] = self.p_w[js], self.v_w[js], self.a_w[js]
            R[exact], om[exact], al[exact] = self.R_w_b[js], self.omega_b[js], self.alpha_b[js]
        return VehicleTrajectory(tq, p, v, a, R, om, al)


def _check_rates(rate_hz: float, control_hz: float) -> int:
    if not (np.isfinite(rate_hz) and rate_hz > 0 and np.isfinite(control_hz) and control_hz > 0):
        raise VehicleError(f"rate_hz and control_hz must be positive, got {rate_hz}, {control_hz}")
    n_sub = round(rate_hz / control_hz)
    if n_sub < 1 or abs(n_sub * control_hz - rate_hz) > 1e-9 * rate_hz:
        raise VehicleError(f"rate_hz ({rate_hz}) must be an integer multiple of control_hz ({control_hz})")
    return int(n_sub)


def _check_waypoints(waypoints: ArrayLike, dim: int, name: str) -> FloatArray:
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != dim or wp.shape[0] < 2:
        raise VehicleError(f"{name}: waypoints must be (M >= 2, {dim}), got shape {wp.shape}")
    if not np.all(np.isfinite(wp)):
        raise VehicleError(f"{name}: waypoints contain NaN or inf")
    return wp


def _run(
    step: Callable[[FloatArray, FloatArray, FloatArray, float], FloatArray],
    x0: FloatArray,
    control: Callable[[FloatArray, float], FloatArray | None],
    rate_hz: float,
    n_sub: int,
    noise_std: FloatArray,
    rng: np.random.Generator,
    max_steps: int,
    name: str,
) -> FloatArray:
    """Closed loop: control at every n_sub-th sample, RK4 at the sample rate in between."""
    h = 1.0 / rate_hz
    xs = [x0]
    x = x0
    while True:
        k = len(xs) - 1
        u = control(x, k * h)
        if u is None:
            break
        if k >= max_steps:
            raise VehicleError(f"{name}: waypoints not reached within {max_steps * h:.1f} s (max_duration_s)")
        w = rng.normal(0.0, 1.0, size=noise_std.shape) * noise_std
        for _ in range(n_sub):
            x = step(x, u, w, h)
            xs.append(x)
    return np.stack(xs)


def _timestamps(n: int, rate_hz: float, t0_ns: int) -> IntArray:
    return np.asarray(t0_ns + np.round(np.arange(n) * (1e9 / rate_hz)), dtype=np.int64)


# Default gains (outputs: yaw-rate setpoint [rad/s], specific torque [rad/s^2], specific force [m/s^2]).
_GR_HEADING = PidGains(kp=2.0, output_min=-1.0, output_max=1.0, angular=True)
_GR_YAW_RATE = PidGains(kp=6.0, ki=3.0, output_min=-4.0, output_max=4.0, integral_min=-2.0, integral_max=2.0)
_GR_SPEED = PidGains(kp=3.0, ki=1.0, output_min=-1.5, output_max=1.5, integral_min=-1.0, integral_max=1.0)
# Quadrotor: velocity PID -> acceleration [m/s^2]; rate PID -> angular acceleration [rad/s^2].
_QR_VELOCITY = PidGains(kp=3.0, ki=0.5, output_min=-4.0, output_max=4.0, integral_min=-1.0, integral_max=1.0)
_QR_RATE = PidGains(kp=18.0, ki=2.0, output_min=-30.0, output_max=30.0, integral_min=-2.0, integral_max=2.0)


@dataclass(frozen=True)
class GroundRobotGains:
    """Cascaded PID of the ground robot: heading -> yaw-rate setpoint -> torque; speed -> force."""

    heading: PidGains = _GR_HEADING
    yaw_rate: PidGains = _GR_YAW_RATE
    speed: PidGains = _GR_SPEED
    stop_gain: float = 1.0  # [1/s] speed setpoint near the last waypoint: min(speed, stop_gain * distance)


def fly_ground_robot(
    waypoints_xy: ArrayLike,
    rate_hz: float = 200.0,
    speed: float = 1.0,
    seed: int = 0,
    *,
    z: float = 0.0,
    tolerance: float = 0.2,
    control_hz: float = 50.0,
    settle_s: float = 1.0,
    disturbance_std: tuple[float, float] = (0.05, 0.05),
    params: GroundRobotParams | None = None,
    gains: GroundRobotGains | None = None,
    max_duration_s: float | None = None,
    t0_ns: int = 0,
) -> VehicleTrajectory:
    """A dynamic unicycle (``dynamics.GroundRobot``) that starts at rest on waypoint 0, facing waypoint 1,
    and drives through the others in order (each within ``tolerance`` [m]) under PID control of heading
    and speed (notes 5.1), then brakes (speed setpoint 0) for ``settle_s``. z is constant.

    The speed setpoint is ``speed * max(0, cos(heading error))`` (turn before driving off), capped by
    ``stop_gain * distance`` on the last leg. ``disturbance_std`` is the standard deviation of the
    process noise w on the force and torque commands, drawn per control step from ``seed``.
    """
    wp = _check_waypoints(waypoints_xy, 2, "fly_ground_robot")
    n_sub = _check_rates(rate_hz, control_hz)
    if speed <= 0 or tolerance <= 0 or settle_s < 0:
        raise VehicleError(
            "fly_ground_robot: speed and tolerance must be > 0 and settle_s >= 0, "
            f"got {speed}, {tolerance}, {settle_s}"
        )
    system = GroundRobot(params)
    g = gains or GroundRobotGains()
    length = float(np.linalg.norm(np.diff(wp, axis=0), axis=1).sum())
    max_dur = max_duration_s if max_duration_s is not None else 3.0 * length / speed + 10.0 * len(wp) + 20.0
    rng = np.random.default_rng(seed)
    dt_c = 1.0 / control_hz
    heading, yaw_rate, speed_pid = Pid(g.heading), Pid(g.yaw_rate), Pid(g.speed)
    d0 = wp[1] - wp[0]
    x0 = np.array([wp[0, 0], wp[0, 1], np.arctan2(d0[1], d0[0]), 0.0, 0.0, 0.0, 0.0])
    target = 1
    hits: list[float] = []
    done_at: list[float] = []

    def control(x: FloatArray, t: float) -> FloatArray | None:
        nonlocal target
        d = wp[target] - x[:2]
        dist = float(np.hypot(d[0], d[1]))
        if not done_at and dist < tolerance:
            hits.append(t)
            if target == len(wp) - 1:
                done_at.append(t)
            else:
                target += 1
                d = wp[target] - x[:2]
                dist = float(np.hypot(d[0], d[1]))
        if done_at:
            if t - done_at[0] >= settle_s - 1e-12:
                return None
            omega_sp, v_sp = 0.0, 0.0
        else:
            psi_sp = float(np.arctan2(d[1], d[0]))
            omega_sp = float(heading.update(psi_sp, x[2], dt_c, measurement_rate=x[4]))
            err = float(wrap_angle(psi_sp - x[2]))
            v_sp = speed * max(0.0, np.cos(err))
            if target == len(wp) - 1:
                v_sp = min(v_sp, g.stop_gain * dist)
        tau = yaw_rate.update(omega_sp, x[4], dt_c, measurement_rate=system.yaw_accel(x))
        # Feed-forward of the known drag; the PI takes the rest (and the disturbance).
        f = speed_pid.update(v_sp, x[3], dt_c, measurement_rate=system.forward_accel(x))
        f = f + system.p.drag_v * x[3]
        return np.array([float(f), float(tau)])

    X = _run(
        lambda x, u, w, h: rk4_step(system, x, u, h, w),
        x0,
        control,
        rate_hz,
        n_sub,
        np.asarray(disturbance_std, dtype=np.float64),
        rng,
        int(np.ceil(max_dur * rate_hz)),
        "fly_ground_robot",
    )
    yaw, v, om = X[:, 2], X[:, 3], X[:, 4]
    R = C_z(yaw)
    a_body = np.stack([system.forward_accel(X), v * om, np.zeros_like(v)], axis=-1)
    zeros = np.zeros_like(v)
    return VehicleTrajectory(
        t_ns=_timestamps(len(X), rate_hz, t0_ns),
        p_w=np.stack([X[:, 0], X[:, 1], np.full_like(v, z)], axis=-1),
        v_w=np.stack([v * np.cos(yaw), v * np.sin(yaw), zeros], axis=-1),
        a_w=np.einsum("nij,nj->ni", R, a_body),
        R_w_b=R,
        omega_b=np.stack([zeros, zeros, om], axis=-1),
        alpha_b=np.stack([zeros, zeros, system.yaw_accel(X)], axis=-1),
        waypoint_hits_ns=t0_ns + np.round(np.asarray(hits) * 1e9).astype(np.int64),
    )


@dataclass(frozen=True)
class QuadrotorGains:
    """Cascaded quadrotor control: position P -> velocity PID -> acceleration -> thrust and attitude,
    attitude P -> body-rate setpoint -> rate PID -> angular acceleration -> torque."""

    position_kp: float = 1.2  # [1/s]
    velocity: PidGains = _QR_VELOCITY
    attitude_kp: float = 7.0  # [1/s]
    rate: PidGains = _QR_RATE
    max_tilt: float = float(np.deg2rad(25.0))
    max_rate: tuple[float, float, float] = (2.0, 2.0, 1.0)  # [rad/s] roll, pitch, yaw rate limits
    yaw_kp: float = 1.5  # [1/s] yaw error -> yaw rate setpoint


def _attitude_from_thrust(z_d: FloatArray, yaw: float) -> FloatArray:
    """R_w_b with body z along z_d and the body x axis in the vertical plane of the heading yaw."""
    x_c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    y_d = hat(z_d) @ x_c
    y_d /= np.linalg.norm(y_d)
    x_d = hat(y_d) @ z_d
    return np.stack([x_d, y_d, z_d], axis=-1)


def fly_quadrotor(
    waypoints: ArrayLike,
    rate_hz: float = 200.0,
    seed: int = 0,
    *,
    speed: float = 1.5,
    tolerance: float = 0.25,
    yaw: ArrayLike | None = None,
    control_hz: float = 100.0,
    settle_s: float = 1.0,
    disturbance_std: tuple[float, float, float, float] = (0.05, 2e-4, 2e-4, 2e-4),
    params: QuadrotorParams | None = None,
    gains: QuadrotorGains | None = None,
    max_duration_s: float | None = None,
    t0_ns: int = 0,
) -> VehicleTrajectory:
    """A quadrotor (``dynamics.Quadrotor``) that starts hovering on waypoint 0 and flies through the
    others in order (each within ``tolerance`` [m]), then hovers for ``settle_s``.

    Cascaded PID (notes 5.1): the velocity setpoint points at the current waypoint with magnitude
    ``speed`` (``min(speed, position_kp * distance)`` on the last leg); the velocity PID gives the
    desired acceleration, hence the thrust ``T = (a_des + g e3 + drag v) . z_b`` and the desired body z;
    the tilt is limited to ``max_tilt``. The yaw setpoint is ``yaw[j]`` for waypoint j, or (yaw=None)
    the horizontal direction of travel. Attitude errors ``e_R = vee(R_d^T R - R^T R_d) / 2`` give
    rate setpoints (limited to ``max_rate``), which a rate PID turns into torques.
    """
    wp = _check_waypoints(waypoints, 3, "fly_quadrotor")
    n_sub = _check_rates(rate_hz, control_hz)
    if speed <= 0 or tolerance <= 0 or settle_s < 0:
        raise VehicleError(
            "fly_quadrotor: speed and tolerance must be > 0 and settle_s >= 0, "
            f"got {speed}, {tolerance}, {settle_s}"
        )
    yaws = None if yaw is None else np.asarray(yaw, dtype=np.float64).reshape(-1)
    if yaws is not None and yaws.shape != (len(wp),):
        raise VehicleError(
            f"fly_quadrotor: yaw must have one angle per waypoint ({len(wp)}), got {yaws.shape}"
        )
    system = Quadrotor(params)
    g = gains or QuadrotorGains()
    grav = system.p.gravity
    length = float(np.linalg.norm(np.diff(wp, axis=0), axis=1).sum())
    max_dur = max_duration_s if max_duration_s is not None else 3.0 * length / speed + 10.0 * len(wp) + 20.0
    rng = np.random.default_rng(seed)
    dt_c = 1.0 / control_hz
    vel_pid, rate_pid = Pid(g.velocity, (3,)), Pid(g.rate, (3,))
    max_rate = np.asarray(g.max_rate, dtype=np.float64)
    a_h_max = grav * np.tan(g.max_tilt)

    d0 = wp[1] - wp[0]
    yaw0 = (
        float(yaws[0])
        if yaws is not None
        else float(np.arctan2(d0[1], d0[0]))
        if np.hypot(*d0[:2]) > 1e-9
        else 0.0
    )
    q0 = quat_from_matrix(C_z(yaw0))
    x0 = np.concatenate([wp[0], np.zeros(3), q0, np.zeros(3), [grav], np.zeros(3)])
    target = 1
    hits: list[float] = []
    done_at: list[float] = []
    yaw_sp = yaw0

    def control(x: FloatArray, t: float) -> FloatArray | None:
        nonlocal target, yaw_sp
        p, v, om = x[0:3], x[3:6], x[10:13]
        R = quat_to_matrix(x[6:10])
        d = wp[target] - p
        if not done_at and np.linalg.norm(d) < tolerance:
            hits.append(t)
            if target == len(wp) - 1:
                done_at.append(t)
            else:
                target += 1
                d = wp[target] - p
        if done_at and t - done_at[0] >= settle_s - 1e-12:
            return None
        dist = float(np.linalg.norm(d))
        last = target == len(wp) - 1
        v_mag = min(speed, g.position_kp * dist) if (last or done_at) else speed
        v_sp = d / dist * v_mag if dist > 1e-9 else np.zeros(3)
        if yaws is not None:
            yaw_sp = float(yaws[target])
        elif np.hypot(d[0], d[1]) > 2 * tolerance and not done_at:
            yaw_sp = float(np.arctan2(d[1], d[0]))
        a_des = vel_pid.update(v_sp, v, dt_c, measurement_rate=system.accel_w(x))
        a_h = np.linalg.norm(a_des[:2])
        if a_h > a_h_max:  # tilt limit
            a_des = np.concatenate([a_des[:2] * (a_h_max / a_h), a_des[2:]])
        thrust = a_des + np.array([0.0, 0.0, grav]) + system.p.drag * v
        z_d = thrust / np.linalg.norm(thrust)
        T_cmd = float(np.clip(thrust @ R[:, 2], 0.3 * grav, 2.0 * grav))
        # Attitude: geometric error for roll/pitch, wrapped heading error for yaw (rate-limited).
        R_d = _attitude_from_thrust(z_d, yaw_sp)
        e_R = 0.5 * vee(R_d.T @ R - R.T @ R_d)
        yaw_now = float(np.arctan2(R[1, 0], R[0, 0]))
        om_sp = -g.attitude_kp * e_R
        om_sp[2] = g.yaw_kp * float(wrap_angle(yaw_sp - yaw_now)) * R[2, 2]
        om_sp = np.clip(om_sp, -max_rate, max_rate)
        alpha_cmd = rate_pid.update(om_sp, om, dt_c, measurement_rate=system.alpha_b(x))
        tau = system.J * alpha_cmd + hat(om) @ (system.J * om)
        return np.concatenate([[T_cmd], tau])

    def step(x: FloatArray, u: FloatArray, w: FloatArray, h: float) -> FloatArray:
        xn = rk4_step(system, x, u, h, w)
        xn[6:10] = quat_normalize(xn[6:10])  # stay on the unit sphere (drift is O(h^5) per step)
        return xn

    X = _run(
        step,
        x0,
        control,
        rate_hz,
        n_sub,
        np.asarray(disturbance_std, dtype=np.float64),
        rng,
        int(np.ceil(max_dur * rate_hz)),
        "fly_quadrotor",
    )
    return VehicleTrajectory(
        t_ns=_timestamps(len(X), rate_hz, t0_ns),
        p_w=X[:, 0:3],
        v_w=X[:, 3:6],
        a_w=system.accel_w(X),
        R_w_b=quat_to_matrix(X[:, 6:10]),
        omega_b=X[:, 10:13],
        alpha_b=system.alpha_b(X),
        waypoint_hits_ns=t0_ns + np.round(np.asarray(hits) * 1e9).astype(np.int64),
    )


__all__ = [
    "GroundRobotGains",
    "QuadrotorGains",
    "VehicleError",
    "VehicleTrajectory",
    "fly_ground_robot",
    "fly_quadrotor",
]
