"""service.engine: snapshots, digests and messages (no worker process here)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys
from typing import Any

import numpy as np
import pytest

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
    SampleCut,
    TrackingEvent,
)


def _pose(rng: np.random.Generator) -> np.ndarray:
    return se3_exp(rng.normal(size=6) * [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])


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
    cuts = (SampleCut("imu", 1_000_000_000, 3, 9), SampleCut("gps", -1, 0, 41))
    return ReplaySnapshot("s-1", 41, 42, "ab" * 32, 57, est, "rgbd", {"gtsam": "4.3.0"}, cuts)


def test_snapshot_round_trip_is_exact() -> None:
    snap = _snapshot()
    # a snapshot of a version without sample cuts reads as none
    old = {k: v for k, v in json.loads(snap.encode()).items() if k != "sample_cuts"}
    assert ReplaySnapshot.decode(json.dumps(old).encode()).sample_cuts == ()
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
        (lambda d: json.dumps(d | {"sample_cuts": [["lidar", 5, 0, 1]]}).encode(), "sample cut ['lidar'"),
        (lambda d: json.dumps(d | {"sample_cuts": [["imu", 5, 4, 1]]}).encode(), "first <= last"),
        (lambda d: json.dumps(d | {"sample_cuts": [["imu", 5]]}).encode(), "must be [stream, cut_ns"),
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
        "import slam_service.service.operations, slam_service.service.upload_errors\n"
        "import slam_service.service.upload_input, slam_service.service.upload_job\n"
        "import slam_service.service.upload_staging, slam_service.service.session_errors\n"
        "import slam_service.service.event_log, slam_service.service.handover\n"
        "import slam_service.service.data_dir, slam_service.service.durable, slam_service.service.maps\n"
        "print(sorted(m for m in ('gtsam', 'cv2', 'slam_service.pipeline.slam') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
