"""service.session_setup: the session setup JSON and its cameras (parsed, written back, refused)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import se3_exp
from slam_service.service.engine_errors import EngineError
from slam_service.service.session_setup import (
    FUSED_IMU_SENSORS,
    SessionSetup,
    camera_from_document,
    camera_to_document,
    distortion_fault,
    fuses_imu,
    unused_samples_reason,
)
from tests.support.cameras import EUROC_CAM0


def _pose(rng: np.random.Generator) -> np.ndarray:
    return se3_exp(rng.normal(size=6) * [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])


def _rgbd_setup() -> SessionSetup:
    cam = CameraModel(640, 480, 585.0, 586.0, 319.5, 239.5, 0.0, RadTan(0.1, -0.02, 1e-3, 2e-4, 0.0))
    return SessionSetup("rgbd", (cam,), (np.eye(4),), 5000.0, (0.0, 65535.0))


def _stereo_doc() -> dict[str, Any]:
    T_b_c1 = np.eye(4)
    T_b_c1[0, 3] = 0.11
    return {
        "sensor": "stereo",
        "cameras": [
            {
                "model": "pinhole",
                "width": 752,
                "height": 480,
                "intrinsics": {"fu": 458.6, "fv": 457.3, "cu": 367.2, "cv": 248.4},
                "distortion": {"model": "radtan", "coefficients": [-0.28, 0.07, 2e-4, 2e-5]},
            },
            {
                "model": "pinhole",
                "width": 752,
                "height": 480,
                "intrinsics": {"fu": 457.6, "fv": 456.1, "cu": 379.9, "cv": 255.2},
                "distortion": {"model": "radtan", "coefficients": [-0.28, 0.07, -1e-4, -5e-5]},
                "T_b_c": T_b_c1.tolist(),
            },
        ],
    }


# --- the session setup JSON --------------------------------------------------------------------------


def test_stereo_document_parses_into_cameras_and_extrinsics() -> None:
    setup = SessionSetup.from_document(_stereo_doc())
    assert setup.sensor == "stereo" and setup.pipeline_mode == "stereo" and setup.warnings == ()
    left = setup.cameras[0]
    assert (left.width, left.height, left.fu, left.cu) == (752, 480, 458.6, 367.2)
    assert left.distortion == RadTan(-0.28, 0.07, 2e-4, 2e-5, 0.0)
    np.testing.assert_array_equal(setup.T_b_c[0], np.eye(4))  # omitted on the first camera: identity
    assert setup.T_b_c[1][0, 3] == 0.11


@settings(max_examples=200, deadline=None)
@given(
    st.integers(16, 4096),
    st.integers(16, 4096),
    st.floats(1.0, 5000.0),
    st.floats(1.0, 5000.0),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
    st.sampled_from(["none", "radtan4", "radtan5", "equidistant"]),
    st.lists(st.floats(-0.5, 0.5), min_size=5, max_size=5),
    st.integers(0, 2**32 - 1),
)
def test_camera_document_round_trip_is_exact(
    w: int, h: int, fu: float, fv: float, cx: float, cy: float, kind: str, k: list[float], seed: int
) -> None:
    dist: RadTan | Equidistant | None = {
        "none": None,
        "radtan4": RadTan(k[0], k[1], k[2] * 0.01, k[3] * 0.01, 0.0),
        "radtan5": RadTan(k[0], k[1], k[2] * 0.01, k[3] * 0.01, k[4] + 1e-3),
        "equidistant": Equidistant(*(c * 0.1 for c in k[:4])),
    }[kind]
    cam = CameraModel(w, h, fu, fv, cx * (w - 1), cy * (h - 1), 0.0, dist)
    T = _pose(np.random.default_rng(seed))
    doc = json.loads(json.dumps(camera_to_document(cam, T)))  # through real JSON text
    cam2, T2 = camera_from_document(doc)
    assert cam2 == cam
    np.testing.assert_array_equal(T2, T)
    assert doc["model"] == ("fisheye" if kind == "equidistant" else "pinhole")


def test_setup_document_round_trip_and_api_schema() -> None:
    setup = _rgbd_setup()
    doc = setup.to_document()
    back = SessionSetup.from_document(json.loads(json.dumps(doc)))
    assert (
        back.cameras == setup.cameras and back.depth_scale == 5000.0 and back.depth_invalid == (0.0, 65535.0)
    )
    np.testing.assert_array_equal(back.T_b_c[0], setup.T_b_c[0])
    # the document is what POST /v1/sessions takes (the API's own schema is the oracle, when present)
    try:
        from api.schemas import SessionCreate
    except ImportError:
        pytest.skip("api.schemas is not importable here")
    parsed = SessionCreate.model_validate(doc)
    assert SessionSetup.from_document(parsed.model_dump()).cameras == setup.cameras
    stereo = SessionCreate.model_validate(_stereo_doc())
    assert (
        SessionSetup.from_document(stereo.model_dump()).cameras
        == SessionSetup.from_document(_stereo_doc()).cameras
    )


IMU_DOC = {
    "gyro_noise_density": 1.6968e-4,
    "gyro_random_walk": 1.9393e-5,
    "accel_noise_density": 2.0e-3,
    "accel_random_walk": 3.0e-3,
    "rate_hz": 200.0,
}


def test_every_inertial_sensor_fuses_the_imu() -> None:
    doc = _stereo_doc() | {"sensor": "stereo-inertial", "imu": IMU_DOC}
    setup = SessionSetup.from_document(doc)
    assert setup.pipeline_mode == "stereo" and setup.inertial and setup.warnings == ()
    assert FUSED_IMU_SENSORS == {"mono-inertial", "stereo-inertial", "rgbd-inertial"}
    assert fuses_imu("stereo-inertial") and not fuses_imu("stereo")
    assert setup.imu is not None and setup.imu.noise == {k: v for k, v in IMU_DOC.items() if k != "rate_hz"}
    assert setup.imu.time_offset_ns == 0
    back = SessionSetup.from_document(json.loads(json.dumps(setup.to_document())))
    assert back.imu == setup.imu
    mono = SessionSetup.from_document(
        {"sensor": "mono-inertial", "cameras": doc["cameras"][:1], "imu": IMU_DOC}
    )
    assert mono.pipeline_mode == "mono" and mono.inertial and mono.warnings == ()
    # the API's schema takes the same block, with the same values (time_offset_s defaults to 0)
    try:
        from api.schemas import SessionCreate
    except ImportError:
        pytest.skip("api.schemas is not importable here")
    doc["cameras"][0] = doc["cameras"][0] | {"T_b_c": np.eye(4).tolist()}  # the API wants it explicit
    parsed = SessionCreate.model_validate(doc).model_dump(mode="json")
    assert SessionSetup.from_document(parsed).imu == setup.imu


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["imu"].pop("gyro_noise_density"), "setup.imu.gyro_noise_density is missing"),
        (lambda d: d["imu"].update(accel_random_walk=0.0), "setup.imu.accel_random_walk must be > 0"),
        (lambda d: d["imu"].update(rate_hz=float("nan")), "setup.imu.rate_hz must be a finite number"),
        (lambda d: d["imu"].update(gyro_random_walk="1e-5"), "setup.imu.gyro_random_walk must be a finite"),
        (lambda d: d["imu"].update(time_offset_s=2.0), "setup.imu.time_offset_s must lie in (-1, 1) s"),
        (lambda d: d["imu"].update(gravity=9.81), "setup.imu.gravity is not a field"),
        (lambda d: d.update(imu=[1, 2]), "setup.imu must be an object"),
        (lambda d: d.update(sensor="stereo"), "setup.imu is only for the inertial sensors, not 'stereo'"),
    ],
)
def test_bad_imu_blocks_name_the_field(change: Any, message: str) -> None:
    doc = json.loads(json.dumps(_stereo_doc() | {"sensor": "stereo-inertial", "imu": IMU_DOC}))
    change(doc)
    with pytest.raises(EngineError) as e:
        SessionSetup.from_document(doc)
    assert message in str(e.value)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("sensor"), "setup.sensor is missing"),
        (lambda d: d.update(sensor="lidar"), "sensor must be one of"),
        (lambda d: d.update(cameras=d["cameras"][:1]), "takes 2 camera"),
        (lambda d: d.update(cameras=[]), "non-empty list"),
        (lambda d: d["cameras"][0].update(model="orthographic"), "setup.cameras[0].model"),
        (lambda d: d["cameras"][1]["intrinsics"].pop("fu"), "setup.cameras[1].intrinsics.fu is missing"),
        (lambda d: d["cameras"][0]["intrinsics"].update(fv=float("nan")), "intrinsics.fv must be a finite"),
        (lambda d: d["cameras"][0]["intrinsics"].update(fu=-3.0), "setup.cameras[0]: CameraModel focal"),
        (lambda d: d["cameras"][0].update(width=0), "CameraModel.width"),
        (lambda d: d["cameras"][0]["distortion"].update(coefficients=[0.1]), "got 'radtan' with 1"),
        (lambda d: d["cameras"][0]["distortion"].update(model="equidistant"), "a pinhole camera takes"),
        (lambda d: d["cameras"][1].update(T_b_c=[[1, 0, 0, 0]] * 4), "T_b_c is not a rigid transform"),
        (lambda d: d["cameras"][1].update(T_b_c=[[1, 2], [3, 4]]), "4 rows of 4 finite numbers"),
    ],
)
def test_bad_setup_documents_name_the_field(change: Any, message: str) -> None:
    doc = json.loads(json.dumps(_stereo_doc()))
    change(doc)
    with pytest.raises(EngineError) as e:
        SessionSetup.from_document(doc)
    assert message in str(e.value)


def test_rgbd_setup_needs_depth() -> None:
    doc = _rgbd_setup().to_document()
    del doc["depth"]
    with pytest.raises(EngineError, match=r"setup\.depth is missing"):
        SessionSetup.from_document(doc)
    doc["depth"] = {"scale": -1}
    with pytest.raises(EngineError, match="depth scale must be a positive"):
        SessionSetup.from_document(doc)


# ------------------------------------------------------------------------------- distortion bounds
def _centred(width: int, height: int, f: float, distortion: RadTan | Equidistant) -> CameraModel:
    return CameraModel(width, height, f, f, (width - 1) / 2, (height - 1) / 2, 0.0, distortion)


@pytest.mark.parametrize("k1", [-0.3, -0.8])
@pytest.mark.parametrize(("ratio", "inverts"), [(0.99, True), (1.01, False)])
def test_radtan_inverts_exactly_up_to_its_fold(k1: float, ratio: float, inverts: bool) -> None:
    """r_d = r (1 + k1 r^2) peaks at r = 1 / sqrt(-3 k1) with r_d = (2/3) / sqrt(-3 k1): an image whose
    corner lies beyond that distorted radius has pixels with no ray, one within it has none such."""
    rd_max = (2.0 / 3.0) / np.sqrt(-3.0 * k1)
    w, h = 640, 480
    f = np.hypot(w / 2, h / 2) / (ratio * rd_max)  # the corner's distorted radius is ratio * rd_max
    fault = distortion_fault(_centred(w, h, f, RadTan(k1=k1, p1=1e-6)))
    if inverts:
        assert fault is None
    else:
        assert fault is not None and fault.coefficient == 0  # k1 alone: with it 0 the image inverts
        assert abs(abs(fault.pixel[0] - (w - 1) / 2) - w / 2) < 1e-9  # a corner
        assert fault.message.startswith(f"coefficients[0] (k1 = {k1:g}) makes the radtan distortion")


@pytest.mark.parametrize(("ratio", "inverts"), [(0.99, True), (1.01, False)])
def test_equidistant_inverts_over_the_inscribed_circle_up_to_its_fold(ratio: float, inverts: bool) -> None:
    """theta_d = theta (1 + k1 theta^2) peaks at theta = 1 / sqrt(-3 k1) < pi / 2 for k1 = -0.2; the
    corners outside the inscribed circle are not required to invert (a fisheye's view ends there)."""
    k1 = -0.2
    theta = 1.0 / np.sqrt(-3.0 * k1)
    td_max = theta * (1.0 + k1 * theta**2)
    size = 512
    f = (size / 2) / (ratio * td_max)
    fault = distortion_fault(_centred(size, size, f, Equidistant(k1=k1)))
    assert (fault is None) == inverts
    if fault is not None:
        assert fault.coefficient == 0 and "inscribed circle" in fault.message


def test_real_calibrations_invert_and_huge_coefficients_do_not() -> None:
    assert distortion_fault(EUROC_CAM0) is None
    tum_fr1 = CameraModel(
        640, 480, 517.3, 516.5, 318.6, 255.3, 0.0, RadTan(0.2624, -0.9531, -0.0054, 0.0026, 1.1633)
    )
    assert distortion_fault(tum_fr1) is None
    tum_vi = CameraModel(
        512, 512, 190.98, 190.98, 254.93, 256.90, 0.0, Equidistant(3.5e-3, 7.2e-4, -2.1e-3, 2.0e-4)
    )
    assert distortion_fault(tum_vi) is None
    for i in range(5):
        coeffs = [0.0] * 5
        coeffs[i] = 1e300 if i % 2 == 0 else -1e300
        fault = distortion_fault(_centred(64, 48, 50.0, RadTan(*coeffs)))
        assert fault is not None and fault.coefficient == i, (i, fault)
    # EuRoC's k1 folds over inside its image without k2: no single coefficient is then to blame
    huge_k2 = RadTan(EUROC_CAM0.distortion.k1, -1e300)  # type: ignore[union-attr]
    fault = distortion_fault(_centred(752, 480, 458.654, huge_k2))
    assert fault is not None and fault.coefficient is None and "k2 = -1e+300" in fault.message
    both = distortion_fault(_centred(64, 48, 50.0, RadTan(k1=1e300, k2=1e300)))
    assert both is not None and both.coefficient is None  # zeroing either alone does not help
    assert both.message.startswith("the coefficients (k1 = 1e+300, k2 = 1e+300, p1 = 0, p2 = 0, k3 = 0) make")


# --------------------------------------------------------------------------------- sample streams
def test_unused_sample_streams_say_why() -> None:
    assert "sensor 'rgbd' has no IMU in its setup" in str(unused_samples_reason("rgbd", "imu"))
    assert unused_samples_reason("stereo-inertial", "imu") is None  # fused
    assert unused_samples_reason("mono-inertial", "imu") is None  # fused: the IMU gives it metric scale
    for sensor in ("mono", "stereo", "rgbd", "mono-inertial", "stereo-inertial"):
        for stream in ("odometry", "gps"):
            why = str(unused_samples_reason(sensor, stream))  # type: ignore[arg-type]
            assert f"aiding.{stream} is false" in why and "stored, not used" in why
            assert unused_samples_reason(sensor, stream, **{stream: True}) is None  # type: ignore[arg-type]
            other = "gps" if stream == "odometry" else "odometry"
            assert unused_samples_reason(sensor, stream, **{other: True}) is not None  # type: ignore[arg-type]


def test_aiding_in_the_setup_document() -> None:
    doc = {
        "sensor": "mono",
        "cameras": [
            {
                "model": "pinhole",
                "width": 64,
                "height": 48,
                "intrinsics": {"fu": 50, "fv": 50, "cu": 32, "cv": 24},
            }
        ],
    }
    assert (SessionSetup.from_document(doc).odometry, SessionSetup.from_document(doc).gps) == (False, False)
    aided = SessionSetup.from_document({**doc, "aiding": {"odometry": True, "gps": True}})
    assert (aided.odometry, aided.gps) == (True, True)
    assert SessionSetup.from_document(aided.to_document()).to_document() == aided.to_document()
    assert "aiding" not in SessionSetup.from_document(doc).to_document()
    with pytest.raises(EngineError, match=r"setup\.aiding\.gps must be true or false, got 'yes'"):
        SessionSetup.from_document({**doc, "aiding": {"gps": "yes"}})


def test_a_start_map_in_the_setup_document() -> None:
    """``map_id`` with ``mode`` (extend by default) survive the round trip; a mode needs its map."""
    doc = _stereo_doc()
    plain = SessionSetup.from_document(doc)
    assert (plain.map_id, plain.map_mode, plain.localize_only) == (None, None, False)
    assert "map_id" not in plain.to_document() and "mode" not in plain.to_document()
    extend = SessionSetup.from_document({**doc, "map_id": "m1"})
    assert (extend.map_id, extend.map_mode, extend.localize_only) == ("m1", "extend", False)
    localize = SessionSetup.from_document({**doc, "map_id": "m1", "mode": "localize"})
    again = SessionSetup.from_document(localize.to_document())
    assert localize.localize_only and again.to_document() == localize.to_document()
    assert (again.map_id, again.map_mode) == ("m1", "localize")
    with pytest.raises(EngineError, match=r"setup\.mode goes with setup\.map_id"):
        SessionSetup.from_document({**doc, "mode": "localize"})
    with pytest.raises(EngineError, match=r"setup\.mode must be one of localize, extend, got 'later'"):
        SessionSetup.from_document({**doc, "map_id": "m1", "mode": "later"})
    with pytest.raises(EngineError, match=r"setup\.map_id must be a string"):
        SessionSetup.from_document({**doc, "map_id": 7})
