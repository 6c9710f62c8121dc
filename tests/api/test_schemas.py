"""api.schemas: session setups, sample batches, results and operations against independent oracles
(scipy rotations, numpy norms / eigenvalues, exact Decimal arithmetic, numpy.loadtxt, eval's reports)."""

from __future__ import annotations

import copy
import json
from decimal import Decimal
from pathlib import Path
from typing import Any, get_args

import numpy as np
import pytest
import yaml
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, TypeAdapter, ValidationError
from scipy.spatial.transform import Rotation

from api import schemas as S
from slam_service.messages import SensorKind, Trajectory

FAST = settings(max_examples=200, deadline=None)


def pinhole(**kw: Any) -> dict[str, Any]:
    cam: dict[str, Any] = {
        "model": "pinhole",
        "width": 640,
        "height": 480,
        "intrinsics": {"fu": 500.0, "fv": 500.0, "cu": 319.5, "cv": 239.5},
        "distortion": {"model": "radtan", "coefficients": [0.1, -0.05, 0.001, 0.0]},
    }
    cam.update(kw)
    return cam


def transform(R: np.ndarray, t: list[float]) -> list[list[float]]:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T.tolist()


IMU = {
    "gyro_noise_density": 1.7e-4,
    "gyro_random_walk": 1.9e-5,
    "accel_noise_density": 2e-3,
    "accel_random_walk": 3e-3,
    "rate_hz": 200.0,
}
RIGHT = transform(np.eye(3), [0.11, 0.0, 0.0])


def errors_of(model: Any, data: Any) -> list[Any]:
    with pytest.raises(ValidationError) as info:
        model.model_validate(data)
    return info.value.errors()


def messages(model: Any, data: Any) -> str:
    return " | ".join(str(e["msg"]) for e in errors_of(model, data))


# ------------------------------------------------------------------------------ session creation
def test_every_sensor_has_a_valid_setup_and_defaults_are_resolved() -> None:
    setups = {
        "mono": {"sensor": "mono", "cameras": [pinhole()]},
        "rgbd": {"sensor": "rgbd", "cameras": [pinhole()], "depth": {"scale": 5000.0}},
        "stereo": {"sensor": "stereo", "cameras": [pinhole(), pinhole(T_b_c=RIGHT)]},
        "mono-inertial": {"sensor": "mono-inertial", "cameras": [pinhole(T_b_c=RIGHT)], "imu": IMU},
        "stereo-inertial": {
            "sensor": "stereo-inertial",
            "cameras": [pinhole(T_b_c=np.eye(4).tolist()), pinhole(T_b_c=RIGHT)],
            "imu": IMU,
        },
        "rgbd-inertial": {
            "sensor": "rgbd-inertial",
            "cameras": [pinhole(T_b_c=RIGHT)],
            "imu": IMU,
            "depth": {"scale": 5000.0},
        },
    }
    assert set(setups) == set(get_args(SensorKind))
    for sensor, body in setups.items():
        s = S.SessionCreate.model_validate(body)
        assert s.sensor == sensor
        assert all(c.T_b_c is not None for c in s.cameras)
    mono = S.SessionCreate.model_validate(setups["mono"])
    assert mono.cameras[0].T_b_c == np.eye(4).tolist()
    rgbd = S.SessionCreate.model_validate(setups["rgbd"])
    assert rgbd.depth is not None and rgbd.depth.invalid == [0]
    # The resolved setup round-trips through JSON unchanged (it is stored and served as is).
    again = S.SessionCreate.model_validate_json(mono.model_dump_json())
    assert again == mono


