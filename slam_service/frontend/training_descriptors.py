"""The training set of a vocabulary (notes 7.4.1: "we use the keypoints and descriptors to construct
vocabularies"): the descriptors the pipeline's feature detector finds in sequences' cam0 images.

``--features orb`` is the pipeline's default detector (``DetectorConfig()``: Harris corners with ORB
descriptors); ``sift`` the same corners with SIFT descriptors. A vocabulary is only useful with the
descriptor it was trained on, so the detector configuration goes into the vocabulary's ``meta``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from slam_service.config import DetectorConfig
from slam_service.frontend.features import FeatureDetector
from slam_service.frontend.observer import decode_image
from slam_service.io.sequence import open_sequence

FeatureKind = Literal["orb", "sift"]


def detector_config(features: FeatureKind, detector: str = "harris") -> DetectorConfig:
    """The detector configuration of ``features`` descriptors at ``detector`` keypoints (the pipeline's
    defaults otherwise); ValueError for a detector that makes the other descriptor."""
    if detector in ("orb", "sift") and detector != features:
        raise ValueError(f"detector {detector} makes {detector} descriptors, not {features}")
    return DetectorConfig.model_validate({"name": detector, "descriptor": features})


@dataclass(frozen=True)
class ImageDescriptors:
    """The descriptors of one training image and where it came from."""

    sequence: str
    image: str
    descriptors: NDArray


def sequence_descriptors(
    path: str | os.PathLike[str], detector: FeatureDetector, every: int = 1
) -> Iterator[ImageDescriptors]:
    """The descriptors of every ``every``-th cam0 image of a TUM, EuRoC or KITTI sequence (folder or
    archive), in frame order."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    with open_sequence(path) as seq:
        for i, frame in enumerate(seq.frames()):
            if i % every:
                continue
            img = decode_image(frame.image.load(), cv2.IMREAD_GRAYSCALE, frame.image.name)
            feats = detector.detect(img)
            yield ImageDescriptors(seq.name, frame.image.name, np.ascontiguousarray(feats.descriptors))
