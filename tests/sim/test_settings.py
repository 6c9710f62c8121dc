"""SimulationConfig and its sections: the default camera is EuRoC cam0, scaled to another image size;
invalid combinations and values are refused with the field's name."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from slam_service.geometry.camera import Equidistant, RadTan
from slam_service.sim.settings import SimulationConfig
from tests.support.cameras import EUROC_CAM0


def test_camera_settings_defaults() -> None:
    assert SimulationConfig().camera.model() == EUROC_CAM0
    vga = SimulationConfig.model_validate(
        {"camera": {"width": 640, "height": 480, "distortion_model": "none"}}
    )
    cam = vga.camera.model()
    assert cam.distortion is None and abs(cam.cu - 319.5) < 15 and abs(cam.cv - 239.5) < 15
    assert cam.fu == pytest.approx(EUROC_CAM0.fu * 640 / 752)
    fish = SimulationConfig.model_validate({"camera": {"distortion_model": "equidistant"}}).camera.model()
    assert fish.distortion == Equidistant(0.0, 0.0, 0.0, 0.0)


def test_scaling_keeps_the_pixel_centre_convention() -> None:
    """Halving the image maps pixel centre x to (x + 0.5) / 2 - 0.5 (DESIGN.md: pixel (0, 0) is the
    centre of the top-left pixel)."""
    half = SimulationConfig.model_validate({"camera": {"width": 376, "height": 240}}).camera.model()
    assert half.fu == EUROC_CAM0.fu * 0.5 and half.fv == EUROC_CAM0.fv * 0.5
    assert half.cu == pytest.approx((EUROC_CAM0.cu + 0.5) / 2 - 0.5, abs=1e-12)
    assert half.cv == pytest.approx((EUROC_CAM0.cv + 0.5) / 2 - 0.5, abs=1e-12)
    assert half.distortion == EUROC_CAM0.distortion  # normalised coefficients do not scale


def test_given_intrinsics_and_distortion_are_used_as_given() -> None:
    cam = SimulationConfig.model_validate(
        {
            "camera": {
                "fu": 300.0,
                "fv": 310.0,
                "cu": 370.0,
                "cv": 250.0,
                "distortion": [0.1, -0.01, 0.0, 0.0, 0.002],
            }
        }
    ).camera.model()
    assert (cam.fu, cam.fv, cam.cu, cam.cv) == (300.0, 310.0, 370.0, 250.0)
    assert cam.distortion == RadTan(0.1, -0.01, 0.0, 0.0, 0.002)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"layout": "euroc", "sensor": "rgbd"}, "rgbd"),
        ({"layout": "tum", "sensor": "stereo"}, "stereo"),
        ({"camera": {"distortion_model": "equidistant", "distortion": [0.1]}}, "coefficients"),
        ({"camera": {"distortion": [0.1, float("nan"), 0.0, 0.0]}}, "finite"),
        ({"camera": {"rate_hz": 100.0}, "imu": {"rate_hz": 50.0}}, "exceeds imu.rate_hz"),
        ({"world": {"room_size": (0.0, 8.0, 3.0)}}, "room_size"),
        ({"duration_s": -1.0}, "duration_s"),
        ({"sensr": "mono"}, "extra"),
    ],
)
def test_bad_configs_are_refused(data: dict[str, object], match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        SimulationConfig.model_validate(data)
