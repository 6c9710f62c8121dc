"""A loop's correction with the IMU on keeps only its rotation about gravity (pipeline/loop_closing.py,
``about_gravity``), checked against rotations built from scipy."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from slam_service.pipeline.loop_closing import about_gravity


def test_about_gravity_keeps_the_yaw_and_where_the_keyframe_goes() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        R_w_g = Rotation.random(random_state=rng).as_matrix()  # W is not gravity-aligned
        g = R_w_g[:, 2]
        yaw = rng.uniform(-0.5, 0.5)
        tilt = Rotation.from_rotvec(0.01 * np.cross(g, rng.normal(size=3))).as_matrix()  # off the axis
        correction = np.eye(4)
        correction[:3, :3] = tilt @ Rotation.from_rotvec(yaw * g).as_matrix()
        correction[:3, 3] = rng.normal(size=3)
        T_kf = np.eye(4)
        T_kf[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        T_kf[:3, 3] = rng.normal(size=3) * 3.0
        out = about_gravity(correction, T_kf, R_w_g)
        np.testing.assert_allclose(out[:3, :3] @ g, g, atol=1e-12)  # a rotation about gravity
        angle = Rotation.from_matrix(out[:3, :3]).as_rotvec() @ g
        assert abs(angle - yaw) < 0.02  # the yaw, less what the small tilt adds to it
        # the keyframe's centre goes where the full correction takes it
        c = T_kf[:3, 3]
        np.testing.assert_allclose(out[:3, :3] @ c + out[:3, 3], correction[:3, :3] @ c + correction[:3, 3])
