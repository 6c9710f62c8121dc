"""Factors and noise models of the backend against gtsam's own residuals and closed forms."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.backend.factors import FactorBuilder, FactorError, max_parallax_deg, pose_sigmas
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp, se3_inverse, transform_points
from slam_service.messages import Rig

RADTAN = (-0.28, 0.08, 0.001, -0.0007)
EQUI = (0.01, -0.003, 0.0005, -0.0001)


def rig(model: str = "radtan", kind: str = "mono", baseline: float | None = None, **kw: object) -> Rig:
    """A 640x480 rig; ``kw`` overrides CameraModel fields (``distortion`` replaces the model's)."""
    distortion = {"radtan": RadTan(*RADTAN), "equidistant": Equidistant(*EQUI), "none": None}[model]
    args: dict[str, object] = dict(
        width=640, height=480, fu=460.0, fv=455.0, cu=318.0, cv=242.0, distortion=distortion
    )
    args.update(kw)
    camera = CameraModel(**args)  # type: ignore[arg-type]
    return Rig(kind, camera, (0.11 if kind == "stereo" else 0.0) if baseline is None else baseline)  # type: ignore[arg-type]


def values_of(T_w_c: np.ndarray, p_w: np.ndarray) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(X(1), pose_to_gtsam(T_w_c))
    v.insert(L(2), np.asarray(p_w, dtype=np.float64))
    return v


def scene(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A camera pose and n points 1-8 m in front of it, within ~35 degrees of the axis."""
    T = se3_exp(np.concatenate([rng.normal(0, 0.3, 3), rng.normal(0, 1.0, 3)]))
    z = rng.uniform(1.0, 8.0, n)
    p_c = np.column_stack([rng.uniform(-0.6, 0.6, n) * z, rng.uniform(-0.45, 0.45, n) * z, z])
    return T, transform_points(T, p_c)


@pytest.mark.parametrize(
    ("model", "kind", "factor_type"),
    [
        ("radtan", "mono", gtsam.GenericProjectionFactorCal3DS2),
        ("equidistant", "mono", gtsam.GenericProjectionFactorCal3Fisheye),
        ("none", "mono", gtsam.GenericProjectionFactorCal3_S2),
        ("none", "stereo", gtsam.GenericStereoFactor3D),
    ],
)
def test_chi2_is_the_factor_residual(model: str, kind: str, factor_type: type) -> None:
    config = BackendConfig(pixel_sigma=0.8)
    b = FactorBuilder(rig(model, kind), config)
    rng = np.random.default_rng(0)
    T, P = scene(rng, 50)
    T_c_w = se3_inverse(T)
    pixels, valid = b.rig.camera.project(transform_points(T_c_w, P))
    uv = pixels + rng.normal(0, 2.0, pixels.shape)
    depth = transform_points(T_c_w, P)[:, 2]
    ur = (
        uv[:, 0] - b.rig.camera.fu * b.rig.baseline / depth + rng.normal(0, 2.0, 50)
        if kind == "stereo"
        else np.full(50, np.nan)
    )
    if kind == "stereo":
        ur[::5] = np.nan  # no right match: a mono observation of the rectified left camera
    chi2, bound, z = b.chi2(np.broadcast_to(T, (50, 4, 4)), P, uv, ur)
    np.testing.assert_allclose(z, depth)
    for i in range(50):
        f = b.observation(1, 2, float(uv[i, 0]), float(uv[i, 1]), float(ur[i]))
        stereo = kind == "stereo" and not np.isnan(ur[i])
        assert isinstance(
            f, factor_type if stereo or kind == "mono" else gtsam.GenericProjectionFactorCal3_S2
        )
        e = f.unwhitenedError(values_of(T, P[i]))
        assert e.shape == ((3,) if stereo else (2,))
        assert chi2[i] == pytest.approx(float(e @ e) / 0.8**2, rel=1e-9, abs=1e-9)
        assert bound[i] == (7.815 if stereo else 5.991)
    assert valid.any()


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), model=st.sampled_from(["radtan", "equidistant", "none"]))
def test_chi2_matches_gtsam_for_random_geometry(seed: int, model: str) -> None:
    rng = np.random.default_rng(seed)
    b = FactorBuilder(rig(model), BackendConfig())
    T, P = scene(rng, 1)
    uv = rng.uniform([0, 0], [640, 480])
    chi2, _, _ = b.chi2(T, P[0], uv, np.nan)
    e = b.observation(1, 2, float(uv[0]), float(uv[1]), math.nan).unwhitenedError(values_of(T, P[0]))
    assert float(chi2) == pytest.approx(float(e @ e), rel=1e-8, abs=1e-8)


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "none"])
@pytest.mark.parametrize("d", [0.5, 2.0, 10.0])
def test_robust_kernel_on_the_whitened_error(kernel: str, d: float) -> None:
    k = 1.7
    b = FactorBuilder(rig("none"), BackendConfig(robust_kernel=kernel, robust_threshold=k, pixel_sigma=0.5))
    T = np.eye(4)
    p = np.array([0.0, 0.0, 4.0])
    u0, v0 = b.rig.camera.cu, b.rig.camera.cv  # the point's pixel
    # A residual of d sigmas along u.
    f = b.observation(1, 2, u0 + d * 0.5, v0, math.nan)
    closed = {
        "huber": d * d / 2 if d <= k else k * d - k * k / 2,
        "cauchy": k * k / 2 * math.log1p(d * d / (k * k)),
        "none": d * d / 2,
    }[kernel]
    assert f.error(values_of(T, p)) == pytest.approx(closed, rel=1e-9)


def test_points_behind_the_camera_do_not_throw() -> None:
    for model, kind in [("radtan", "mono"), ("equidistant", "mono"), ("none", "stereo")]:
        b = FactorBuilder(rig(model, kind), BackendConfig())
        f = b.observation(1, 2, 300.0, 200.0, 290.0 if kind == "stereo" else math.nan)
        v = values_of(np.eye(4), np.array([0.1, 0.2, -3.0]))
        assert math.isfinite(f.error(v))  # gtsam's CheiralityException is not thrown
        graph = gtsam.NonlinearFactorGraph()
        graph.add(f)
        A, _ = graph.linearize(v).jacobian()
        assert not A.any()  # zero Jacobians: why the backend rejects such points before a solve
        chi2, _, depth = b.chi2(np.eye(4), np.array([0.1, 0.2, -3.0]), [300.0, 200.0], 290.0)
        assert math.isinf(float(chi2)) and float(depth) == -3.0


def test_is_stereo_needs_a_right_column_with_disparity() -> None:
    b = FactorBuilder(rig("none", "stereo"), BackendConfig(min_disparity_px=0.5))
    uv = np.array([[100.0, 50.0]] * 4)
    assert b.is_stereo(uv, [np.nan, 99.6, 99.5, 90.0]).tolist() == [False, False, True, True]
    assert isinstance(b.observation(1, 2, 100.0, 50.0, 99.6), gtsam.GenericProjectionFactorCal3_S2)
    mono = FactorBuilder(rig("radtan"), BackendConfig())
    assert not mono.is_stereo(uv, [90.0] * 4).any()


def test_priors() -> None:
    b = FactorBuilder(rig("none", "stereo"), BackendConfig(gauge_sigma_rot=1e-3, gauge_sigma_trans=2e-3))
    T = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]))
    v = gtsam.Values()
    # Rotation first in gtsam's Pose3 tangent: a rotation of 1e-3 rad is one sigma, a shift of 2e-3 m one.
    v.insert(X(1), pose_to_gtsam(T @ se3_exp(np.array([1e-3, 0, 0, 0, 0, 0]))))
    v.insert(X(2), pose_to_gtsam(T @ se3_exp(np.array([0, 0, 0, 0, 2e-3, 0]))))
    assert b.pose_prior(1, T, b.gauge_sigmas).error(v) == pytest.approx(0.5, rel=1e-6)
    assert b.pose_prior(2, T, b.gauge_sigmas).error(v) == pytest.approx(0.5, rel=1e-6)
    np.testing.assert_array_equal(pose_sigmas(1.0, 2.0), [1, 1, 1, 2, 2, 2])
    c1, c2 = v.atPose3(X(1)).translation(), v.atPose3(X(2)).translation()
    d = float(np.linalg.norm(c1 - c2))
    assert b.scale_prior(1, 2, d + 0.01, 0.01).error(v) == pytest.approx(0.5, rel=1e-6)
    v.insert(L(3), np.array([1.0, 2.0, 3.0]))
    assert b.landmark_prior(3, [1.0, 2.0, 3.5], 0.5).error(v) == pytest.approx(0.5, rel=1e-9)


def test_bearings_and_parallax() -> None:
    b = FactorBuilder(rig("radtan"), BackendConfig())
    rng = np.random.default_rng(3)
    T, P = scene(rng, 20)
    pixels, _ = b.rig.camera.project(transform_points(se3_inverse(T), P))
    rays, ok = b.bearings_w(np.broadcast_to(T, (20, 4, 4)), pixels)
    expected = (P - T[:3, 3]) / np.linalg.norm(P - T[:3, 3], axis=1, keepdims=True)
    assert ok.all()
    np.testing.assert_allclose(rays, expected, atol=1e-9)
    a = np.radians([0.0, 3.0, 10.0])
    r = np.column_stack([np.sin(a), np.zeros(3), np.cos(a)])
    assert max_parallax_deg(r) == pytest.approx(10.0)
    assert max_parallax_deg(r[:1]) == 0.0


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        (dict(model="radtan", kind="stereo"), r"Rig\.camera of a stereo rig must be rectified"),
        (dict(model="equidistant", kind="stereo"), "rectified"),
        (dict(model="none", kind="stereo", skew=1.0), "rectified"),
        (dict(model="none", kind="stereo", baseline=0.0), r"Rig\.baseline"),
        (dict(model="none", kind="stereo", baseline=math.nan), r"Rig\.baseline"),
        (dict(model="radtan", distortion=RadTan(0.1, 0.0, 0.0, 0.0, 0.01)), r"Rig\.camera\.distortion.*k3"),
        (dict(model="none", kind="rgbd"), r"Rig\.kind"),
    ],
)
def test_rigs_the_factors_cannot_represent(kw: dict[str, object], match: str) -> None:
    model = str(kw.pop("model"))
    kind = str(kw.pop("kind", "mono"))
    with pytest.raises(FactorError, match=match):
        FactorBuilder(rig(model, kind, **kw), BackendConfig())  # type: ignore[arg-type]
    assert issubclass(FactorError, ValueError)


def test_a_rig_without_a_camera_model_is_named() -> None:
    fields = dict(width=640, height=480, fu=460.0, fv=455.0, cu=318.0, cv=242.0)
    with pytest.raises(FactorError, match=r"Rig\.camera must be a CameraModel, got dict"):
        FactorBuilder(Rig("mono", fields), BackendConfig())  # type: ignore[arg-type]


def test_the_factors_use_the_rigs_camera_itself() -> None:
    r = rig("equidistant")
    b = FactorBuilder(r, BackendConfig())
    assert b.camera is r.camera
    assert isinstance(b.cal, gtsam.Cal3Fisheye) and b.cal.k1() == EQUI[0] and b.cal.fy() == 455.0


def test_config_rejects_unknown_keys_and_bad_lags() -> None:
    with pytest.raises(ValueError):
        BackendConfig(lagg=3)  # type: ignore[call-arg]
    with pytest.raises(ValueError):
        BackendConfig(lag=2.5)
    with pytest.raises(ValueError):
        BackendConfig(lag=1)
    assert BackendConfig(lag_unit="seconds", lag=0.3).lag == 0.3
    assert BackendConfig.model_validate(BackendConfig().model_dump()) == BackendConfig()


def test_the_other_sensors_kinds_only_with_the_extrinsic() -> None:
    visual = FactorBuilder(rig(), BackendConfig())
    assert visual.imu_kind is None and visual.odometry_kind is None and visual.imu_params is None
    T_b_c = se3_exp(np.array([0.1, 0.2, -0.3, 0.1, 0.0, -0.03]))
    inertial = FactorBuilder(rig(), BackendConfig(), T_b_c=T_b_c)
    assert inertial.imu_kind is not None and inertial.odometry_kind is not None
    np.testing.assert_array_equal(inertial.imu_kind.T_b_c, T_b_c)
    assert inertial.imu_params is not None
    assert inertial.imu_params.n_gravity == pytest.approx(np.array([0.0, 0.0, -9.81]))
