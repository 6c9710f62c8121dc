"""A real run's map as a map file (pipeline/map_export.py): the saved keyframe poses are the run's keyframe
trajectory, its points the run's map, its observations the backend's, and the bags of words the index's."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from slam_service.frontend.place_index import PlaceIndex
from slam_service.frontend.vocabulary_file import default_vocabulary_path, load_vocabulary, vocabulary_digest
from slam_service.io.map_file import LANDMARK_STATES, MapFileError, load_map, save_map
from slam_service.io.sequence import open_sequence
from slam_service.messages import Frame
from slam_service.pipeline.map_export import map_from_pipeline
from slam_service.pipeline.run import RunSensor, sensor_setup, sensor_stream
from slam_service.pipeline.slam import PipelineError, SlamPipeline

pytestmark = pytest.mark.slow

SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"


def _pipeline(sensor: RunSensor, frames: int) -> SlamPipeline:
    with open_sequence(SAMPLE) as seq:
        p = SlamPipeline(sensor_setup(seq, sensor), inertial=sensor.endswith("-inertial"))
        for item in sensor_stream(seq, seq.frame_list[:frames]):
            p.route(p.observe(item) if isinstance(item, Frame) else item)
    return p


@pytest.fixture(scope="module")
def rgbd() -> SlamPipeline:
    p = _pipeline("rgbd", 40)
    assert p.stats.keyframes >= 3
    p.final_bundle_adjustment()  # the map must take the frontend's poses and points, which BA moved
    return p


def test_saved_map_is_the_runs_map(rgbd: SlamPipeline, tmp_path: Path) -> None:
    m = map_from_pipeline(rgbd)
    save_map(m, tmp_path / "run.slammap")
    back = load_map(tmp_path / "run.slammap")
    assert back == m
    kt = rgbd.keyframe_trajectory()
    assert np.array_equal(back.kf_t_ns, kt.t_ns)
    assert np.array_equal(back.keyframe_poses_c0(), kt.poses)
    # the points the run writes (map.ply) are the tracked ones, at the same positions and colours (RGB)
    ids, p_w, colour = rgbd.landmarks()
    tracked = back.lm_ids[back.lm_tracked]
    assert np.array_equal(tracked, ids)
    assert np.array_equal(back.lm_p_w[back.lm_tracked], p_w)
    assert np.array_equal(back.lm_colour[back.lm_tracked], colour[:, ::-1])
    assert back.coloured and back.lm_colour.any()
    # every observation the backend holds of a landmark still in the map, and the descriptors
    gm = rgbd.backend.global_map
    expected = {
        (k, j): o for j, lm in gm.landmarks.items() if lm.state != "removed" for k, o in lm.obs.items()
    }
    saved = {
        (k, j): (u, v, r)
        for k, j, (u, v), r in zip(
            back.obs_kf_ids.tolist(),
            back.obs_lm_ids.tolist(),
            back.obs_uv.tolist(),
            back.obs_u_right.tolist(),
            strict=True,
        )
    }
    assert saved.keys() == expected.keys()
    assert all(np.array_equal(saved[key], expected[key], equal_nan=True) for key in saved)
    assert np.array_equal(back.lm_descriptors, rgbd.tracker.map.descriptors[back.lm_ids])
    states = [LANDMARK_STATES[c] for c in back.lm_state.tolist()]
    assert states == [gm.landmarks[j].state for j in back.lm_ids.tolist()]
    assert back.sensor == "rgbd" and back.rig == rgbd.rig and back.cameras == rgbd.setup.cameras
    assert back.vocabulary is None and len(back.bow_kf_ids) == 0


def test_bags_of_words_are_the_index_entries(rgbd: SlamPipeline) -> None:
    vocab = load_vocabulary(default_vocabulary_path())
    index = PlaceIndex(vocab.n_words)
    m = rgbd.tracker.map
    kf_ids = sorted(m.keyframes)
    for k in kf_ids[1:]:  # one keyframe left out of the index: it has no entry in the file
        index.add(k, vocab.transform(m.descriptors[m.keyframes[k].landmark_ids]))
    saved = map_from_pipeline(rgbd, index, vocab)
    assert saved.vocabulary is not None
    assert saved.vocabulary.digest == vocabulary_digest(vocab) and saved.vocabulary.n_words == vocab.n_words
    assert saved.bow_kf_ids.tolist() == kf_ids[1:]
    for b, k in enumerate(saved.bow_kf_ids.tolist()):
        s, e = saved.bow_start[b], saved.bow_start[b + 1]
        v = index.vector(k)
        assert len(v) > 0
        assert np.array_equal(saved.bow_words[s:e], v.words) and np.array_equal(
            saved.bow_weights[s:e], v.weights
        )
    saved.require_vocabulary(vocabulary_digest(vocab))
    other = dataclasses.replace(vocab, meta={**vocab.meta, "retrained": True})
    with pytest.raises(
        MapFileError, match=r"the map's bags of words are of vocabulary sha256:\w+, not sha256:"
    ):
        saved.require_vocabulary(vocabulary_digest(other))
    with pytest.raises(MapFileError, match="holds no bags of words"):
        map_from_pipeline(rgbd).require_vocabulary(vocabulary_digest(vocab))
    with pytest.raises(PipelineError, match="both the place index and its vocabulary"):
        map_from_pipeline(rgbd, index)
    with pytest.raises(PipelineError, match="not its index"):
        map_from_pipeline(rgbd, PlaceIndex(7), vocab)


def test_a_mono_map_has_no_right_columns(tmp_path: Path) -> None:
    p = _pipeline("mono", 60)
    assert p.stats.keyframes >= 2
    m = map_from_pipeline(p)
    assert m.rig.kind == "mono" and m.sensor == "mono" and not m.coloured
    assert len(m.obs_kf_ids) > 0 and np.isnan(m.obs_u_right).all()
    save_map(m, tmp_path / "mono.slammap")
    assert load_map(tmp_path / "mono.slammap") == m
    assert np.array_equal(m.keyframe_poses_c0(), p.keyframe_trajectory().poses)


def test_an_inertial_run_says_so() -> None:
    p = _pipeline("rgbd-inertial", 30)
    m = map_from_pipeline(p)
    assert (m.sensor, m.mode, m.odometry, m.gps) == ("rgbd-inertial", "rgbd", False, False)
    assert np.array_equal(m.T_b_c[0], p.setup.T_b_c[0]) and len(m.kf_ids) == p.stats.keyframes