def test_euroc_and_7scenes_calibrations_are_accepted(shared_data: Path) -> None:
    def euroc_camera(name: str) -> dict[str, Any]:
        y = yaml.safe_load((shared_data / "euroc_v102" / name / "sensor.yaml").read_text())
        fu, fv, cu, cv = y["intrinsics"]
        return {
            "model": "pinhole",
            "width": y["resolution"][0],
            "height": y["resolution"][1],
            "intrinsics": {"fu": fu, "fv": fv, "cu": cu, "cv": cv},
            "distortion": {
                "model": "radtan",
                "coefficients": [float(c) for c in y["distortion_coefficients"]],
            },
            "T_b_c": np.reshape(y["T_BS"]["data"], (4, 4)).tolist(),
        }

    imu = yaml.safe_load((shared_data / "euroc_v102" / "imu0" / "sensor.yaml").read_text())
    setup = S.SessionCreate.model_validate(
        {
            "sensor": "stereo-inertial",
            "cameras": [euroc_camera("cam0"), euroc_camera("cam1")],
            "imu": {
                "gyro_noise_density": imu["gyroscope_noise_density"],
                "gyro_random_walk": imu["gyroscope_random_walk"],
                "accel_noise_density": imu["accelerometer_noise_density"],
                "accel_random_walk": imu["accelerometer_random_walk"],
                "rate_hz": float(imu["rate_hz"]),
            },
        }
    )
    assert setup.cameras[1].T_b_c is not None
    c = yaml.safe_load((shared_data / "tum_7scenes_a" / "camera.yaml").read_text())
    d = c["distortion"]
    S.SessionCreate.model_validate(
        {
            "sensor": "rgbd",
            "cameras": [
                {
                    "model": c["model"],
                    "width": c["width"],
                    "height": c["height"],
                    "intrinsics": {k: float(c[k]) for k in ("fu", "fv", "cu", "cv", "skew")},
                    "distortion": {
                        "model": d["model"],
                        "coefficients": [d[k] for k in ("k1", "k2", "p1", "p2", "k3")],
                    },
                }
            ],
            "depth": {"scale": c["depth_scale"], "invalid": c["depth_invalid"]},
        }
    )


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"sensor": "mono-inertial", "cameras": [pinhole(T_b_c=RIGHT)]}, "needs 'imu'"),
        ({"sensor": "mono", "cameras": [pinhole()], "imu": IMU}, "'imu' is only for"),
        ({"sensor": "rgbd", "cameras": [pinhole()]}, "needs 'depth'"),
        ({"sensor": "mono", "cameras": [pinhole()], "depth": {"scale": 1000.0}}, "'depth' is only for"),
        ({"sensor": "stereo", "cameras": [pinhole()]}, "takes 2 cameras, got 1"),
        ({"sensor": "mono", "cameras": [pinhole(), pinhole(T_b_c=RIGHT)]}, "takes 1 camera, got 2"),
        ({"sensor": "mono-inertial", "cameras": [pinhole()], "imu": IMU}, "cameras[0].T_b_c is required"),
        ({"sensor": "stereo", "cameras": [pinhole(), pinhole()]}, "cameras[1].T_b_c is required"),
        ({"sensor": "stereo", "cameras": [pinhole(), pinhole(T_b_c=np.eye(4).tolist())]}, "cameras coincide"),
        ({"sensor": "stereo", "cameras": [pinhole(), pinhole(width=752, T_b_c=RIGHT)]}, "same size"),
        ({"sensor": "fisheye-mono", "cameras": [pinhole()]}, "Input should be"),
    ],
)
def test_setup_rules(body: dict[str, Any], needle: str) -> None:
    assert needle in messages(S.SessionCreate, body)


@pytest.mark.parametrize(
    ("camera", "loc", "needle"),
    [
        (
            pinhole(distortion={"model": "radtan", "coefficients": [0.1, 0.2]}),
            (),
            "takes 4 or 5 coefficients",
        ),
        (
            pinhole(distortion={"model": "equidistant", "coefficients": [0.0] * 4}),
            (),
            "takes distortion model",
        ),
        (
            {**pinhole(model="fisheye"), "distortion": {"model": "none"}},
            (),
            "takes distortion model equidistant",
        ),
        (
            pinhole(intrinsics={"fu": 0.0, "fv": 500.0, "cu": 1.0, "cv": 1.0}),
            ("intrinsics", "fu"),
            "greater than 0",
        ),
        (
            pinhole(intrinsics={"fu": 500.0, "fv": 500.0, "cu": 640.0, "cv": 1.0}),
            (),
            "cu = 640 px is outside",
        ),
        (pinhole(intrinsics={"fu": 500.0, "fv": 500.0, "cu": 1.0, "cv": -1.0}), (), "cv = -1 px is outside"),
        (pinhole(width=0), ("width",), "greater than or equal to 1"),
        (pinhole(lens="wide"), ("lens",), "Extra inputs are not permitted"),
        (pinhole(width="640"), ("width",), "valid integer"),
        (pinhole(T_b_c=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), ("T_b_c",), "at least 4 items"),
    ],
)
def test_camera_rules_name_the_field(camera: dict[str, Any], loc: tuple[Any, ...], needle: str) -> None:
    errs = errors_of(S.Camera, camera)
    assert any(needle in e["msg"] for e in errs), errs
    assert any(tuple(e["loc"][: len(loc)]) == loc for e in errs)


