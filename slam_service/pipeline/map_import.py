"""A saved map taken into a new pipeline, to extend it or to localise in it (``run --map-in``,
``--localize-only``; the map file is ``io/map_file.py``).

The run must be the map's: the same sensor mode, rig and features, and the loop closer's vocabulary
(the keyframes' bags of words are of its words). The frontend's map takes the landmarks and keyframes,
the backend's global map every observation (the landmarks dormant: no keyframe of theirs is in the new
window), and the place index the bags of words. The tracker starts lost at the map's last keyframe: the
first frame is tracked from there, or relocalised by the index. The map's frame stays the world frame:
the first new keyframe is the new window's gauge at its relocalised pose.

Extending, new keyframes and landmarks join the map (ids after the saved ones). Localising, the tracker
makes no keyframe and its local map is the keyframes that see the last frame's landmarks; the backend
and the map are left as they were loaded.
"""

from __future__ import annotations

import numpy as np

from slam_service.frontend.local_map import KeyframeRecord
from slam_service.frontend.vocabulary import BowVector
from slam_service.frontend.vocabulary_file import vocabulary_digest
from slam_service.io.map_file import LANDMARK_STATES, MapFileError, SlamMap
from slam_service.pipeline.slam import PipelineError, SlamPipeline


def check_fits(pipeline: SlamPipeline, m: SlamMap, where: str) -> None:
    """PipelineError naming what of the map does not fit this run."""
    if m.mode != pipeline.setup.mode:
        raise PipelineError(f"{where}: a {m.mode} map, but this run's sensor is {pipeline.setup.mode}")
    if m.rig != pipeline.rig:
        raise PipelineError(
            f"{where}: the map's rig {m.rig} is not this run's {pipeline.rig} (other cameras)"
        )
    features = pipeline.config.features.model_dump(mode="json")
    if m.features != features:
        diff = sorted(k for k in features if m.features.get(k) != features[k])
        raise PipelineError(f"{where}: the map's features differ from this run's in {', '.join(diff)}")
    if pipeline.loop_closer is None:
        raise PipelineError(
            f"{where}: continuing a map needs the place index ({pipeline.loop_closing_off}) to find the "
            "camera in it"
        )
    try:
        m.require_vocabulary(vocabulary_digest(pipeline.loop_closer.vocabulary), where)
    except MapFileError as e:
        raise PipelineError(str(e)) from None


def take_map(pipeline: SlamPipeline, m: SlamMap, localize_only: bool, where: str = "map") -> None:
    """Load ``m`` into a new ``pipeline`` (module docstring); PipelineError when it does not fit."""
    check_fits(pipeline, m, where)
    if pipeline.stats.frames_in or pipeline.tracker.map.keyframes:
        raise PipelineError(f"{where}: a map can only be taken by a pipeline before its first frame")
    # each keyframe's observations, in the file's order (grouped by keyframe)
    bounds = np.flatnonzero(np.diff(m.obs_kf_ids)) + 1
    groups = np.split(np.arange(len(m.obs_kf_ids)), bounds) if len(m.obs_kf_ids) else []
    by_kf = {int(m.obs_kf_ids[g[0]]): g for g in groups}
    records = []
    for i, k in enumerate(m.kf_ids.tolist()):
        g = by_kf.get(k, np.zeros(0, np.int64))
        records.append(
            KeyframeRecord(
                k,
                int(m.kf_frame_seq[i]),
                int(m.kf_t_ns[i]),
                m.kf_T_w_c[i].copy(),
                m.obs_lm_ids[g].copy(),
                m.obs_uv[g].copy(),
            )
        )
    tracker = pipeline.tracker
    tracker.map.restore(m.lm_ids, m.lm_p_w, m.lm_descriptors, m.lm_colour, m.lm_tracked, records)
    tracker.resume(localize_only)
    gm = pipeline.backend.global_map
    for i, k in enumerate(m.kf_ids.tolist()):
        gm.add_keyframe(k, int(m.kf_t_ns[i]), m.kf_T_w_c[i].copy())
    for j, p, code in zip(m.lm_ids.tolist(), m.lm_p_w, m.lm_state.tolist(), strict=True):
        gm.add_landmark(j, p)
        # in the map, a landmark is out of the (empty) window: dormant until observed again
        gm.landmarks[j].state = "pending" if LANDMARK_STATES[code] == "pending" else "dormant"
    for k, j, (u, v), r in zip(
        m.obs_kf_ids.tolist(), m.obs_lm_ids.tolist(), m.obs_uv.tolist(), m.obs_u_right.tolist(), strict=True
    ):
        gm.observe(k, j, (u, v, r))
    assert pipeline.loop_closer is not None
    index = pipeline.loop_closer.index
    for i, k in enumerate(m.bow_kf_ids.tolist()):
        a, b = int(m.bow_start[i]), int(m.bow_start[i + 1])
        index.add(k, BowVector(m.bow_words[a:b].copy(), m.bow_weights[a:b].copy()))
    pipeline.localize_only = localize_only
    pipeline.stats.keyframes = 0
