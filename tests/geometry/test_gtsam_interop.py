"""gtsam conversions: our projection against gtsam's PinholeCamera* (pixels and Jacobians), round trips."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan, project_world
from slam_service.geometry.gtsam_interop import (
    GtsamInteropError,
    from_gtsam_cal,
    pose_from_gtsam,
    pose_to_gtsam,
    to_gtsam_cal,
)
from tests.support.cameras import EUROC_CAM0

CAMERAS = {
    "pinhole": (CameraModel(640, 480, 500.0, 490.0, 320.0, 240.0, skew=2.0), gtsam.PinholeCameraCal3_S2),
    "radtan": (
        CameraModel(
            640, 480, 500.0, 490.0, 320.0, 240.0, skew=-1.5, distortion=RadTan(-0.3, 0.1, 1e-3, -2e-3)
        ),
        gtsam.PinholeCameraCal3DS2,
    ),
    "euroc": (EUROC_CAM0, gtsam.PinholeCameraCal3DS2),
    "fisheye": (
        CameraModel(
            512, 512, 190.0, 191.0, 255.0, 256.0, skew=0.5, distortion=Equidistant(0.01, -0.02, 0.003, -0.001)
        ),
        gtsam.PinholeCameraCal3Fisheye,
    ),
}


def random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.5, size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_project_matches_gtsam(name: str) -> None:
    cam, pinhole_type = CAMERAS[name]
    rng = np.random.default_rng(7)
    T_w_c = random_pose(rng)
    T_c_w = np.linalg.inv(T_w_c)
    p_c = np.column_stack([rng.uniform(-0.6, 0.6, (100, 2)), np.ones(100)]) * rng.uniform(0.5, 10, (100, 1))
    p_w = (T_w_c[:3, :3] @ p_c.T).T + T_w_c[:3, 3]
    ours, valid = project_world(cam, T_c_w, p_w)
    assert np.isfinite(ours).all()
    gcam = pinhole_type(pose_to_gtsam(T_w_c), to_gtsam_cal(cam))
    theirs = np.array([gcam.project(p) for p in p_w])
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
    # Jacobian d pixel / d p_w = (d pixel / d p_c) R_c_w, against gtsam's Dpoint.
    _px, J = cam.project_jacobian(p_c)
    for i in range(0, 100, 10):
        Dpoint = np.zeros((2, 3), order="F")
        gcam.project(p_w[i], None, Dpoint, None)
        np.testing.assert_allclose(J[i] @ T_c_w[:3, :3], Dpoint, rtol=1e-9, atol=1e-9 * np.abs(Dpoint).max())
    # Behind the camera gtsam refuses to project (cheirality); ours reports the point invalid.
    behind_w = T_w_c[:3, :3] @ np.array([0.1, 0.0, -2.0]) + T_w_c[:3, 3]
    with pytest.raises(RuntimeError):
        gcam.project(behind_w)
    _, behind_valid = project_world(cam, T_c_w, behind_w)
    assert not behind_valid
    assert valid.any()


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_unproject_matches_gtsam_uncalibrate(name: str) -> None:
    """gtsam's uncalibrate (distort + K) of our undistorted coordinates gives back the pixel."""
    cam, _ = CAMERAS[name]
    rng = np.random.default_rng(1)
    px = np.column_stack([rng.uniform(0, cam.width - 1, 200), rng.uniform(0, cam.height - 1, 200)])
    if name == "fisheye":  # its image corners lie beyond 90 degrees from the axis: keep a central disc
        px = px[np.hypot(px[:, 0] - cam.cu, px[:, 1] - cam.cv) < 250.0]
    rays, ok = cam.unproject(px)
    assert ok.all()
    cal = to_gtsam_cal(cam)
    back = np.array([cal.uncalibrate(r[:2] / r[2]) for r in rays])
    np.testing.assert_allclose(back, px, atol=1e-9)


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_calibration_round_trip(name: str) -> None:
    cam, _ = CAMERAS[name]
    cal = to_gtsam_cal(cam)
    assert type(cal) is {"pinhole": gtsam.Cal3_S2, "fisheye": gtsam.Cal3Fisheye}.get(name, gtsam.Cal3DS2)
    assert from_gtsam_cal(cal, cam.width, cam.height) == cam
    np.testing.assert_allclose(cal.K(), cam.K, rtol=0, atol=0)


def test_k3_cannot_be_represented() -> None:
    cam = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, distortion=RadTan(-0.1, 0.01, 0.0, 0.0, 0.001))
    with pytest.raises(CameraError, match="k3"):
        to_gtsam_cal(cam)
    with pytest.raises(GtsamInteropError, match="unsupported"):
        from_gtsam_cal(gtsam.Cal3Bundler(), 640, 480)  # type: ignore[arg-type]


def test_pose_round_trip_matches_gtsam_semantics() -> None:
    rng = np.random.default_rng(4)
    for _ in range(20):
        T = random_pose(rng)
        pose = pose_to_gtsam(T)
        np.testing.assert_allclose(pose_from_gtsam(pose), T, atol=1e-12)
        p = rng.normal(size=3)
        # gtsam's Pose3 maps like our T_a_b: transformFrom(p_b) = R p_b + t.
        np.testing.assert_allclose(pose.transformFrom(p), T[:3, :3] @ p + T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(pose_from_gtsam(pose.inverse()), np.linalg.inv(T), atol=1e-12)


def test_pose_to_gtsam_rejects_non_rigid() -> None:
    T = np.eye(4)
    T[0, 0] = 1.01
    with pytest.raises(GtsamInteropError, match="rigid"):
        pose_to_gtsam(T)
    T = np.diag([1.0, 1.0, -1.0, 1.0])  # a reflection
    with pytest.raises(GtsamInteropError, match="rigid"):
        pose_to_gtsam(T)
    with pytest.raises(GtsamInteropError, match="4x4"):
        pose_to_gtsam(np.eye(3))
    T = np.eye(4)
    T[3, 0] = 1.0
    with pytest.raises(GtsamInteropError, match="rigid"):
        pose_to_gtsam(T)
