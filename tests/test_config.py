"""The configuration tree (slam_service/config.py): config.yaml round trip, every tunable in it, errors
that name the field, and the names an older flat tree used."""

from __future__ import annotations

import warnings
from typing import Any

import pytest
import yaml
from pydantic import BaseModel, ValidationError

from slam_service.config import (
    MonoConfig,
    PipelineConfig,
    RgbdConfig,
    StereoConfig,
    StereoKltConfig,
    StereoMatchConfig,
    TrackingConfig,
    TwoViewConfig,
)


def _yaml(cfg: PipelineConfig) -> str:
    # what pipeline/run.py writes to DIR/config.yaml
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def _leaves(doc: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in doc.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _models(model: type[BaseModel]) -> list[type[BaseModel]]:
    found = [model]
    for f in model.model_fields.values():
        if isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel):
            found += _models(f.annotation)
    return found


def test_config_yaml_round_trips_the_defaults_and_a_changed_tree() -> None:
    for cfg in (
        PipelineConfig(),
        PipelineConfig.model_validate(
            {
                "features": {"name": "orb"},
                "tracking": {
                    "mono": {"max_tracks": 300, "init": {"rh_threshold": 0.45, "huber_px": 2.0}},
                    "stereo": {
                        "matcher": "klt",
                        "klt": {"window_px": 21},
                        "descriptor": {"max_disparity_px": 90},
                    },
                    "rgbd": {"depth_noise": 0.01},
                },
                "backend": {"lag": 12, "bundle_adjustment": {"method": "dogleg"}},
            }
        ),
    ):
        text = _yaml(cfg)
        back = PipelineConfig.model_validate(yaml.safe_load(text))
        assert back == cfg
        assert _yaml(back) == text


def test_config_yaml_holds_the_tunables_that_were_hidden_in_the_frontend_at_their_old_values() -> None:
    # the defaults the frontend's option classes and constants had before they joined the tree (a run's
    # outputs stay bit-identical only if these do)
    before = {
        "tracking.refine_iterations": 5,
        "tracking.mono.descriptor_radius_px": 2.0,
        "tracking.mono.track_exclusion_px": 3.0,
        "tracking.mono.reestimate_fraction": 0.1,
        "tracking.mono.init.rh_threshold": 0.5,  # the tracker's override of the paper's 0.45
        "tracking.mono.init.sigma_px": 1.0,
        "tracking.mono.init.essential_threshold_px": None,
        "tracking.mono.init.homography_threshold_px": None,
        "tracking.mono.init.max_reprojection_px": None,
        "tracking.mono.init.min_parallax_deg": 1.0,
        "tracking.mono.init.min_median_parallax_deg": 1.0,
        "tracking.mono.init.min_points": 50,
        "tracking.mono.init.ambiguity_ratio": 0.75,
        "tracking.mono.init.confidence": 0.999,
        "tracking.mono.init.max_iterations": 2000,
        "tracking.mono.init.method": "pycolmap",
        "tracking.mono.init.refine": True,
        "tracking.mono.init.refine_iterations": 15,
        "tracking.mono.init.huber_px": None,
        "tracking.stereo.descriptor.row_tolerance_px": 2.0,
        "tracking.stereo.descriptor.min_disparity_px": 0.0,
        "tracking.stereo.descriptor.max_disparity_px": None,
        "tracking.stereo.descriptor.max_descriptor_distance": 75.0,
        "tracking.stereo.descriptor.ratio": 0.9,
        "tracking.stereo.descriptor.octave_window": 1,
        "tracking.stereo.descriptor.sad_half_window": 5,
        "tracking.stereo.descriptor.sad_search": 5,
        "tracking.stereo.descriptor.patch_normalisation": "mean",
        "tracking.stereo.descriptor.subpixel_fit": "parabola",
        "tracking.stereo.descriptor.sad_outlier_factor": 2.1,
        "tracking.stereo.descriptor.mutual": True,
        "tracking.stereo.descriptor.left_right_check_px": 1.0,
        "tracking.stereo.klt.window_px": 15,
        "tracking.stereo.klt.levels": 4,
        "tracking.stereo.klt.fb_threshold_px": 0.5,
        "tracking.stereo.klt.row_tolerance_px": 1.0,
        "tracking.stereo.klt.min_disparity_px": 0.0,
        "tracking.stereo.klt.max_disparity_px": None,
        "tracking.rgbd.window": 3,
        "tracking.rgbd.min_valid": 5,
        "tracking.rgbd.max_relative_spread": 0.05,
        "tracking.rgbd.depth_noise": 0.008,
    }
    leaves = _leaves(yaml.safe_load(_yaml(PipelineConfig())))
    assert {k: leaves.get(k, "missing") for k in before} == before


