"""Which runs close loops (pipeline/slam.py, ``SlamPipeline._loop_closer``): RGB-D with the default ORB
features does; SIFT features with the shipped (binary) vocabulary do not, and say why, instead of
failing; a vocabulary of the other kind given explicitly is an error naming it."""

from __future__ import annotations

from pathlib import Path

import pytest

from slam_service.config import PipelineConfig
from slam_service.frontend.vocabulary_file import default_vocabulary_path
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import sensor_setup
from slam_service.pipeline.slam import PipelineError, SlamPipeline

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"


def _pipeline(config: dict) -> SlamPipeline:
    with open_sequence(SAMPLE) as seq:
        return SlamPipeline(sensor_setup(seq, "rgbd"), PipelineConfig.model_validate(config))


def test_orb_features_close_loops_sift_ones_say_why_not() -> None:
    assert _pipeline({}).loop_closing_report()["enabled"] is True
    sift = _pipeline({"features": {"name": "sift"}}).loop_closing_report()
    assert sift["enabled"] is False and "loop.vocabulary" in str(sift["reason"])
    off = _pipeline({"loop": {"enabled": False}}).loop_closing_report()
    assert off == {"enabled": False, "reason": "loop.enabled is false"}


def test_a_vocabulary_of_the_other_kind_is_an_error() -> None:
    with pytest.raises(PipelineError, match="a hamming vocabulary, but the features' descriptors need l2"):
        _pipeline({"features": {"name": "sift"}, "loop": {"vocabulary": str(default_vocabulary_path())}})
    with pytest.raises(PipelineError, match=r"loop\.vocabulary"):
        _pipeline({"loop": {"vocabulary": str(SAMPLE / "rgb.txt")}})
