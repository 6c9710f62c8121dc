"""What every observer shares (frontend/observer.py): decoding, stage timings, the setup."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from slam_service.config import PipelineConfig
from slam_service.frontend.observe_mono import MonoObserver
from slam_service.frontend.observer import ObserveError, SensorSetup, decode_image
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.messages import Frame, ImageRef

CAM = CameraModel(64, 48, 50.0, 50.0, 32.0, 24.0, distortion=RadTan(-0.1, 0.01))


def test_decode_image_round_trips_png_and_names_what_it_cannot_decode() -> None:
    img = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    np.testing.assert_array_equal(decode_image(buf.tobytes(), cv2.IMREAD_UNCHANGED, "d.png"), img)
    with pytest.raises(ObserveError, match=r"^junk\.png: not a decodable image \(5 bytes\)$"):
        decode_image(b"hello", cv2.IMREAD_COLOR, "junk.png")


def test_stage_timings_go_to_the_dict_given() -> None:
    stages: dict[str, list[float]] = {}
    obs = MonoObserver(SensorSetup("mono", (CAM,), (np.eye(4),)), PipelineConfig(), stages)
    _ok, buf = cv2.imencode(".png", np.zeros((48, 64), np.uint8))
    data = buf.tobytes()
    for seq in range(3):
        obs.observe(Frame(seq, seq, ImageRef("x.png", lambda: data)))
    assert obs.stage_ms is stages
    assert sorted(stages) == ["decode", "detect"] and all(len(v) == 3 for v in stages.values())
    assert all(x >= 0.0 for v in stages.values() for x in v)


def test_a_setup_pickles_for_the_observer_process() -> None:
    setup = SensorSetup("rgbd", (CAM,), (np.eye(4),), depth_scale=5000.0, depth_invalid=(0.0, 65535.0))
    back = pickle.loads(pickle.dumps(setup))
    assert back.mode == "rgbd" and back.cameras == setup.cameras and back.depth_scale == 5000.0
    np.testing.assert_array_equal(back.T_b_c[0], np.eye(4))
