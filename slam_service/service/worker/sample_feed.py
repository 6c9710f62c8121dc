"""A session's stored samples fed into its pipeline's stream, in time order with its frames (DESIGN.md,
"Sensor fusion").

Before a frame is tracked, every stored sample of every stream up to the frame's time is fed, as
``slam-service run``'s ``pipeline.run.sensor_stream`` orders them (a sample at a frame's time before the
frame; streams at the same time in the order imu, odometry, gps). Live, the store may not hold a stream up
to the frame yet: the worker lets a frame wait for the IMU a while (``ChildSession``), then the frame gets
what is stored, and that stream's *cut* (the time of its last sample fed) is recorded. Samples stored after
a later frame was fed come before the next frame: they are *late* (the pipeline takes them if its last
keyframe is older). Cuts below a frame's time are kept as runs of frames (:class:`~..engine.SampleCut`) in
the replay snapshot, so that a replay feeds each frame exactly what the live run fed it: the store's
timestamps strictly increase per stream, so the samples up to a cut never change once one exists.

IMU timestamps are in the IMU's clock: ``t_cam = t_imu - time_offset`` (Kalibr's ``timeshift_cam_imu``).
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Final

import numpy as np

from slam_service.messages import GpsSample, ImuSample, OdometrySample, TimedSample
from slam_service.service.engine import SampleCut
from slam_service.service.session_setup import SAMPLE_STREAMS, SampleStreamName
from slam_service.service.store import Samples, Store

_ORDER: Final = {s: i for i, s in enumerate(SAMPLE_STREAMS)}


@dataclass(frozen=True)
class Fed:
    """What :meth:`SampleFeed.take` gives a frame: its samples in time order (camera clock), and per stream
    whether the store covered the frame's time (False: the frame got what was stored then)."""

    samples: list[TimedSample]
    covered: dict[SampleStreamName, bool]
    counts: dict[SampleStreamName, int]


def _samples(stream: SampleStreamName, rows: Samples, offset_ns: int) -> list[TimedSample]:
    t = (rows.t_ns - offset_ns).tolist()
    v = rows.values
    if stream == "imu":
        return [ImuSample(ti, v[i, :3].copy(), v[i, 3:].copy()) for i, ti in enumerate(t)]
    if stream == "odometry":
        return [OdometrySample(ti, float(v[i, 0]), float(v[i, 1])) for i, ti in enumerate(t)]
    return [GpsSample(ti, v[i, :3].copy(), float(v[i, 3])) for i, ti in enumerate(t)]


class SampleFeed:
    """The samples of session ``session_id`` in ``store``, frame by frame (module docstring).

    ``replay``: the cuts of a snapshot, fed exactly for the frames they cover; ``cuts`` are those recorded
    so far (the same runs again after a replay)."""

    def __init__(
        self, store: Store, session_id: str, *, imu_offset_ns: int = 0, replay: Iterable[SampleCut] = ()
    ) -> None:
        self.store = store
        self.session_id = session_id
        self.offset_ns: dict[SampleStreamName, int] = {s: 0 for s in SAMPLE_STREAMS}
        self.offset_ns["imu"] = int(imu_offset_ns)
        self.fed_ns: dict[SampleStreamName, int] = {s: -1 for s in SAMPLE_STREAMS}  # store clock
        self.cuts: list[SampleCut] = []
        self._open: dict[SampleStreamName, int] = {}  # stream -> index in cuts of its latest run
        self._last_seq: int | None = None
        self._replay: dict[SampleStreamName, list[SampleCut]] = {s: [] for s in SAMPLE_STREAMS}
        for cut in sorted(replay, key=lambda c: c.first_seq):
            self._replay[cut.stream].append(cut)

    def imu_covers(self, t_ns: int) -> bool:
        """Whether the store holds IMU samples up to camera time ``t_ns``."""
        last = self.store.last_sample_ns(self.session_id, "imu")
        return last is not None and last >= t_ns + self.offset_ns["imu"]

    def _replayed_cut(self, stream: SampleStreamName, seq: int) -> int | None:
        runs = self._replay[stream]
        i = bisect.bisect_right([r.first_seq for r in runs], seq) - 1
        return runs[i].cut_ns if i >= 0 and runs[i].first_seq <= seq <= runs[i].last_seq else None

    def take(self, seq: int, t_ns: int, *, replaying: bool = False) -> Fed:
        """The samples to feed before frame ``seq`` at camera time ``t_ns``: those after the last fed, up to
        the frame's time (live) or to the snapshot's cut (``replaying``, for the frames a cut covers)."""
        taken: list[tuple[int, int, TimedSample]] = []
        covered: dict[SampleStreamName, bool] = {}
        counts: dict[SampleStreamName, int] = {}
        for stream in SAMPLE_STREAMS:
            hi = t_ns + self.offset_ns[stream]  # the frame's time in the stream's clock
            replayed = self._replayed_cut(stream, seq) if replaying else None
            # live: the last stored before the rows, so that a stream found covering hi has every row <= hi
            last = self.store.last_sample_ns(self.session_id, stream) if replayed is None else None
            end = hi if replayed is None else replayed
            rows = (
                self.store.read_samples(self.session_id, stream, start_ns=self.fed_ns[stream] + 1, end_ns=end)
                if end > self.fed_ns[stream]
                else Samples(np.zeros(0, np.int64), np.zeros((0, 1)))
            )
            if rows.t_ns.size:
                self.fed_ns[stream] = int(rows.t_ns[-1])
            if replayed is not None:
                cut = replayed
            elif last is not None and last >= hi:
                cut = hi
            else:
                cut = self.fed_ns[stream]
            covered[stream] = cut == hi
            counts[stream] = int(rows.t_ns.size)
            if cut != hi:
                self._record(stream, cut, seq)
            order = _ORDER[stream]
            taken += [(s.t_ns, order, s) for s in _samples(stream, rows, self.offset_ns[stream])]
        self._last_seq = seq
        taken.sort(key=lambda x: (x[0], x[1]))
        return Fed([s for _, _, s in taken], covered, counts)

    def _record(self, stream: SampleStreamName, cut_ns: int, seq: int) -> None:
        """Frame ``seq`` got ``stream`` up to ``cut_ns`` only: extend the stream's run of the previous frame
        with the same cut, or start one."""
        i = self._open.get(stream)
        if i is not None:
            run = self.cuts[i]
            if run.cut_ns == cut_ns and run.last_seq == self._last_seq:
                self.cuts[i] = replace(run, last_seq=seq)
                return
        self._open[stream] = len(self.cuts)
        self.cuts.append(SampleCut(stream, cut_ns, seq, seq))
