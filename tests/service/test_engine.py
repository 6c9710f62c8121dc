"""service.engine: the session setup JSON, snapshots, digests and messages (no worker process here)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import se3_exp
from slam_service.service.engine import (
    EngineError,
    Estimate,
    Event,
    FrameErrorEvent,
    KeyframeEvent,
    PoseEvent,
    ProcessDigest,
    ReplaySnapshot,
    SessionSetup,
    TrackingEvent,
    camera_from_document,
    camera_to_document,
)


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


def test_inertial_sensors_run_their_visual_mode_with_a_warning() -> None:
    doc = _stereo_doc() | {"sensor": "stereo-inertial"}
    setup = SessionSetup.from_document(doc)
    assert setup.pipeline_mode == "stereo"
    assert len(setup.warnings) == 1 and "IMU" in setup.warnings[0]
    mono = SessionSetup.from_document({"sensor": "mono-inertial", "cameras": doc["cameras"][:1]})
    assert mono.pipeline_mode == "mono"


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


# --- digests and snapshots ---------------------------------------------------------------------------


def test_digest_is_sha256_of_the_documented_framing() -> None:
    rng = np.random.default_rng(0)
    T = _pose(rng)
    d = ProcessDigest()
    d.frame(3, "ok", T)
    d.frame(4, "lost", None)
    d.error(5, "bad bytes")
    h = hashlib.sha256(b"slam-service process digest v1\0")
    h.update((3).to_bytes(8, "little") + b"ok\0" + T.astype("<f8").tobytes())
    h.update((4).to_bytes(8, "little") + b"lost\0")
    h.update((5).to_bytes(8, "little") + b"error\0bad bytes\0")
    assert d.hexdigest() == h.hexdigest()


def test_digest_sees_order_and_the_last_bit_of_a_pose() -> None:
    T = _pose(np.random.default_rng(1))
    T2 = T.copy()
    T2[0, 3] = np.nextafter(T2[0, 3], np.inf)
    digests = []
    for frames in ([(1, T), (2, T)], [(2, T), (1, T)], [(1, T), (2, T2)], [(1, T), (2, T)]):
        d = ProcessDigest()
        for seq, pose in frames:
            d.frame(seq, "ok", pose)
        digests.append(d.hexdigest())
    assert digests[0] == digests[3]
    assert len(set(digests[:3])) == 3


def _snapshot() -> ReplaySnapshot:
    T = _pose(np.random.default_rng(2))
    est = Estimate("s-1", "weak", "tracked", 41, 1_000_000_123, T, None, 42, 7)
    return ReplaySnapshot("s-1", 41, 42, "ab" * 32, 57, est, "rgbd", {"gtsam": "4.3.0"})


def test_snapshot_round_trip_is_exact() -> None:
    snap = _snapshot()
    back = ReplaySnapshot.decode(snap.encode(), "s-1")
    assert dataclasses.replace(back, estimate=snap.estimate) == snap
    np.testing.assert_array_equal(back.estimate.T_w_c, snap.estimate.T_w_c)  # bit-exact through JSON
    assert back.estimate.to_json() == snap.estimate.to_json()


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: b"\xff\x00", "not JSON"),
        (lambda d: json.dumps(d | {"format": "pickle"}).encode(), "snapshot format must be"),
        (lambda d: json.dumps(d | {"version": 99}).encode(), "snapshot version 99"),
        (lambda d: json.dumps({k: v for k, v in d.items() if k != "digest"}).encode(), "'digest'"),
        (lambda d: json.dumps(d | {"upto_seq": -5}).encode(), "counters must be >= 0"),
        (lambda d: json.dumps(d | {"session_id": "other"}).encode(), "of session 'other', not 's-1'"),
    ],
)
def test_bad_snapshots_are_refused(mutate: Any, message: str) -> None:
    doc = json.loads(_snapshot().encode())
    with pytest.raises(EngineError) as e:
        ReplaySnapshot.decode(mutate(doc), "s-1")
    assert message in str(e.value)


def test_events_and_estimates_are_plain_json() -> None:
    rng = np.random.default_rng(3)
    T = _pose(rng)
    events: list[Event] = [
        PoseEvent(1, 0, 10, "ok", "initialised", T, 300),
        PoseEvent(2, 1, 20, "lost", "PnP failed", None, 3),
        TrackingEvent(3, 1, "lost", "ok", "PnP failed"),
        KeyframeEvent(4, 2, 30, 1, np.array([0, 1]), np.stack([T, T]), 12),
        FrameErrorEvent(5, 3, "frame seq 3: not decodable"),
    ]
    for ev in events:
        doc = json.loads(json.dumps(ev.to_json(), allow_nan=False))
        assert doc["id"] == ev.id
    assert [e.kind for e in events] == ["pose", "pose", "tracking", "keyframe", "frame_error"]
    assert events[3].to_json()["updated"][1]["T_w_c"] == T.tolist()
    est = Estimate("s", "initializing", "no frame yet")
    assert Estimate.from_json(json.loads(json.dumps(est.to_json()))).to_json() == est.to_json()


# --- the process boundary ----------------------------------------------------------------------------


def test_importing_the_service_does_not_import_gtsam() -> None:
    """The API process imports these modules (a package imports all its modules); gtsam (and OpenCV) load
    only in workers (DESIGN.md)."""
    code = (
        "import sys\n"
        "import slam_service.service.engine, slam_service.service.worker, slam_service.service.sessions\n"
        "import slam_service.service.store, slam_service.service.files, slam_service.service.keys\n"
        "print(sorted(m for m in ('gtsam', 'cv2', 'slam_service.pipeline.slam') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
