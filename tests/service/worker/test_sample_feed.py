"""service.worker.sample_feed against a real store: each frame gets every stored sample up to its time, in
the order of ``pipeline.run.sensor_stream`` (the oracle: a plain sort of all rows); a stream that does not
cover a frame yet gives what is stored and records its cut, runs of frames extend; samples stored later
come before the next frame; a replay with the recorded cuts feeds every frame the same samples, on a store
that has the rest by then; the IMU's time offset shifts its clock."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from slam_service.messages import Frame, GpsSample, ImageRef, ImuSample, OdometrySample, TimedSample
from slam_service.pipeline.run import sensor_stream
from slam_service.service.engine import SampleCut
from slam_service.service.store import Store
from slam_service.service.worker.sample_feed import SampleFeed


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    with Store(tmp_path / "db.sqlite") as s:
        yield s


def imu_values(t: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(int(t[0]) if t.size else 0)
    return rng.normal(size=(t.size, 6))


def key(s: TimedSample) -> tuple[object, ...]:
    if isinstance(s, ImuSample):
        return ("imu", s.t_ns, *s.gyro.tolist(), *s.accel.tolist())
    if isinstance(s, OdometrySample):
        return ("odometry", s.t_ns, s.v, s.omega)
    assert isinstance(s, GpsSample)
    return ("gps", s.t_ns, *s.p_w.tolist(), s.sigma)


def test_each_frame_gets_the_stored_samples_up_to_its_time_in_stream_order(store: Store) -> None:
    sid = store.create_session("stereo-inertial", {}, owner_key_id=None).id
    t_imu = np.arange(0, 101, 5, dtype=np.int64)
    store.append_samples(sid, "imu", t_imu, imu_values(t_imu))
    store.append_samples(sid, "odometry", [3, 10, 47], [[0.5, 0.1], [0.6, 0.2], [0.7, 0.3]])
    store.append_samples(sid, "gps", [10, 90], [[1.0, 2.0, 3.0, 0.5], [4.0, 5.0, 6.0, 0.5]])
    feed = SampleFeed(store, sid)
    frame_t = [10, 50, 100]
    got: list[TimedSample] = []
    for seq, t in enumerate(frame_t):
        fed = feed.take(seq, t)
        assert all(s.t_ns <= t for s in fed.samples)
        assert fed.covered == {"imu": True, "odometry": t <= 47, "gps": t <= 90}
        got += fed.samples
    # the oracle: the offline run's stream (samples before the frame at the same time) of one IMU stream,
    # and the other streams after it at equal times (imu, odometry, gps)
    frames = [Frame(t, i, ImageRef("x", lambda: b"")) for i, t in enumerate(frame_t)]
    imu = [ImuSample(int(t), v[:3], v[3:]) for t, v in zip(t_imu, imu_values(t_imu), strict=True)]

    class Seq:
        def imu(self) -> list[ImuSample]:
            return imu

    offline = [s for s in sensor_stream(Seq(), frames) if not isinstance(s, Frame)]  # type: ignore[arg-type]
    assert [key(s) for s in got if isinstance(s, ImuSample)] == [key(s) for s in offline]
    order = {"imu": 0, "odometry": 1, "gps": 2}
    assert [key(s) for s in got] == sorted((key(s) for s in got), key=lambda k: (k[1], order[str(k[0])]))
    assert [key(s)[1] for s in got if not isinstance(s, ImuSample)] == [3, 10, 10, 47, 90]
    # odometry (last 47) covers neither frame 1 at 50 nor frame 2 at 100: one run cut at 47; GPS frame 2
    assert feed.cuts == [SampleCut("odometry", 47, 1, 2), SampleCut("gps", 90, 2, 2)]


def test_a_stream_behind_the_frames_is_cut_then_late_and_a_replay_feeds_the_same(store: Store) -> None:
    sid = store.create_session("stereo-inertial", {}, owner_key_id=None).id
    first = np.arange(0, 26, 5, dtype=np.int64)  # IMU up to 25 only
    store.append_samples(sid, "imu", first, imu_values(first))
    live = SampleFeed(store, sid)
    frames = [(0, 10), (1, 20), (2, 30), (3, 40), (4, 50), (5, 60)]
    fed_live = [live.take(*f) for f in frames[:4]]
    assert [f.covered["imu"] for f in fed_live] == [True, True, False, False]
    assert [s.t_ns for s in fed_live[2].samples] == [25] and fed_live[3].samples == []
    # frames 2 and 3 got the IMU up to 25: one run; the empty streams one run each from frame 0
    assert SampleCut("imu", 25, 2, 3) in live.cuts
    assert SampleCut("odometry", -1, 0, 3) in live.cuts and SampleCut("gps", -1, 0, 3) in live.cuts
    rest = np.arange(30, 101, 5, dtype=np.int64)
    store.append_samples(sid, "imu", rest, imu_values(rest))
    fed_live += [live.take(*f) for f in frames[4:]]
    # the samples of frames 2 and 3 come late, before frame 4, with its own
    assert [s.t_ns for s in fed_live[4].samples] == [30, 35, 40, 45, 50]
    assert fed_live[4].covered["imu"] and fed_live[5].covered["imu"]

    replay = SampleFeed(store, sid, replay=live.cuts)
    fed_replay = [replay.take(*f, replaying=True) for f in frames]
    assert [[key(s) for s in f.samples] for f in fed_replay] == [
        [key(s) for s in f.samples] for f in fed_live
    ]
    assert [f.covered for f in fed_replay] == [f.covered for f in fed_live]
    assert replay.cuts == live.cuts
    # without the cuts the complete store would give frames 2 and 3 their IMU: a different stream
    fresh = SampleFeed(store, sid)
    assert [
        s.t_ns for s in fresh.take(0, 10).samples + fresh.take(1, 20).samples + fresh.take(2, 30).samples
    ][-2:] == [25, 30]


def test_the_imu_time_offset_shifts_its_clock(store: Store) -> None:
    sid = store.create_session("stereo-inertial", {}, owner_key_id=None).id
    t = np.arange(0, 51, 5, dtype=np.int64)
    store.append_samples(sid, "imu", t, imu_values(t))
    feed = SampleFeed(store, sid, imu_offset_ns=12)  # t_imu = t_cam + 12
    assert feed.imu_covers(38) and not feed.imu_covers(39)
    fed = feed.take(0, 20)
    assert [s.t_ns for s in fed.samples] == [-12, -7, -2, 3, 8, 13, 18]  # t_imu 0..30 in camera time
    assert fed.covered["imu"]