def test_fisheye_with_equidistant_distortion() -> None:
    cam = S.Camera.model_validate(
        {
            **pinhole(model="fisheye"),
            "distortion": {"model": "equidistant", "coefficients": [0.1, 0.0, 0.0, 0.0]},
        }
    )
    assert cam.distortion.coefficients == [0.1, 0.0, 0.0, 0.0]


@FAST
@given(seed=st.integers(0, 2**32 - 1), scale=st.floats(-3.0, 3.0))
def test_rigid_transforms_from_scipy_pass_and_perturbed_ones_fail(seed: int, scale: float) -> None:
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.normal(size=3).tolist()
    S.check_rigid(transform(R, t))
    # Scaling the rotation block by (1 + eps) breaks orthonormality by ~2 eps.
    eps = 10.0**scale * S.RIGID_TOL
    bad = transform(R * (1.0 + eps), t)
    if 2 * eps + eps**2 > S.RIGID_TOL * 1.01:
        with pytest.raises(S.SchemaError, match="not orthonormal"):
            S.check_rigid(bad)
    elif 2 * eps + eps**2 < S.RIGID_TOL * 0.99:
        S.check_rigid(bad)
    with pytest.raises(S.SchemaError, match="reflection"):
        S.check_rigid(transform(R @ np.diag([1.0, 1.0, -1.0]), t))


def test_transform_last_row_and_translation_limit() -> None:
    T = np.eye(4).tolist()
    T[3][0] = 1e-3
    with pytest.raises(S.SchemaError, match=r"last row must be \[0, 0, 0, 1\]"):
        S.check_rigid(T)
    assert "over 100 m" in messages(S.Camera, pinhole(T_b_c=transform(np.eye(3), [0.0, 0.0, 150.0])))


def test_requests_are_strict() -> None:
    body: dict[str, Any] = {"sensor": "mono", "cameras": [pinhole()]}
    bad = copy.deepcopy(body)
    bad["cameras"][0]["intrinsics"]["fu"] = "500"
    errs = errors_of(S.SessionCreate, bad)
    assert errs[0]["loc"] == ("cameras", 0, "intrinsics", "fu")
    bad = copy.deepcopy(body)
    bad["cameras"][0]["intrinsics"]["fu"] = float("nan")  # json.loads accepts NaN; the schema must not
    assert errors_of(S.SessionCreate, bad)[0]["type"] == "finite_number"
    # And through the JSON parser: Infinity is refused as well.
    raw = json.dumps(body).replace('"fu": 500.0', '"fu": Infinity')
    with pytest.raises(ValidationError):
        S.SessionCreate.model_validate(json.loads(raw))


# ------------------------------------------------------------------------------------- timestamps
@FAST
@given(st.decimals(min_value=0, max_value=Decimal("999999999.999999"), places=6))
def test_seconds_to_ns_is_exact_for_decimal_timestamps(d: Decimal) -> None:
    # Up to 15 significant digits survive a float (DBL_DIG); the oracle is exact Decimal arithmetic.
    ns = int(d * 1_000_000_000)
    assert S.seconds_to_ns(float(d)) == ns
    assert S.ns_to_seconds(ns) == float(d)
    assert S.parse_timestamp(str(d)) == ns


def test_epoch_microsecond_timestamps_arrive_exactly() -> None:
    # TUM RGB-D stamps: 10 integer digits and 6 decimals = 16 significant digits.
    for text in ("1305031102.175304", "1305031102.211214", "1403636579.763555"):
        assert S.seconds_to_ns(float(text)) == int(Decimal(text) * 10**9)


def test_parse_timestamp_rounds_half_even_and_rejects_junk() -> None:
    assert S.parse_timestamp("0.0000000005") == 0
    assert S.parse_timestamp("0.0000000015") == 2
    assert S.parse_timestamp(" 12 ") == 12_000_000_000
    assert S.parse_timestamp("1e3") == 1_000_000_000_000
    for junk in ("", "-1", "nan", "inf", "1,5", "0x10", "1.2.3", "1e30"):
        with pytest.raises(S.SchemaError) as info:
            S.parse_timestamp(junk)
        assert info.value.loc == ("timestamp",)


