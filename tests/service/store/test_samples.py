"""service.store.samples: sample logs against numpy oracles (round trip, time ranges, re-sends and
conflicts, input errors) and a hypothesis property over overlapping batches."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.service.store import AppendResult, ConflictError, NotFoundError, Store, StoreError
from slam_service.service.store.samples import SampleLogs
from slam_service.service.store.sessions import Sessions


def test_samples_round_trip_and_time_range(sessions: Sessions, samples: SampleLogs) -> None:
    s = sessions.create_session("mono-inertial", {}, owner_key_id=None)
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.integers(1, 5_000_000, 50)).astype(np.int64)
    v = rng.normal(size=(50, 6))
    assert samples.append_samples(s.id, "imu", t, v) == AppendResult(50, 0)
    got = samples.read_samples(s.id, "imu")
    np.testing.assert_array_equal(got.t_ns, t)
    np.testing.assert_array_equal(got.values, v)  # REAL is float64: exact
    window = samples.read_samples(s.id, "imu", start_ns=int(t[10]), end_ns=int(t[19]))
    np.testing.assert_array_equal(window.t_ns, t[10:20])
    assert samples.last_sample_ns(s.id, "imu") == t[-1]
    assert samples.last_sample_ns(s.id, "gps") is None
    odo = samples.read_samples(s.id, "odometry")
    assert odo.t_ns.shape == (0,) and odo.values.shape == (0, 2)


def test_resent_samples_are_duplicates_and_changed_ones_conflict(
    sessions: Sessions, samples: SampleLogs
) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    samples.append_samples(s.id, "gps", [10, 20, 30], [[1, 2, 3, 0.5]] * 3)
    r = samples.append_samples(s.id, "gps", [20, 30, 40], [[1, 2, 3, 0.5]] * 3)
    assert (r.appended, r.duplicates) == (1, 2)
    with pytest.raises(ConflictError, match=r"gps sample 0 .* t_ns 30 .*differs from the stored one"):
        samples.append_samples(s.id, "gps", [30, 50], [[9, 2, 3, 0.5], [1, 2, 3, 0.5]])
    with pytest.raises(
        ConflictError, match=r"gps sample 0 .* t_ns 25 is not after the last stored sample \(40\)"
    ):
        samples.append_samples(s.id, "gps", [25], [[1, 2, 3, 0.5]])
    np.testing.assert_array_equal(samples.read_samples(s.id, "gps").t_ns, [10, 20, 30, 40])  # atomic: no 50


def test_sample_input_errors(sessions: Sessions, samples: SampleLogs) -> None:
    s = sessions.create_session("mono", {}, owner_key_id=None)
    with pytest.raises(StoreError, match=r"odometry sample 1 \(omega\) is not finite"):
        samples.append_samples(s.id, "odometry", [1, 2], [[0.0, 0.0], [1.0, np.inf]])
    with pytest.raises(StoreError, match="must increase strictly: sample 2 has 2 after 5"):
        samples.append_samples(s.id, "odometry", [1, 5, 2], np.zeros((3, 2)))
    with pytest.raises(StoreError, match=r"imu values must have shape \(2, 6\)"):
        samples.append_samples(s.id, "imu", [1, 2], np.zeros((2, 3)))
    with pytest.raises(StoreError, match="integer array"):
        samples.append_samples(s.id, "imu", [1.5], np.zeros((1, 6)))
    with pytest.raises(StoreError, match="sample stream must be one of"):
        samples.append_samples(s.id, "lidar", [1], np.zeros((1, 1)))  # type: ignore[arg-type]
    with pytest.raises(NotFoundError):
        samples.append_samples("nope", "imu", [1], np.zeros((1, 6)))
    assert samples.append_samples(s.id, "odometry", [], []) == AppendResult(0, 0)
    assert samples.read_samples(s.id, "odometry").t_ns.size == 0


@pytest.fixture(scope="module")
def shared_store(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Store]:
    s = Store(tmp_path_factory.mktemp("samples") / "slam.db")
    yield s
    s.close()


@settings(max_examples=60, deadline=None)
@given(
    steps=st.lists(st.integers(1, 10**9), min_size=1, max_size=40),
    cuts=st.lists(st.tuples(st.integers(0, 40), st.integers(0, 40)), min_size=1, max_size=8),
    seed=st.integers(0, 2**32 - 1),
)
def test_overlapping_batches_rebuild_the_series(
    shared_store: Store, steps: list[int], cuts: list[tuple[int, int]], seed: int
) -> None:
    """Property: any sequence of batches, each a contiguous window of one series sent in time order
    (re-sends included), stores exactly the union of the windows."""
    t = np.cumsum(steps).astype(np.int64)
    v = np.random.default_rng(seed).normal(size=(t.size, 2))
    s = shared_store.create_session("mono", {}, owner_key_id=None)
    hi_sent = 0
    for a, b in cuts:
        lo, hi = sorted((min(a, t.size), min(b, t.size)))
        lo = min(lo, hi_sent)  # a window starts at or before the end of what was sent: no gaps
        r = shared_store.append_samples(s.id, "odometry", t[lo:hi], v[lo:hi])
        assert r.appended == max(hi - hi_sent, 0) and r.duplicates == (hi - lo) - r.appended
        hi_sent = max(hi_sent, hi)
    got = shared_store.read_samples(s.id, "odometry")
    np.testing.assert_array_equal(got.t_ns, t[:hi_sent])
    np.testing.assert_array_equal(got.values, v[:hi_sent])