def test_every_field_of_the_tree_is_in_config_yaml_and_documented() -> None:
    leaves = _leaves(yaml.safe_load(_yaml(PipelineConfig())))
    models = _models(PipelineConfig)
    for sub in (TrackingConfig, MonoConfig, TwoViewConfig, StereoConfig, StereoMatchConfig, StereoKltConfig):
        assert sub in models
    assert RgbdConfig in models
    expected = 0
    for m in models:
        for name, f in m.model_fields.items():
            is_model = isinstance(f.annotation, type) and issubclass(f.annotation, BaseModel)
            expected += not is_model
            if m is not PipelineConfig:  # the root's fields are the sections
                assert f.description, f"{m.__name__}.{name} has no description"
    assert len(leaves) == expected
    # the sensors' settings are sub-models of tracking, not name prefixes
    prefixed = [k for k in leaves if k.split(".")[-1].startswith(("mono_", "stereo_", "rgbd_", "klt_"))]
    assert [k for k in prefixed if not k.startswith(("backend.", "tracking.mono.klt_"))] == []


@pytest.mark.parametrize(
    ("doc", "where", "message"),
    [
        (
            {"tracking": {"mono": {"klt_levels": 99}}},
            ("tracking", "mono", "klt_levels"),
            "less than or equal",
        ),
        (
            {"tracking": {"mono": {"init": {"rh_threshold": 1.5}}}},
            ("tracking", "mono", "init", "rh_threshold"),
            "",
        ),
        (
            {"tracking": {"stereo": {"matcher": "sad"}}},
            ("tracking", "stereo", "matcher"),
            "'klt' or 'descriptor'",
        ),
        (
            {"tracking": {"stereo": {"klt": {"windw_px": 15}}}},
            ("tracking", "stereo", "klt", "windw_px"),
            "Extra",
        ),
        (
            {"tracking": {"stereo": {"klt": {"window_px": 16}}}},
            ("tracking", "stereo", "klt"),
            "window_px must be odd",
        ),
        ({"tracking": {"rgbd": {"min_valid": 10}}}, ("tracking", "rgbd"), "min_valid (10) must be at most"),
        ({"tracking": {"max_depth_m": 0.05}}, ("tracking",), "max_depth_m (0.05) must be > min_depth_m"),
        (
            {"tracking": {"stereo": {"descriptor": {"max_disparity_px": 0.0}}}},
            ("tracking", "stereo", "descriptor"),
            "max_disparity_px (0.0) must be None or > min_disparity_px",
        ),
    ],
)
def test_validation_errors_name_the_field(doc: dict[str, Any], where: tuple[str, ...], message: str) -> None:
    with pytest.raises(ValidationError) as err:
        PipelineConfig.model_validate(doc)
    first = err.value.errors()[0]
    assert tuple(first["loc"]) == where
    assert message in first["msg"]


def test_the_old_flat_names_are_read_with_a_warning_naming_their_new_field() -> None:
    old = {
        "rgbd_depth_noise": 0.01,
        "tracking": {
            "stereo_matcher": "klt",
            "stereo_klt_window_px": 20,  # made odd where it was used: 21
            "klt_window_px": 17,
            "klt_levels": 2,
            "klt_fb_threshold_px": 0.7,
            "mono_track_spacing_px": 8.0,
            "mono_max_tracks": 300,
            "mono_init_max_points": 200,
            "mono_min_parallax_deg": 1.5,
            "mono_octave_factor": 1.3,
            "mono_max_init_frames": 100,
            "mono": {"descriptor_radius_px": 2.5},  # a new field beside the old names
        },
    }
    with pytest.warns(FutureWarning) as caught:
        cfg = PipelineConfig.model_validate(old)
    messages = {str(w.message) for w in caught}
    assert (
        "config: tracking.mono_max_tracks is now tracking.mono.max_tracks; the old name will go" in messages
    )
    assert "config: rgbd_depth_noise is now tracking.rgbd.depth_noise; the old name will go" in messages
    assert len(messages) == 12
    new = PipelineConfig.model_validate(
        {
            "tracking": {
                "stereo": {"matcher": "klt", "klt": {"window_px": 21}},
                "mono": {
                    "klt_window_px": 17,
                    "klt_levels": 2,
                    "klt_fb_threshold_px": 0.7,
                    "track_spacing_px": 8.0,
                    "max_tracks": 300,
                    "init_max_points": 200,
                    "min_parallax_deg": 1.5,
                    "octave_factor": 1.3,
                    "max_init_frames": 100,
                    "descriptor_radius_px": 2.5,
                },
                "rgbd": {"depth_noise": 0.01},
            }
        }
    )
    assert cfg == new
    assert "mono_max_tracks" not in _yaml(cfg)  # config.yaml has only the new names


def test_an_old_name_and_its_new_field_together_are_an_error_naming_both() -> None:
    with pytest.raises(ValidationError) as err, warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        PipelineConfig.model_validate({"tracking": {"mono_max_tracks": 3, "mono": {"max_tracks": 4}}})
    first = err.value.errors()[0]
    assert tuple(first["loc"]) == ("tracking",)
    assert "tracking.mono_max_tracks and tracking.mono.max_tracks are the same setting" in first["msg"]


def test_models_given_as_objects_are_taken_as_they_are() -> None:
    mono = MonoConfig(max_tracks=5)
    cfg = PipelineConfig(tracking=TrackingConfig(mono=mono))
    assert cfg.tracking.mono is mono
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no old name: no warning
        assert PipelineConfig.model_validate(cfg.model_dump()) == cfg