def test_utc_from_ns() -> None:
    assert S.utc_from_ns(1_700_000_000_123_456_789).isoformat() == "2023-11-14T22:13:20.123456+00:00"


# --------------------------------------------------------------------------------- sample batches
def imu(t: float, gyro: list[float] | None = None, accel: list[float] | None = None) -> dict[str, Any]:
    return {"t": t, "gyro": gyro or [0.0, 0.0, 0.1], "accel": accel or [0.0, 0.0, 9.81]}


@FAST
@given(
    st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-3),
    st.floats(20.0, 50.0),
    st.floats(100.0, 200.0),
)
def test_imu_magnitude_limits_agree_with_numpy_norms(
    direction: list[float], gyro_n: float, accel_n: float
) -> None:
    u = np.asarray(direction) / np.linalg.norm(direction)
    g, a = (u * gyro_n).tolist(), (u * accel_n).tolist()
    # within a few ulps of a limit the two ways of computing a norm may round differently
    for n, limit in ((np.linalg.norm(g), S.MAX_GYRO_RAD_S), (np.linalg.norm(a), S.MAX_ACCEL_M_S2)):
        assume(abs(n - limit) > 1e-9 * limit)
    ok = np.linalg.norm(g) < S.MAX_GYRO_RAD_S and np.linalg.norm(a) < S.MAX_ACCEL_M_S2
    try:
        S.ImuBatch.model_validate([imu(1.0, g, a)])
        accepted = True
    except ValidationError as e:
        accepted = False
        assert {x["loc"][-1] for x in e.errors()} <= {"gyro", "accel"}
    assert accepted == ok


def test_batches_need_strictly_increasing_timestamps() -> None:
    msg = messages(S.ImuBatch, [imu(1.0), imu(2.0), imu(2.0)])
    assert "samples[2].t = 2.0 s is not after samples[1].t = 2.0 s" in msg
    assert "samples[1]" in messages(
        S.OdometryBatch, [{"t": 5.0, "v": 1.0, "omega": 0.0}, {"t": 4.0, "v": 1.0, "omega": 0.0}]
    )
    assert "at least 1 item" in messages(S.GpsBatch, [])
    # Timestamps one nanosecond apart are distinct.
    S.ImuBatch.model_validate([imu(1.000000001), imu(1.000000002)])


def test_batch_size_limit() -> None:
    samples = [{"t": i * 1e-3, "v": 0.0, "omega": 0.0} for i in range(S.MAX_BATCH_SAMPLES + 1)]
    assert "at most 100000 items" in messages(S.OdometryBatch, samples)


@pytest.mark.parametrize(
    ("model", "sample", "field", "needle"),
    [
        (S.OdometryBatch, {"t": 0.0, "v": 100.0, "omega": 0.0}, "v", "less than 100"),
        (S.OdometryBatch, {"t": 0.0, "v": -100.0, "omega": 0.0}, "v", "greater than -100"),
        (S.OdometryBatch, {"t": 0.0, "v": 1.0, "omega": 36.0}, "omega", "less than 35"),
        (S.GpsBatch, {"t": 0.0, "p_w": [1.0, 2.0, 3.0], "sigma": 0.0}, "sigma", "greater than 0"),
        (S.GpsBatch, {"t": 0.0, "p_w": [1e7, 0.0, 0.0], "sigma": 1.0}, "p_w", "|p_w| = 1e+07 m"),
        (S.GpsBatch, {"t": -1.0, "p_w": [0.0, 0.0, 0.0], "sigma": 1.0}, "t", "greater than or equal to 0"),
        (S.ImuBatch, {"t": 0.0, "gyro": [0.0, 0.0], "accel": [0.0, 0.0, 9.8]}, "gyro", "at least 3 items"),
    ],
)
def test_sample_limits_name_the_field(model: Any, sample: dict[str, Any], field: str, needle: str) -> None:
    errs = errors_of(model, [sample])
    assert errs[0]["loc"][:2] == (0, field)
    assert needle in errs[0]["msg"]


