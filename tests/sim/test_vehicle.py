"""Vehicles (notes 3.1, 5.1): waypoints reached, limits respected, dense states consistent with their
derivatives (Simpson's rule inside each control period, where the solution is smooth), and ``at``
interpolation against the same flight sampled at twice the rate."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.geometry.lie import so3_log
from slam_service.geometry.rotations import is_rotation_matrix
from slam_service.sim.vehicle import VehicleError, VehicleTrajectory, fly_ground_robot, fly_quadrotor

GROUND_WP = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0], [0.0, 0.5]])
QUAD_WP = np.array([[0.0, 0.0, 1.0], [3.0, 0.0, 1.5], [3.0, 3.0, 2.0], [0.0, 3.0, 1.0]])


@pytest.fixture(scope="module")
def ground() -> VehicleTrajectory:
    return fly_ground_robot(GROUND_WP, rate_hz=200.0, speed=1.0, seed=3)


@pytest.fixture(scope="module")
def quad() -> VehicleTrajectory:
    return fly_quadrotor(QUAD_WP, rate_hz=200.0, seed=3)


def _assert_reaches(traj: VehicleTrajectory, wp: np.ndarray, tol: float) -> None:
    """Every waypoint after the first is passed within tol, in order, at the recorded hit times."""
    assert len(traj.waypoint_hits_ns) == len(wp) - 1
    assert np.all(np.diff(traj.waypoint_hits_ns) > 0)
    idx = np.searchsorted(traj.t_ns, traj.waypoint_hits_ns)
    d = np.linalg.norm(traj.p_w[idx, : wp.shape[1]] - wp[1:], axis=1)
    assert np.all(d < tol), d


def test_ground_robot_reaches_all_waypoints_within_limits(ground: VehicleTrajectory) -> None:
    _assert_reaches(ground, GROUND_WP, 0.2)
    speed = np.linalg.norm(ground.v_w, axis=1)
    assert speed.max() < 1.1
    assert np.abs(ground.omega_b[:, 2]).max() < 1.1  # heading loop limits the yaw rate to 1 rad/s
    np.testing.assert_array_equal(ground.p_w[:, 2], 0.0)  # z constant
    np.testing.assert_array_equal(ground.omega_b[:, :2], 0.0)  # planar: rotation about z only
    assert speed[0] == 0.0 and speed[-1] < 0.1  # starts at rest, brakes at the end
    assert np.all(is_rotation_matrix(ground.R_w_b, 1e-12))
    # The body x axis is the direction of travel (a unicycle does not slip sideways).
    v_body = np.einsum("nji,nj->ni", ground.R_w_b, ground.v_w)
    np.testing.assert_allclose(v_body[:, 1:], 0.0, atol=1e-12)


def test_quadrotor_reaches_all_waypoints_with_realistic_motion(quad: VehicleTrajectory) -> None:
    _assert_reaches(quad, QUAD_WP, 0.25)
    tilt = np.degrees(np.arccos(np.clip(quad.R_w_b[:, 2, 2], -1, 1)))
    assert tilt.max() < 35.0
    assert np.linalg.norm(quad.v_w, axis=1).max() < 2.0
    assert np.linalg.norm(quad.a_w, axis=1).max() < 8.0
    assert np.abs(quad.omega_b).max() < 3.0
    assert np.all(is_rotation_matrix(quad.R_w_b, 1e-12))
    np.testing.assert_allclose(quad.p_w[0], QUAD_WP[0])
    assert np.linalg.norm(quad.v_w[-1]) < 0.1  # hovers at the end


def _simpson_residual(x: np.ndarray, dx: np.ndarray, h: float, n_sub: int) -> float:
    """max |x[k+2] - x[k] - h/3 (dx[k] + 4 dx[k+1] + dx[k+2])| over pairs inside one control period."""
    starts = np.array([k for k in range(0, len(x) - 2, 2) if (k % n_sub) + 2 <= n_sub])
    lhs = x[starts + 2] - x[starts]
    rhs = h / 3.0 * (dx[starts] + 4.0 * dx[starts + 1] + dx[starts + 2])
    return float(np.abs(lhs - rhs).max())


# Simpson's truncation error (h^5 / 90 times the 4th derivative) is the floor: the quadrotor's 30 ms motor
# lag makes its higher derivatives large. A finite-difference acceleration would miss by ~1e-4.
@pytest.mark.parametrize(
    ("name", "n_sub", "tols"), [("ground", 4, (1e-9, 1e-8, 3e-8)), ("quad", 2, (2e-8, 1e-6, 1e-5))]
)
def test_dense_states_are_the_true_derivatives(
    name: str, n_sub: int, tols: tuple[float, float, float], request: pytest.FixtureRequest
) -> None:
    traj: VehicleTrajectory = request.getfixturevalue(name)
    h = 1.0 / 200.0
    assert _simpson_residual(traj.p_w, traj.v_w, h, n_sub) < tols[0]
    assert _simpson_residual(traj.v_w, traj.a_w, h, n_sub) < tols[1]
    assert _simpson_residual(traj.omega_b, traj.alpha_b, h, n_sub) < tols[2]
    # Attitude: the relative rotation over one step is the integrated body rate (central difference).
    phi = so3_log(np.swapaxes(traj.R_w_b[:-1], 1, 2) @ traj.R_w_b[1:])
    np.testing.assert_allclose(phi / h, 0.5 * (traj.omega_b[:-1] + traj.omega_b[1:]), atol=2e-3)


def test_at_interpolates_the_flight_sampled_at_twice_the_rate(quad: VehicleTrajectory) -> None:
    fine = fly_quadrotor(QUAD_WP, rate_hz=400.0, seed=3)
    n = min(2 * len(quad) - 1, len(fine))
    mids = fine.t_ns[1:n:2]
    q = quad.at(mids)
    ref = VehicleTrajectory(
        mids, fine.p_w[1:n:2], fine.v_w[1:n:2], fine.a_w[1:n:2], fine.R_w_b[1:n:2], fine.omega_b[1:n:2],
        fine.alpha_b[1:n:2],
    )  # fmt: skip
    np.testing.assert_allclose(q.p_w, ref.p_w, atol=1e-6)
    np.testing.assert_allclose(q.v_w, ref.v_w, atol=1e-5)
    np.testing.assert_allclose(q.a_w, ref.a_w, atol=1e-3)
    rot_err = np.linalg.norm(so3_log(np.swapaxes(q.R_w_b, 1, 2) @ ref.R_w_b), axis=1)
    assert rot_err.max() < 1e-6
    np.testing.assert_allclose(q.omega_b, ref.omega_b, atol=1e-4)
    assert np.all(is_rotation_matrix(q.R_w_b, 1e-12))


def test_at_returns_samples_exactly_and_rejects_times_outside(ground: VehicleTrajectory) -> None:
    q = ground.at(ground.t_ns[[0, 7, len(ground) - 1]])
    np.testing.assert_array_equal(q.p_w, ground.p_w[[0, 7, len(ground) - 1]])
    np.testing.assert_array_equal(q.R_w_b, ground.R_w_b[[0, 7, len(ground) - 1]])
    T = ground.T_w_b()
    assert T.shape == (len(ground), 4, 4)
    np.testing.assert_array_equal(T[:, :3, 3], ground.p_w)
    with pytest.raises(VehicleError, match="must lie in"):
        ground.at([ground.t_ns[-1] + 1])


def test_seeds_are_reproducible() -> None:
    wp = np.array([[0.0, 0.0], [2.0, 1.0]])
    a = fly_ground_robot(wp, seed=5)
    b = fly_ground_robot(wp, seed=5)
    c = fly_ground_robot(wp, seed=6)
    np.testing.assert_array_equal(a.p_w, b.p_w)
    assert len(a) != len(c) or not np.array_equal(a.p_w, c.p_w)


def test_bad_input_raises() -> None:
    with pytest.raises(VehicleError, match="waypoints must be"):
        fly_ground_robot(np.zeros((1, 2)))
    with pytest.raises(VehicleError, match="integer multiple"):
        fly_ground_robot(np.array([[0.0, 0.0], [1.0, 0.0]]), rate_hz=200.0, control_hz=30.0)
    with pytest.raises(VehicleError, match="not reached"):
        fly_quadrotor(np.array([[0.0, 0.0, 1.0], [50.0, 0.0, 1.0]]), max_duration_s=2.0)
    with pytest.raises(VehicleError, match="increase strictly"):
        z = np.zeros((2, 3))
        VehicleTrajectory(np.array([0, 0]), z, z, z, np.stack([np.eye(3)] * 2), z, z)
