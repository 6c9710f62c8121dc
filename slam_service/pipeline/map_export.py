"""A pipeline's whole map as a :class:`~slam_service.io.map_file.SlamMap` (the map file's content).

Here, not in ``io``: the map is read from the frontend's map (poses after the final bundle adjustment,
points, descriptors, colours, which landmarks it still tracks) and the backend's global map (every
keyframe's observations, each landmark's state), and only the pipeline layer sees both.
"""

from __future__ import annotations

import numpy as np

from slam_service.frontend.place_index import PlaceIndex
from slam_service.frontend.vocabulary import Vocabulary
from slam_service.frontend.vocabulary_file import vocabulary_digest
from slam_service.io.map_file import LANDMARK_STATES, SlamMap, VocabularyId
from slam_service.messages import SensorKind
from slam_service.pipeline.slam import PipelineError, SlamPipeline


def map_from_pipeline(
    pipeline: SlamPipeline, index: PlaceIndex | None = None, vocabulary: Vocabulary | None = None
) -> SlamMap:
    """The map of ``pipeline`` now: its keyframes, its landmarks that were not removed, their observations,
    and with ``index`` (of ``vocabulary``'s words) the keyframes' bags of words in it."""
    if (index is None) != (vocabulary is None):
        raise PipelineError("a map's bags of words need both the place index and its vocabulary")
    if index is not None and vocabulary is not None and index.n_words != vocabulary.n_words:
        raise PipelineError(
            f"the place index has {index.n_words} words, the vocabulary {vocabulary.n_words}: not its index"
        )
    tm, gm = pipeline.tracker.map, pipeline.backend.global_map
    kfs = sorted(tm.keyframes.values(), key=lambda k: k.t_ns)
    if set(tm.keyframes) != set(gm.keyframes):
        raise PipelineError("the frontend's and the backend's keyframes differ: the map cannot be saved")
    lm_ids = np.array(sorted(j for j, lm in gm.landmarks.items() if lm.state != "removed"), np.int64)
    if lm_ids.size and int(lm_ids[-1]) >= len(tm):
        raise PipelineError(f"landmark {int(lm_ids[-1])} of the backend is not in the frontend's map")
    code = {s: i for i, s in enumerate(LANDMARK_STATES)}
    kept = set(lm_ids.tolist())
    o_kf: list[int] = []
    o_lm: list[int] = []
    o_val: list[tuple[float, float, float]] = []
    for k in kfs:
        for j in gm.keyframes[k.kf_id].observed:
            if j in kept:
                o_kf.append(k.kf_id)
                o_lm.append(j)
                o_val.append(gm.landmarks[j].obs[k.kf_id])
    obs = np.array(o_val, np.float64).reshape(-1, 3)
    bow_kf: list[int] = []
    starts = [0]
    words: list[np.ndarray] = []
    weights: list[np.ndarray] = []
    if index is not None:
        for k in kfs:
            if k.kf_id in index:
                v = index.vector(k.kf_id)
                bow_kf.append(k.kf_id)
                words.append(v.words.astype(np.int32))
                weights.append(v.weights.astype(np.float64))
                starts.append(starts[-1] + len(v))
    inertial = pipeline.imu_predictor is not None
    aiding = pipeline.backend.aiding
    gps = aiding is not None and aiding.gps is not None
    setup = pipeline.setup
    return SlamMap(
        sensor=_sensor(setup.mode, inertial),
        odometry=aiding is not None and aiding.odometry is not None,
        gps=gps,
        cameras=tuple(setup.cameras),
        T_b_c=np.stack([np.asarray(T, np.float64) for T in setup.T_b_c]),
        depth_scale=float(setup.depth_scale),
        depth_invalid=tuple(float(x) for x in setup.depth_invalid),
        rig=pipeline.rig,
        T_c_c0=np.array(pipeline.T_rect_c0, np.float64),
        # the pipeline's output frame (pipeline.output_pose): the fixes' frame with GPS
        T_out_w=np.array(pipeline.backend.T_out_w(), np.float64) if gps else np.eye(4),
        features=pipeline.config.features.model_dump(mode="json"),
        coloured=setup.mode == "rgbd",  # only the RGB-D observer samples colours
        vocabulary=None
        if vocabulary is None
        else VocabularyId(vocabulary_digest(vocabulary), vocabulary.n_words),
        kf_ids=np.array([k.kf_id for k in kfs], np.int64),
        kf_t_ns=np.array([k.t_ns for k in kfs], np.int64),
        kf_frame_seq=np.array([k.frame_seq for k in kfs], np.int64),
        kf_T_w_c=np.array([k.T_w_c for k in kfs], np.float64).reshape(-1, 4, 4),
        lm_ids=lm_ids,
        lm_p_w=tm.p_w[lm_ids].astype(np.float64),
        lm_descriptors=tm.descriptors[lm_ids].copy(),
        lm_colour=np.ascontiguousarray(tm.colour[lm_ids][:, ::-1]),  # the observer samples BGR
        lm_state=np.array([code[gm.landmarks[j].state] for j in lm_ids.tolist()], np.uint8),
        lm_tracked=tm.alive[lm_ids].copy(),
        obs_kf_ids=np.array(o_kf, np.int64),
        obs_lm_ids=np.array(o_lm, np.int64),
        obs_uv=obs[:, :2].copy(),
        obs_u_right=obs[:, 2].copy(),
        bow_kf_ids=np.array(bow_kf, np.int64),
        bow_start=np.array(starts, np.int64),
        bow_words=np.concatenate(words) if words else np.zeros(0, np.int32),
        bow_weights=np.concatenate(weights) if weights else np.zeros(0),
    )


def _sensor(mode: str, inertial: bool) -> SensorKind:
    kinds: dict[tuple[str, bool], SensorKind] = {
        ("mono", False): "mono",
        ("stereo", False): "stereo",
        ("rgbd", False): "rgbd",
        ("mono", True): "mono-inertial",
        ("stereo", True): "stereo-inertial",
        ("rgbd", True): "rgbd-inertial",
    }
    return kinds[(mode, inertial)]


def saved_map(pipeline: SlamPipeline) -> SlamMap:
    """The map ``run --map-out`` and a finished session save: with the loop closer's bags of words when the
    pipeline has one (a map without them cannot be relocalised in)."""
    lc = pipeline.loop_closer
    return (
        map_from_pipeline(pipeline, lc.index, lc.vocabulary)
        if lc is not None
        else map_from_pipeline(pipeline)
    )