def test_columns_follow_the_store_order() -> None:
    b = S.ImuBatch.model_validate([imu(1.5, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0]), imu(2.25)])
    c = b.columns()
    assert c.stream == "imu" and c.t_ns.dtype == np.int64
    np.testing.assert_array_equal(c.t_ns, [1_500_000_000, 2_250_000_000])
    np.testing.assert_array_equal(c.values[0], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    o = S.OdometryBatch.model_validate([{"t": 1.0, "v": 2.0, "omega": -0.5}]).columns()
    np.testing.assert_array_equal(o.values, [[2.0, -0.5]])
    g = S.GpsBatch.model_validate([{"t": 1.0, "p_w": [1.0, 2.0, 3.0], "sigma": 0.5}]).columns()
    np.testing.assert_array_equal(g.values, [[1.0, 2.0, 3.0, 0.5]])
    for col in (c, o, g):
        assert col.values.shape[1] == len(S.SAMPLE_COLUMNS[col.stream])


def test_sample_columns_match_the_store() -> None:
    store = pytest.importorskip("slam_service.service.store")
    assert dict(store.SAMPLE_COLUMNS) == S.SAMPLE_COLUMNS


def test_imu_csv_columns_are_the_io_reader_within_the_json_limits() -> None:
    text = "#h\n1403715273262142976,-0.0035,0.79,0.106,7.86,-0.09,-3.49\n1403715273267142912,0,0,0,0,0,9.8\n"
    c = S.imu_csv_columns(text)
    assert c.stream == "imu" and c.t_ns.tolist() == [1403715273262142976, 1403715273267142912]
    np.testing.assert_array_equal(
        c.values, [[-0.0035, 0.79, 0.106, 7.86, -0.09, -3.49], [0, 0, 0, 0, 0, 9.8]]
    )
    assert c.values.shape[1] == len(S.SAMPLE_COLUMNS["imu"])


@pytest.mark.parametrize(
    ("text", "needle", "loc"),
    [
        ("#h\n1,0,0,40,0,0,9.8\n", "line 2: |gyro| = 40 rad/s", ("body", "line 2")),
        ("1,0,0,0,0,0,170\n", "line 1: |accel| = 170 m/s^2", ("body", "line 1")),
        ("# only a header\n", "no samples", ("body",)),
        (
            "".join(f"{i},0,0,0,0,0,9.8\n" for i in range(1, 100_002)),
            "the limit is 100000",
            ("body", "line 100001"),
        ),
    ],
)
def test_imu_csv_columns_errors_are_schema_errors_at_the_line(
    text: str, needle: str, loc: tuple[str, ...]
) -> None:
    """The bounds are the JSON batch's (S.MAX_GYRO_RAD_S, S.MAX_ACCEL_M_S2, S.MAX_BATCH_SAMPLES)."""
    with pytest.raises(S.SchemaError) as info:
        S.imu_csv_columns(text)
    assert needle in str(info.value)
    assert info.value.loc == loc


# ----------------------------------------------------------------------------- pose, trajectory, map
def pose_body(**kw: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "session_id": "abc",
        "tracking": "ok",
        "seq": 3,
        "t": 1.5,
        "t_ns": 1_500_000_000,
        "T_w_c": transform(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), [1.0, 2.0, 3.0]),
    }
    body.update(kw)
    return body


def test_pose_covariance_is_checked_with_numpy_eigenvalues() -> None:
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    spd = A @ A.T
    S.Pose.model_validate(pose_body(covariance=spd.tolist()))
    rank_deficient = A[:, :3] @ A[:, :3].T  # PSD with three zero eigenvalues
    assert np.min(np.linalg.eigvalsh(rank_deficient)) > -1e-9 * np.abs(rank_deficient).max()
    S.Pose.model_validate(pose_body(covariance=rank_deficient.tolist()))
    w, V = np.linalg.eigh(spd)
    indefinite = V @ np.diag(np.r_[-1.0, w[1:]]) @ V.T
    assert "not positive semi-definite" in messages(S.Pose, pose_body(covariance=indefinite.tolist()))
    skew = spd.copy()
    skew[0, 1] += 1e-3
    assert "not symmetric" in messages(S.Pose, pose_body(covariance=skew.tolist()))


