"""Monocular tracking (frontend/mono.py): the motion model's step against scipy's matrix root, and the
tracker's input checks. Whole monocular runs are tests/pipeline/test_slam.py."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.mono import MonoTracker, MonoTrackingError
from slam_service.frontend.tracker import FrameObservation
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_exp

# --- the motion model --------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore::RuntimeWarning:scipy")
@settings(max_examples=200, deadline=None)
@given(
    w=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    v=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    frames=st.integers(1, 12),
)
def test_step_is_the_principal_root_of_the_motion(w: list[float], v: list[float], frames: int) -> None:
    T = se3_exp(np.array(w + v))
    step = MonoTracker._step(T, frames)
    np.testing.assert_allclose(np.linalg.matrix_power(step, frames), T, atol=1e-9)
    np.testing.assert_allclose(
        step, np.real(scipy.linalg.fractional_matrix_power(T, 1.0 / frames)), atol=1e-7
    )


# --- input checks ------------------------------------------------------------------------------------------


def test_a_frame_without_its_image_is_refused() -> None:
    cam = CameraModel(64, 48, 50.0, 50.0, 32.0, 24.0)
    tracker = MonoTracker(cam)
    feats = FeatureDetector().detect(np.zeros((48, 64), np.uint8))
    nan = np.zeros(0)
    with pytest.raises(MonoTrackingError, match=r"frame 7: .*needs the grey image"):
        tracker.track(FrameObservation(7, 0, feats, nan, nan))
    with pytest.raises(MonoTrackingError, match=r"frame 8: .*uint8 grey image, got float64"):
        tracker.track(FrameObservation(8, 0, feats, nan, nan, image=np.zeros((48, 64))))  # type: ignore[arg-type]
