"""Observing ahead (pipeline/observe.py): a stream of frames and timed samples comes back in its order,
each frame replaced by the observation the pipeline itself makes of it, in a thread and in a process."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from slam_service.frontend.tracker import FrameObservation
from slam_service.geometry.camera import CameraModel
from slam_service.messages import Frame, GpsSample, ImageRef, ImuSample, TimedSample
from slam_service.pipeline.observe import observed
from slam_service.pipeline.slam import SensorSetup, SlamPipeline

CAM = CameraModel(160, 120, 120.0, 120.0, 80.0, 60.0)


def _frame(seq: int) -> Frame:
    rng = np.random.default_rng(seq)
    img = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (0, 0), 1.5)
    data = cv2.imencode(".png", img)[1].tobytes()
    return Frame(10 * seq, seq, ImageRef(f"{seq}.png", lambda: data))


def _stream() -> list[Frame | TimedSample]:
    out: list[Frame | TimedSample] = []
    for seq in range(6):
        out.append(ImuSample(10 * seq - 5, np.zeros(3), np.full(3, float(seq))))
        if seq % 2:
            out.append(GpsSample(10 * seq - 1, np.full(3, float(seq)), 1.0))
        out.append(_frame(seq))
    out.append(ImuSample(60, np.zeros(3), np.zeros(3)))
    return out


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_the_stream_comes_back_in_order_with_each_frame_observed(mode: str) -> None:
    pipeline = SlamPipeline(SensorSetup("mono", (CAM,), (np.eye(4),)))
    stream = _stream()
    got = list(observed(pipeline, stream, mode))  # type: ignore[arg-type]
    assert len(got) == len(stream)
    for item, out in zip(stream, got, strict=True):
        if isinstance(item, Frame):
            assert isinstance(out, FrameObservation) and (out.seq, out.t_ns) == (item.seq, item.t_ns)
            want = pipeline.observe(item)
            np.testing.assert_array_equal(out.features.uv, want.features.uv)
            np.testing.assert_array_equal(out.image, want.image)  # type: ignore[arg-type]
        else:
            assert type(out) is type(item) and out.t_ns == item.t_ns
    assert len(pipeline.stats.stage_ms["detect"]) == 2 * 6  # observed ahead, then here for the oracle