def test_pose_states() -> None:
    S.Pose.model_validate({"session_id": "abc", "tracking": "initializing"})
    assert "exactly when tracking" in messages(S.Pose, {"session_id": "abc", "tracking": "lost"})
    assert "exactly when tracking" in messages(S.Pose, pose_body(tracking="initializing"))
    assert "together" in messages(S.Pose, pose_body(seq=None))
    T = pose_body()["T_w_c"]
    T[0][0] *= 1.01
    assert "not orthonormal" in messages(S.Pose, pose_body(T_w_c=T))


def test_trajectory_quaternions_and_order() -> None:
    q = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_quat(scalar_first=True).tolist()
    p = {"t": 1.0, "t_ns": 1_000_000_000, "position": [0.0, 0.0, 0.0], "quaternion": q}
    S.TrajectoryResponse.model_validate({"session_id": "s", "keyframes": False, "poses": [p]})
    assert "norm is" in messages(S.TrajectoryPose, {**p, "quaternion": [1.0, 0.1, 0.0, 0.0]})
    assert "not after" in messages(
        S.TrajectoryResponse, {"session_id": "s", "keyframes": True, "poses": [p, p]}
    )
    assert S.TrajectoryQuery.model_validate({"format": "tum", "keyframes": "true"}).keyframes is True
    assert "Input should be" in messages(S.TrajectoryQuery, {"format": "csv"})


def test_map_query_bbox_and_limit() -> None:
    q = S.MapQuery.model_validate({"bbox": "-1,-2,-3,1,2,3", "limit": "10"})
    assert q.box == ((-1.0, -2.0, -3.0), (1.0, 2.0, 3.0)) and q.effective_limit == 10
    assert S.MapQuery.model_validate({}).effective_limit == 100_000
    for bbox, needle in [
        ("1,2,3", "6 comma-separated numbers"),
        ("0,0,0,1,1,a", "not numbers"),
        ("0,0,0,1,inf,1", "finite"),
        ("0,0,2,1,1,1", "zmin = 2 is not below zmax = 1"),
    ]:
        assert needle in messages(S.MapQuery, {"bbox": bbox})
    assert "format=json only" in messages(S.MapQuery, {"format": "ply", "limit": 5})
    assert "greater than or equal to 1" in messages(S.MapQuery, {"limit": 0})


def test_map_response_counts() -> None:
    pts = [{"id": i, "xyz": [0.0, 0.0, float(i)], "rgb": [255, 0, 10]} for i in range(3)]
    S.MapResponse.model_validate({"session_id": "s", "total": 5, "truncated": True, "points": pts})
    assert "truncated" in messages(
        S.MapResponse, {"session_id": "s", "total": 3, "truncated": True, "points": pts}
    )
    assert "less than or equal to 255" in messages(
        S.MapPoint, {"id": 0, "xyz": [0, 0, 0], "rgb": [256, 0, 0]}
    )


def test_events_are_a_discriminated_union() -> None:
    ta: TypeAdapter[Any] = TypeAdapter(S.Event)
    T = np.eye(4).tolist()
    assert isinstance(
        ta.validate_python({"type": "pose", "id": 1, "seq": 0, "t": 0.0, "tracking": "ok", "T_w_c": T}),
        S.PoseEvent,
    )
    assert isinstance(
        ta.validate_python(
            {"type": "keyframe", "id": 2, "kf_id": 0, "seq": 0, "t": 0.0, "T_w_c": T, "landmarks": 9}
        ),
        S.KeyframeEvent,
    )
    assert isinstance(
        ta.validate_python({"type": "tracking", "id": 3, "state": "lost", "reason": "x"}), S.TrackingEvent
    )
    assert isinstance(ta.validate_python({"type": "session", "id": 4, "state": "closed"}), S.SessionEvent)
    with pytest.raises(ValidationError, match="does not match any of the expected tags"):
        ta.validate_python({"type": "map", "id": 5})


def test_frame_parts_cover_every_sensor() -> None:
    assert set(S.FRAME_PARTS) == set(get_args(SensorKind))
    assert all(parts[0] == "image" for parts in S.FRAME_PARTS.values())


# ------------------------------------------------------------------------------------------ metrics
def test_metrics_response_takes_eval_reports() -> None:
    from slam_service.eval import evaluate

    rng = np.random.default_rng(3)
    n = 60
    t = np.arange(n, dtype=np.int64) * 100_000_000
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=0.1, size=(n, 3))).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    est = poses.copy()
    est[:, :3, 3] += rng.normal(scale=0.01, size=(n, 3))
    report = evaluate(Trajectory(t, est), Trajectory(t, poses), align="se3").to_dict()
    report.pop("plot")
    m = S.MetricsResponse.model_validate({"session_id": "s1", **report})
    assert m.ate.rmse == pytest.approx(report["ate"]["rmse"])
    assert m.rpe.pairs == report["rpe"]["pairs"]


