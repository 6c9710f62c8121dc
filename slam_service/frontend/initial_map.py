"""The monocular tracker's initialisation (notes 7.3; the two-view geometry is
``frontend/initialization.py``): the reference frame's features tracked by KLT until the view has
enough parallax, and the initial map made of a two-view initialisation, with the frames in between
localised by PnP against it (notes 7.2) so that none of them is lost.

The scale is that of the two-view initialisation (median scene depth 1); after a loss the new map
starts at the motion model's prediction with the baseline of the motion model's speed, so the run
stays in one world frame at about the same scale.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from slam_service.config import MonoConfig
from slam_service.frontend.local_map import KeyframeRecord, LocalMap
from slam_service.frontend.matching import track_klt
from slam_service.frontend.tracker import FrameObservation
from slam_service.frontend.tracks import features_at
from slam_service.geometry.lie import se3_inverse
from slam_service.messages import KeyframeMsg

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
# RANSAC PnP of landmark ids seen at pixels: (T_w_c or None, inlier mask), as Tracker._pnp_uv
PnP = Callable[[IntArray, FloatArray], tuple[FloatArray | None, NDArray[np.bool_]]]


@dataclass
class InitState:
    """The reference frame of an initialisation and its features' KLT tracks since then."""

    ref: FrameObservation
    uv: FloatArray  # (N, 2) in the last frame, NaN once lost
    frames: list[tuple[int, int, FloatArray]] = field(default_factory=list)  # (seq, t_ns, uv) after ref
    next_attempt: int = 1  # frames after ref before the next two-view attempt

    def follow(self, prev_image: NDArray[np.uint8], image: NDArray[np.uint8], mono: MonoConfig) -> IntArray:
        """Move the reference's tracks into ``image`` (KLT with the forward-backward check; a lost track
        becomes NaN); the reference features still tracked."""
        alive = np.flatnonzero(np.isfinite(self.uv[:, 0]))
        uv1, ok = track_klt(
            prev_image,
            image,
            self.uv[alive],
            window=mono.klt_window_px,
            levels=mono.klt_levels,
            fb_threshold=mono.klt_fb_threshold_px,
        )
        self.uv[:] = np.nan
        self.uv[alive[ok]] = uv1[ok]
        return alive[ok]


def next_attempt(frames: int, parallax_deg: float, min_parallax_deg: float) -> int:
    """The frame count after the reference at which a two-view attempt that lacked parallax is worth
    repeating: parallax grows about linearly with the baseline (and an attempt costs far more than
    tracking a frame), bounded to 1.1 to 2 times the frames so far."""
    return math.ceil(frames * min(max(min_parallax_deg / parallax_deg, 1.1), 2.0))


def strongest_points(sel: IntArray, points: FloatArray, cap: int) -> tuple[IntArray, FloatArray]:
    """At most ``cap`` (0: all) of the reference features ``sel`` and their points: the lowest feature
    indices, which are the strongest of each image cell, so the kept points stay spread."""
    if cap and len(sel) > cap:
        keep = np.sort(np.argsort(sel, kind="stable")[:cap])
        sel, points = sel[keep], points[keep]
    return sel, points


def initial_scale(reinit_speed: float | None, frames: int, T_c1_c0: FloatArray) -> float:
    """The initial map's scale: 1 for the first map (the initialiser's median depth 1); after a loss the
    baseline that the motion model's speed ``reinit_speed`` [map units / frame] gives over ``frames``."""
    if reinit_speed is None:
        return 1.0
    return reinit_speed * frames / max(float(np.linalg.norm(T_c1_c0[:3, 3])), 1e-12)


@dataclass(frozen=True)
class InitialMap:
    """Keyframes 0 (the reference) and 1 (the frame that initialised), what the backend gets of them,
    the landmarks with their pixels and descriptors in keyframe 1, and the frames in between localised
    (``recovered`` as TrackingResult holds them; ``T_w_last``/``last_seq``: the last one localised)."""

    kf1: KeyframeRecord
    msg0: KeyframeMsg
    msg1: KeyframeMsg
    ids: IntArray
    uv1: FloatArray
    desc: NDArray
    recovered: tuple[tuple[int, int, int, FloatArray], ...]
    T_w_last: FloatArray
    last_seq: int


def build_initial_map(
    local_map: LocalMap,
    st: InitState,
    obs: FrameObservation,
    sel: IntArray,
    points_c0: FloatArray,
    T_c1_c0: FloatArray,
    T_w_c0: FloatArray,
    scale: float,
    kf0_id: int,
    descriptor_radius_px: float,
    pnp_uv: PnP,
) -> InitialMap:
    """Keyframes ``kf0_id`` (the reference at ``T_w_c0``) and ``kf0_id + 1`` (``obs``) and the landmarks
    of the reference features ``sel`` (``points_c0`` in the reference camera, scaled by ``scale`` with the
    baseline of ``T_c1_c0``) added to ``local_map``; the frames of ``st`` in between localised by PnP."""
    ref = st.ref
    T_c1_c0 = T_c1_c0.copy()
    T_c1_c0[:3, 3] *= scale
    T_w_c1 = T_w_c0 @ se3_inverse(T_c1_c0)
    p_w = (points_c0 * scale) @ T_w_c0[:3, :3].T + T_w_c0[:3, 3]
    uv0, uv1 = ref.features.uv[sel], st.uv[sel]
    # landmarks take the descriptor of this frame's feature at their track (the latest appearance)
    desc = ref.features.descriptors[sel].copy()
    near = features_at(obs.features, uv1, descriptor_radius_px)
    desc[near >= 0] = obs.features.descriptors[near[near >= 0]]
    kf1_id = kf0_id + 1
    ids = local_map.add_landmarks(p_w, desc, kf0_id, ref.seq, None)
    local_map.num_obs[ids] = 2
    kf0 = KeyframeRecord(kf0_id, ref.seq, ref.t_ns, T_w_c0.copy(), ids.copy(), uv0.copy())
    kf1 = KeyframeRecord(kf1_id, obs.seq, obs.t_ns, T_w_c1.copy(), ids.copy(), uv1.copy())
    local_map.keyframes[kf0_id] = kf0
    local_map.keyframes[kf1_id] = kf1
    nan = np.full(len(ids), np.nan)
    msg0 = KeyframeMsg(kf0_id, ref.t_ns, T_w_c0.copy(), ids.copy(), uv0.copy(), nan, ids.copy(), p_w.copy())
    msg1 = KeyframeMsg(
        kf1_id, obs.t_ns, T_w_c1.copy(), ids.copy(), uv1.copy(), nan.copy(), np.zeros(0, np.int64),
        np.zeros((0, 3)),
    )  # fmt: skip
    # the frames between the two keyframes: PnP against the new map on their tracks
    recovered: list[tuple[int, int, int, FloatArray]] = [(ref.seq, ref.t_ns, kf0_id, np.eye(4))]
    T_prev = T_w_c0
    prev_seq = ref.seq
    for seq, t_ns, uv in st.frames[:-1]:
        ok = np.isfinite(uv[sel, 0])
        T, _inl = pnp_uv(ids[ok], uv[sel][ok])
        if T is not None:
            recovered.append((seq, t_ns, kf0_id, se3_inverse(T_w_c0) @ T))
            T_prev, prev_seq = T, seq
    return InitialMap(kf1, msg0, msg1, ids, uv1, desc, tuple(recovered), T_prev, prev_seq)
