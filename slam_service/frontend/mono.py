"""Monocular tracking: two-view initialisation, then the tracker's frame-to-local-map loop, with new
landmarks triangulated between each new keyframe and the previous one (notes 7.3: the rays of two views;
DLT + refinement in ``geometry/triangulation.py``, each point checked for parallax, cheirality and
reprojection error).

The scale is that of the initialisation (median scene depth 1); after a loss the tracker re-initialises
at the motion model's prediction with the scale carried over, so the run stays in one world frame.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from slam_service.config import TrackingConfig
from slam_service.frontend.initialization import InitOptions, initialize_two_view, median_ray_angle_deg
from slam_service.frontend.local_map import KeyframeRecord
from slam_service.frontend.matching import match_descriptors
from slam_service.frontend.tracker import FrameObservation, Tracker, TrackingResult
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse
from slam_service.geometry.triangulation import triangulate
from slam_service.messages import KeyframeMsg

FloatArray = NDArray[np.float64]


def _skew(t: FloatArray) -> FloatArray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


class MonoTracker(Tracker):
    """A :class:`Tracker` for one camera without depth."""

    def __init__(
        self,
        camera: CameraModel,
        config: TrackingConfig | None = None,
        binary: bool = True,
        init_options: InitOptions | None = None,
    ) -> None:
        super().__init__(camera, config, binary)
        self.init_options = init_options or InitOptions(seed=self.config.seed)
        self._ref: FrameObservation | None = None
        self._ref_T_w_c = np.eye(4)
        self._scale = 1.0  # metric size of the next initialisation's baseline (1 = the first one's)
        self.init_attempts = 0

    # --- initialisation -------------------------------------------------------------------------------

    def track(self, obs: FrameObservation) -> TrackingResult:
        if self._last_T_w_c is None:
            return self._try_initialise(obs)
        pred = self._last_T_w_c @ self._velocity
        res = self._track_local_map(obs, pred)
        if res.state != "lost":
            self._lost_frames = 0
            return res
        self._lost_frames += 1
        if self._lost_frames >= self.config.max_lost_frames:
            # restart from the prediction, keeping the world frame and the speed of the motion model
            self.losses += 1
            self._ref = None
            self._ref_T_w_c = pred
            self._scale = max(float(np.linalg.norm(self._velocity[:3, 3])), 1e-3)
            self._last_T_w_c = None
            self._velocity = np.eye(4)
        return res

    def _lost(self, obs: FrameObservation, reason: str) -> TrackingResult:
        return TrackingResult(obs.seq, obs.t_ns, "lost", reason, self._ref_T_w_c.copy(), -1, np.eye(4))

    def _try_initialise(self, obs: FrameObservation) -> TrackingResult:
        ref = self._ref
        if ref is None or len(ref.features) < self.init_options.min_points:
            self._ref = obs
            return self._lost(obs, "initialising: reference frame")
        m = match_descriptors(ref.features.descriptors, obs.features.descriptors, ratio=0.8, mutual=True)
        uv0, uv1 = ref.features.uv[m.query], obs.features.uv[m.train]
        if len(m) < 2 * self.init_options.min_points:
            # the view changed too much for the reference: start again from this frame
            self._ref = obs
            return self._lost(obs, f"initialising: {len(m)} matches with the reference frame")
        if median_ray_angle_deg(uv0, uv1, self.camera) < self.init_options.min_median_parallax_deg:
            return self._lost(obs, "initialising: waiting for parallax")
        self.init_attempts += 1
        init = initialize_two_view(uv0, uv1, self.camera, self.init_options)
        if not init.success or init.T_c1_c0 is None:
            return self._lost(obs, f"initialising: {init.reason}")
        return self._create_initial_map(
            ref, obs, m.query[init.indices], m.train[init.indices], init.points, init.T_c1_c0
        )

    def _create_initial_map(
        self,
        ref: FrameObservation,
        obs: FrameObservation,
        f0: NDArray[np.int64],
        f1: NDArray[np.int64],
        points_c0: FloatArray,
        T_c1_c0: FloatArray,
    ) -> TrackingResult:
        s = self._scale  # 1 at the start; the motion model's step after a loss
        T_c1_c0 = T_c1_c0.copy()
        T_c1_c0[:3, 3] *= s
        T_w_c0 = self._ref_T_w_c
        T_w_c1 = T_w_c0 @ se3_inverse(T_c1_c0)
        p_w = (points_c0 * s) @ T_w_c0[:3, :3].T + T_w_c0[:3, 3]
        first = self._ref_inliers == 0 and not self.map.keyframes
        self.segments += 1 if first else 0
        # keyframe 0: the reference frame, creating the landmarks
        kf0_id = self._next_kf
        self._next_kf += 1
        ids = self.map.add_landmarks(p_w, ref.features.descriptors[f0], kf0_id, ref.seq, None)
        kf0 = KeyframeRecord(kf0_id, ref.seq, ref.t_ns, T_w_c0.copy(), ids, ref.features.uv[f0].copy())
        self._set_free(kf0, ref, f0)
        self.map.keyframes[kf0_id] = kf0
        msg0 = self._msg(kf0, ref.features.uv[f0], ids, ids, p_w)
        # keyframe 1: the current frame, observing them
        self.map.descriptors[ids] = obs.features.descriptors[f1]
        self.map.num_obs[ids] += 1
        kf1_id = self._next_kf
        self._next_kf += 1
        kf1 = KeyframeRecord(kf1_id, obs.seq, obs.t_ns, T_w_c1.copy(), ids.copy(), obs.features.uv[f1].copy())
        self._set_free(kf1, obs, f1)
        self.map.keyframes[kf1_id] = kf1
        msg1 = self._msg(kf1, obs.features.uv[f1], ids, np.zeros(0, np.int64), np.zeros((0, 3)))
        self._last_kf = kf1
        self._keyframe_msg = msg1
        self._ref_inliers = len(ids)
        self._frames_since_kf = 0
        self._last_T_w_c = T_w_c1
        self._last_T_kf_c = np.eye(4)
        self._last_matched_ids = ids
        # the motion model starts with the initialisation's motion spread over the frames between them
        frames = max(obs.seq - ref.seq, 1)
        self._velocity = np.eye(4)
        self._velocity[:3, 3] = (se3_inverse(T_w_c0) @ T_w_c1)[:3, 3] / frames
        res = TrackingResult(
            obs.seq,
            obs.t_ns,
            "ok",
            f"initialised ({len(ids)} points)",
            T_w_c1,
            kf1_id,
            np.eye(4),
            num_matches=len(ids),
            num_inliers=len(ids),
            keyframe=msg1,
            new_segment=first,
        )
        res.earlier_keyframes = (msg0,)
        res.recovered_frames = ((ref.seq, ref.t_ns, kf0_id, np.eye(4)),)
        return res

    @staticmethod
    def _msg(
        kf: KeyframeRecord,
        uv: FloatArray,
        ids: NDArray[np.int64],
        new_ids: NDArray[np.int64],
        new_p_w: FloatArray,
    ) -> KeyframeMsg:
        return KeyframeMsg(
            kf_id=kf.kf_id,
            t_ns=kf.t_ns,
            T_w_c=kf.T_w_c.copy(),
            landmark_ids=ids.copy(),
            uv=uv.copy(),
            u_right=np.full(len(ids), np.nan),
            new_landmark_ids=new_ids.copy(),
            new_landmark_p_w=new_p_w.copy(),
        )

    @staticmethod
    def _set_free(kf: KeyframeRecord, obs: FrameObservation, used: NDArray[np.int64]) -> None:
        free = np.ones(len(obs.features), bool)
        free[used] = False
        kf.free_uv = obs.features.uv[free].copy()
        kf.free_descriptors = obs.features.descriptors[free].copy()

    # --- new landmarks at keyframes -------------------------------------------------------------------

    def _make_keyframe(
        self,
        obs: FrameObservation,
        T_w_c: FloatArray,
        matched_feat: NDArray[np.int64],
        matched_ids: NDArray[np.int64],
        new_feat: NDArray[np.int64],
    ) -> KeyframeRecord:
        prev = self._last_kf
        kf = super()._make_keyframe(obs, T_w_c, matched_feat, matched_ids, new_feat)
        used = np.zeros(len(obs.features), bool)
        used[matched_feat] = True
        if prev is not None and prev.free_descriptors is not None and len(prev.free_uv):
            self._triangulate_with(prev, kf, obs, used)
        free = np.flatnonzero(~used)
        kf.free_uv = obs.features.uv[free].copy()
        kf.free_descriptors = obs.features.descriptors[free].copy()
        return kf

    def _triangulate_with(
        self, prev: KeyframeRecord, kf: KeyframeRecord, obs: FrameObservation, used: NDArray[np.bool_]
    ) -> None:
        """Match the unmatched features of ``kf`` with those of ``prev`` under the epipolar constraint and
        triangulate them into new landmarks; updates kf, the map and the pending keyframe message."""
        cur = np.flatnonzero(~used)
        if len(cur) == 0:
            return
        assert prev.free_descriptors is not None
        m = match_descriptors(prev.free_descriptors, obs.features.descriptors[cur], ratio=0.8, mutual=True)
        if len(m) == 0:
            return
        uv0 = prev.free_uv[m.query]
        fi = cur[m.train]
        uv1 = obs.features.uv[fi]
        T_c0_w = se3_inverse(prev.T_w_c)
        T_c1_w = se3_inverse(kf.T_w_c)
        # epipolar gate on normalised rays: |x1^T E x0| / |E x0|_xy below ~ 2 px
        T_c1_c0 = T_c1_w @ prev.T_w_c
        t = T_c1_c0[:3, 3]
        if np.linalg.norm(t) < 1e-9:
            return
        E = _skew(t / np.linalg.norm(t)) @ T_c1_c0[:3, :3]
        r0, ok0 = self.camera.unproject(uv0)
        r1, ok1 = self.camera.unproject(uv1)
        x0 = r0 / r0[:, 2:3]
        x1 = r1 / r1[:, 2:3]
        l1 = x0 @ E.T
        d = np.abs(np.sum(l1 * x1, axis=1)) / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
        gate = ok0 & ok1 & (d * self.camera.fu < 2.0 * self.config.pnp_threshold_px)
        if not gate.any():
            return
        uv0, uv1, fi = uv0[gate], uv1[gate], fi[gate]
        q = m.query[gate]
        tri = triangulate(
            self.camera,
            np.stack([T_c0_w, T_c1_w]),
            np.stack([uv0, uv1], axis=1),
            min_parallax_rad=math.radians(1.0),
            max_reprojection_error_px=self.config.pnp_threshold_px,
        )
        ok = tri.ok
        if not ok.any():
            return
        p_w = tri.points[ok]
        fi, uv0, uv1, q = fi[ok], uv0[ok], uv1[ok], q[ok]
        new_ids = self.map.add_landmarks(p_w, obs.features.descriptors[fi], kf.kf_id, obs.seq, None)
        self.map.num_obs[new_ids] = 2
        used[fi] = True
        kf.landmark_ids = np.concatenate([kf.landmark_ids, new_ids])
        kf.uv = np.concatenate([kf.uv, uv1])
        # prev observes them too (the backend gets that observation with the new keyframe)
        prev.landmark_ids = np.concatenate([prev.landmark_ids, new_ids])
        prev.uv = np.concatenate([prev.uv, uv0])
        keep = np.ones(len(prev.free_uv), bool)
        keep[q] = False
        prev.free_uv = prev.free_uv[keep]
        prev.free_descriptors = prev.free_descriptors[keep]
        msg = self._keyframe_msg
        assert msg is not None
        self._keyframe_msg = dataclasses.replace(
            msg,
            landmark_ids=np.concatenate([msg.landmark_ids, new_ids]),
            uv=np.concatenate([msg.uv, uv1]),
            u_right=np.concatenate([msg.u_right, np.full(len(new_ids), np.nan)]),
            new_landmark_ids=np.concatenate([msg.new_landmark_ids, new_ids]),
            new_landmark_p_w=np.concatenate([msg.new_landmark_p_w, p_w]),
            earlier_observations=(
                *msg.earlier_observations,
                (prev.kf_id, new_ids, uv0, np.full(len(new_ids), np.nan)),
            ),
        )