# ---------------------------------------------------------------------------------------- operations
def op(state: str, **kw: Any) -> dict[str, Any]:
    meta = {
        "state": state,
        "stage": "tracking",
        "sensor": "rgbd",
        "frames_total": 10,
        "frames_done": 4,
        "create_time": "2026-12-14T03:00:00Z",
        "update_time": "2026-12-14T03:00:05Z",
    }
    body: dict[str, Any] = {
        "name": "operations/0123abc",
        "done": state in ("succeeded", "failed", "cancelled"),
        "metadata": meta,
    }
    body.update(kw)
    return body


def test_operation_outcomes() -> None:
    running = S.Operation.model_validate(op("running"))
    assert running.id == "0123abc" and running.response is None and running.error is None
    S.Operation.model_validate(op("succeeded", response={"session_id": "s1"}))
    S.Operation.model_validate(
        op("failed", error={"code": int(S.RpcCode.INVALID_ARGUMENT), "message": "no images"})
    )
    S.Operation.model_validate(
        op("cancelled", error={"code": int(S.RpcCode.CANCELLED), "message": "cancelled"})
    )
    assert "contradicts state" in messages(S.Operation, {**op("running"), "done": True})
    assert "response is set exactly" in messages(S.Operation, op("running", response={"session_id": "s1"}))
    assert "response is set exactly" in messages(S.Operation, op("succeeded"))
    assert "error is set exactly" in messages(S.Operation, op("failed"))
    assert "less than or equal to 16" in messages(
        S.Operation, op("failed", error={"code": 17, "message": "x"})
    )
    assert "should match pattern" in messages(S.Operation, {**op("running"), "name": "ops/1"})
    meta = op("running")["metadata"]
    assert "exceeds frames_total" in messages(S.OperationMetadata, {**meta, "frames_done": 11})


def test_rpc_codes_are_google_rpc_codes() -> None:
    # google/rpc/code.proto: OK = 0 ... UNAUTHENTICATED = 16 (the AIP-193 table).
    assert [c.value for c in S.RpcCode] == list(range(1, 17))
    assert S.RpcCode.INTERNAL == 13 and S.RpcCode.UNAVAILABLE == 14 and S.RpcCode.UNAUTHENTICATED == 16


def test_session_resource_round_trips_as_a_client_sees_it() -> None:
    setup = S.SessionCreate.model_validate({"sensor": "mono", "cameras": [pinhole()], "name": "lab"})
    s = S.Session(
        id="a1",
        state="open",
        setup=setup,
        frames=0,
        created_at=S.utc_from_ns(1_700_000_000_000_000_000),
        updated_at=S.utc_from_ns(1_700_000_000_000_000_000),
    )
    assert S.Session.model_validate(json.loads(s.model_dump_json())) == s
    assert "should match pattern" in messages(S.Session, {**json.loads(s.model_dump_json()), "id": "a/b"})


def test_upload_options_and_idempotency_key() -> None:
    assert S.UploadOptions.model_validate({"sensor": "stereo"}).format == "auto"
    assert "Input should be" in messages(S.UploadOptions, {"sensor": "stereo", "format": "rosbag"})
    ta: TypeAdapter[str] = TypeAdapter(S.IdempotencyKey)
    ta.validate_python("upload-2026-12-14_01")
    for bad in ("", "has space", "x" * 256, "é"):
        with pytest.raises(ValidationError):
            ta.validate_python(bad)


def test_every_field_has_a_description_for_the_openapi_docs() -> None:
    missing = []
    for name, obj in vars(S).items():
        # (pydantic also registers parametrised generics such as "RootModel[...]" in the module)
        public = name.isidentifier() and not name.startswith("_")
        if public and isinstance(obj, type) and issubclass(obj, BaseModel) and obj.__module__ == S.__name__:
            schema = obj.model_json_schema()
            if not schema.get("description"):
                missing.append(name)
            missing += [
                f"{name}.{f}" for f, p in schema.get("properties", {}).items() if "description" not in p
            ]
    assert missing == []
