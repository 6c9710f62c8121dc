"""Monocular tracking (notes 7.2 PnP, 7.2.1 RANSAC with errata 13, 7.3 triangulation): the
:class:`MonoTracker` state machine, initialising -> tracking -> lost -> re-initialising; the steps it
calls live in ``frontend/tracks.py`` (the track set), ``frontend/initial_map.py`` (the reference frame
and the initial map) and ``frontend/candidates.py`` (candidates checked and triangulated).

Every feature point the tracker follows is a *track*: a landmark track (its landmark is in the map)
or a candidate track (started at a keyframe's feature, no landmark yet). Each frame, pyramidal KLT with
a forward-backward check (``matching.track_klt``) moves all tracks into the new image, starting from the
motion model's prediction (landmarks projected with the predicted pose, candidates at the scene's
median depth), which keeps fast forward motion (KITTI) within the pyramid's reach. The pose is RANSAC
PnP on the landmark tracks; the local map's landmarks that no track follows are then searched by
projection (descriptor, ORB-SLAM's octave-scaled window) and the pose re-estimated with both. A
candidate whose track leaves its epipolar line is dropped. When the tracks fail (blur, occlusion), the
tracker falls back to descriptor matching of the local map around the prediction.

At a keyframe, candidates whose rays in their first keyframe and in this one differ by at least
``MonoConfig.min_parallax_deg`` are triangulated; the landmark is observed by both keyframes and by every
keyframe in between that the track passed (so the backend gets all of its rays: it admits a mono
landmark once two of them differ by >= 1 deg). Then features far from every track start new
candidates.

Initialisation: the reference frame's features are tracked by KLT until the view has enough parallax
and ``initialize_two_view`` (E / H model selection) succeeds; the frames in between are then localised
by PnP against the new map, so none of them is lost. The scale is that of the initialisation (median
scene depth 1); after a loss the tracker re-initialises at the motion model's prediction with the
baseline of the motion model's speed, so the run stays in one world frame at about the same scale.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from slam_service.config import TrackingConfig
from slam_service.frontend.candidates import check_candidates, triangulate_candidates
from slam_service.frontend.initial_map import (
    InitState,
    build_initial_map,
    initial_scale,
    next_attempt,
    strongest_points,
)
from slam_service.frontend.initialization import InitStatus, initialize_two_view
from slam_service.frontend.local_map import KeyframeRecord
from slam_service.frontend.matching import track_klt
from slam_service.frontend.tracker import FrameObservation, Tracker, TrackingResult, scaled_translation
from slam_service.frontend.tracks import Tracks, features_at, free_features, median_depth, predict_pixels
from slam_service.frontend.two_view_scores import median_ray_angle_deg
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_exp, se3_inverse, se3_log
from slam_service.messages import KeyframeMsg, TrackingState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class MonoTrackingError(ValueError):
    """A frame monocular tracking cannot use (the message names the frame and the field)."""


class MonoTracker(Tracker):
    """A :class:`Tracker` for one camera without depth (module docstring)."""

    def __init__(
        self,
        camera: CameraModel,
        config: TrackingConfig | None = None,
        binary: bool = True,
        pixel_sigma: float = 1.0,
    ) -> None:
        super().__init__(camera, config, binary, pixel_sigma)
        self.init_options = self.config.mono.init
        self._desc_dim = 32 if binary else 128
        self._desc_dtype: type = np.uint8 if binary else np.float32
        self._tracks = Tracks.empty(self._desc_dim, self._desc_dtype)
        self._next_uid = 0
        self._init: InitState | None = None
        self._prev_image: NDArray[np.uint8] | None = None
        self._ref_T_w_c = np.eye(4)
        self._reinit_speed: float | None = None  # step length [map units / frame] carried over a loss
        self._anchor: tuple[int, FloatArray, FloatArray] | None = None  # last tracked (seq, T_w_c, velocity)
        self._last_seq = -1
        self._cand_obs: dict[int, tuple[IntArray, FloatArray]] = {}  # kf -> (uid, uv) of its candidates
        self._median_depth = 1.0
        self.init_attempts = 0

    # --- public -------------------------------------------------------------------------------------

    def track(
        self, obs: FrameObservation, prediction: FloatArray | None = None, reinitialise: bool = True
    ) -> TrackingResult:
        """Track one frame by its KLT tracks (initialising a map first); ``prediction``: T_w_c from another
        sensor in place of the constant-velocity model; ``reinitialise=False``: a loss does not restart."""
        if obs.image is None:
            raise MonoTrackingError(
                f"frame {obs.seq}: monocular tracking needs the grey image (FrameObservation.image is None)"
            )
        if obs.image.ndim != 2 or obs.image.dtype != np.uint8:
            raise MonoTrackingError(
                f"frame {obs.seq}: FrameObservation.image must be a (H, W) uint8 grey image, got "
                f"{obs.image.dtype} {obs.image.shape}"
            )
        if self._last_T_w_c is None:
            res = self._try_initialise(obs)
        else:
            res = self._track_frame(obs, prediction)
            if res.state == "lost":
                self._lost_frames += 1
                if self._lost_frames >= self.config.max_lost_frames and reinitialise:
                    self._restart()
            else:
                self._lost_frames = 0
        self._prev_image = obs.image
        return res

    def rescale(self, s: float) -> None:
        """As :meth:`Tracker.rescale`, with the depths and poses a monocular tracker keeps besides."""
        super().rescale(s)
        self._ref_T_w_c = scaled_translation(self._ref_T_w_c, s)
        self._median_depth *= s
        if self._reinit_speed is not None:
            self._reinit_speed *= s
        if self._anchor is not None:
            seq, T, vel = self._anchor
            self._anchor = (seq, scaled_translation(T, s), scaled_translation(vel, s))

    # --- initialisation -------------------------------------------------------------------------------

    def _lost(self, obs: FrameObservation, reason: str) -> TrackingResult:
        return TrackingResult(obs.seq, obs.t_ns, "lost", reason, self._ref_T_w_c.copy(), -1, np.eye(4))

    def _restart(self) -> None:
        """Give up the tracks and re-initialise; the new map starts at the motion model's prediction for
        its reference frame (same world frame) with the baseline of the motion model's speed."""
        assert self._last_T_w_c is not None
        self.losses += 1
        self._anchor = (self._last_seq, self._last_T_w_c.copy(), self._velocity.copy())
        self._reinit_speed = max(float(np.linalg.norm(self._velocity[:3, 3])), 1e-6)
        self._last_T_w_c = None
        self._velocity = np.eye(4)
        self._init = None
        self._tracks = Tracks.empty(self._desc_dim, self._desc_dtype)
        self._cand_obs = {}

    def _try_initialise(self, obs: FrameObservation) -> TrackingResult:
        st, opt, cfg = self._init, self.init_options, self.config
        if st is None or self._prev_image is None:
            return self._new_reference(obs)
        alive = st.follow(self._prev_image, obs.image, cfg.mono)  # type: ignore[arg-type]
        if len(alive) < 2 * opt.min_points or len(st.frames) >= cfg.mono.max_init_frames:
            # the view changed too much for the reference (or never gave parallax): start again here
            return self._new_reference(obs, f"{len(alive)} tracks left of the reference frame")
        st.frames.append((obs.seq, obs.t_ns, st.uv.copy()))
        uv0 = st.ref.features.uv[alive]
        if median_ray_angle_deg(uv0, st.uv[alive], self.camera) < opt.min_median_parallax_deg:
            return self._lost(obs, "initialising: waiting for parallax")
        if len(st.frames) < st.next_attempt:
            return self._lost(obs, "initialising: waiting for parallax")
        self.init_attempts += 1
        init = initialize_two_view(uv0, st.uv[alive], self.camera, opt, seed=cfg.seed)
        if not init.success or init.T_c1_c0 is None:
            p = init.median_parallax_deg
            if init.status == InitStatus.LOW_PARALLAX and p > 0.0:
                st.next_attempt = next_attempt(len(st.frames), p, opt.min_median_parallax_deg)
            return self._lost(obs, f"initialising: {init.reason}")
        sel, points = strongest_points(alive[init.indices], init.points, cfg.mono.init_max_points)
        return self._create_initial_map(obs, sel, points, init.T_c1_c0)

    def _new_reference(self, obs: FrameObservation, why: str = "") -> TrackingResult:
        if len(obs.features) < self.init_options.min_points:
            self._init = None
            return self._lost(obs, f"initialising: {len(obs.features)} features, too few for a reference")
        if self._anchor is not None:
            # after a loss: where the motion model puts this frame, from the last tracked one
            seq, T, v = self._anchor
            self._ref_T_w_c = T @ np.linalg.matrix_power(v, max(obs.seq - seq, 0))
        # every feature is tracked until the two-view initialisation (``init_max_points`` bounds the map)
        self._init = InitState(obs, obs.features.uv.copy())
        return self._lost(obs, "initialising: reference frame" + (f" ({why})" if why else ""))

    def _create_initial_map(
        self, obs: FrameObservation, sel: IntArray, points_c0: FloatArray, T_c1_c0: FloatArray
    ) -> TrackingResult:
        """Keyframes 0 (the reference) and 1 (this frame), the landmarks of ``sel`` (reference features),
        the frames in between localised by PnP, and the tracks that go on from here."""
        st = self._init
        assert st is not None
        s = initial_scale(self._reinit_speed, max(obs.seq - st.ref.seq, 1), T_c1_c0)
        first = self._ref_inliers == 0 and not self.map.keyframes
        self.segments += 1 if first else 0
        kf0_id = self._next_kf
        self._next_kf += 2
        m = build_initial_map(
            self.map, st, obs, sel, points_c0, T_c1_c0, self._ref_T_w_c, s, kf0_id,
            self.config.mono.descriptor_radius_px, self._pnp_uv,
        )  # fmt: skip
        ids, T_w_c1 = m.ids, m.kf1.T_w_c
        # the motion model: the last localised frame to this one
        self._velocity = self._step(se3_inverse(m.T_w_last) @ T_w_c1, obs.seq - m.last_seq)
        # tracks: the landmarks, then candidates at this frame's free features. The reference's other tracks
        # are not kept: triangulated later, they would tie hundreds more landmarks to keyframe 0, each a
        # variable of every backend update while keyframe 0 is in the window (``init_max_points`` bounds
        # the initial map for the same reason)
        self._tracks = Tracks.empty(self._desc_dim, self._desc_dtype)
        self._add_tracks(m.uv1, ids, np.full(len(ids), -1), m.uv1, m.desc)
        self._cand_obs = {}
        self._seed_tracks(obs, m.kf1.kf_id)
        self._last_kf = m.kf1
        self._keyframe_msg = m.msg1
        self._ref_inliers = len(ids)
        self._frames_since_kf = 0
        self._last_T_w_c = T_w_c1
        self._last_seq = obs.seq
        self._anchor = None
        self._last_T_kf_c = np.eye(4)
        self._last_matched_ids = ids
        self._lost_frames = 0
        self._init = None
        self._update_median_depth(T_w_c1)
        res = TrackingResult(
            obs.seq, obs.t_ns, "ok", f"initialised ({len(ids)} points)", T_w_c1, m.kf1.kf_id, np.eye(4),
            num_matches=len(ids), num_inliers=len(ids), keyframe=m.msg1, new_segment=first,
        )  # fmt: skip
        res.earlier_keyframes = (m.msg0,)
        res.recovered_frames = m.recovered
        return res

    @staticmethod
    def _step(T_a_b: FloatArray, frames: int) -> FloatArray:
        """The constant-velocity model's per-frame motion of a motion T_a_b over ``frames`` frames: the
        SE(3) root exp(log(T_a_b) / frames), so that ``frames`` steps compose to T_a_b."""
        if frames <= 1:
            return T_a_b.copy()
        return se3_exp(se3_log(T_a_b, tol=1e-6) / frames)

    # --- tracks -----------------------------------------------------------------------------------------

    def _add_tracks(self, uv: FloatArray, lm: NDArray, kf0: NDArray, uv0: FloatArray, desc: NDArray) -> None:
        self._tracks = self._tracks.append(uv, lm, kf0, uv0, desc, self._next_uid)
        self._next_uid += len(uv)

    def _seed_tracks(self, obs: FrameObservation, kf_id: int) -> None:
        """New candidates at the features of keyframe ``kf_id`` that are far from every track, until there
        are as many tracks as features (``max_tracks`` at most)."""
        feats = obs.features
        cap = self.config.mono.max_tracks or len(feats)
        room = min(cap, len(feats)) - len(self._tracks)
        if room <= 0 or len(feats) == 0:
            return
        sel = free_features(feats, self._tracks, self.config.mono.track_spacing_px, room)
        n = len(sel)
        self._add_tracks(
            feats.uv[sel], np.full(n, -1), np.full(n, kf_id), feats.uv[sel], feats.descriptors[sel]
        )
        cand = self._tracks.lm < 0
        self._cand_obs[kf_id] = (self._tracks.uid[cand], self._tracks.uv[cand])

    def _update_median_depth(self, T_w_c: FloatArray) -> None:
        d = median_depth(self.map.p_w[self._tracks.lm[self._tracks.lm >= 0]], T_w_c)
        if d is not None:
            self._median_depth = d

    # --- tracking ---------------------------------------------------------------------------------------

    def _track_frame(self, obs: FrameObservation, prediction: FloatArray | None = None) -> TrackingResult:
        cfg = self.config
        assert self._last_T_w_c is not None and self._prev_image is not None and obs.image is not None
        gap = max(obs.seq - self._last_seq, 1)  # frames since the last tracked one
        # the tracks are at their pixels in the previous image (also when that frame was lost)
        prev = self._last_T_w_c @ np.linalg.matrix_power(self._velocity, gap - 1)
        pred = prev @ self._velocity if prediction is None else prediction
        tr = self._tracks
        uv, ok = track_klt(
            self._prev_image,
            obs.image,
            tr.uv,
            predict_pixels(tr, self.map.p_w, self.camera, self._median_depth, prev, pred),
            window=cfg.mono.klt_window_px,
            levels=cfg.mono.klt_levels,
            fb_threshold=cfg.mono.klt_fb_threshold_px,
        )
        tr = tr.take(ok)
        tr.uv = uv[ok]
        # tracks of landmarks the backend or the culling removed are dropped
        tr = tr.take(~((tr.lm >= 0) & ~self.map.alive[np.maximum(tr.lm, 0)]))
        lm_rows = np.flatnonzero(tr.lm >= 0)
        n_klt = len(lm_rows)
        self.map.times_visible[tr.lm[lm_rows]] += 1
        T, inl = self._pnp_uv(tr.lm[lm_rows], tr.uv[lm_rows])
        tree = cKDTree(obs.features.uv) if len(obs.features) else None
        reason = "tracked"
        if T is None or inl.sum() < cfg.min_inliers_weak:
            T, tr = self._relocate_by_search(obs, pred, tr, tree)
            reason = "tracked by descriptor search (tracks lost)"
            if T is None:
                self._tracks = tr
                return TrackingResult(
                    obs.seq, obs.t_ns, "lost", f"PnP failed: {int(inl.sum())} inliers of {n_klt} tracks",
                    pred, -1, np.eye(4), num_matches=n_klt, num_inliers=int(inl.sum()),
                )  # fmt: skip
        else:
            keep = np.ones(len(tr), bool)
            keep[lm_rows[~inl]] = False
            tr = tr.take(keep)
        T, tr = self._search_local_map(obs, T, tr, tree)
        tr = check_candidates(tr, T, self.map.keyframes, self.camera, cfg.pnp_threshold_px)
        self._tracks = tr
        return self._tracked(obs, T, reason, n_klt, tree)

    def _relocate_by_search(
        self, obs: FrameObservation, pred: FloatArray, tr: Tracks, tree: cKDTree | None
    ) -> tuple[FloatArray | None, Tracks]:
        """The tracks failed: match the local map by descriptor around the prediction (the tracker's
        windowed search, then a wider one); the landmark tracks restart from the matches."""
        cfg = self.config
        local = self._local_landmarks()
        ids, feat = self._match_by_projection(obs, pred, local, cfg.search_radius_px, tree=tree)
        if len(ids) < 2 * cfg.min_inliers_weak:
            ids, feat = self._match_by_projection(obs, pred, local, cfg.search_radius_wide_px, tree=tree)
        T, inl = self._pnp(obs, ids, feat)
        cand = tr.take(np.flatnonzero(tr.lm < 0))
        if T is None or inl.sum() < cfg.min_inliers_weak:
            return None, cand
        ids, feat = ids[inl], feat[inl]
        self._tracks = cand
        n = len(ids)
        self._add_tracks(
            obs.features.uv[feat], ids, np.full(n, -1), obs.features.uv[feat], obs.features.descriptors[feat]
        )
        return T, self._tracks

    def _search_local_map(
        self, obs: FrameObservation, T: FloatArray, tr: Tracks, tree: cKDTree | None
    ) -> tuple[FloatArray, Tracks]:
        """Landmarks of the local map that no track follows, searched by projection with the pose ``T``;
        the pose is re-estimated with them and the matches become landmark tracks."""
        cfg = self.config
        feats = obs.features
        if tree is None:
            return T, tr
        kf_ids = sorted(self.map.keyframes)[-cfg.local_keyframes :]
        tracked = tr.lm[tr.lm >= 0]
        untracked = np.setdiff1d(self.map.local_ids(kf_ids), tracked)
        if len(untracked) == 0:
            return T, tr
        exclude = np.zeros(len(feats), bool)
        if len(tr):
            d, _ = cKDTree(tr.uv).query(feats.uv, distance_upper_bound=cfg.mono.track_exclusion_px)
            exclude = np.isfinite(d)
        ids, feat = self._match_by_projection(
            obs, T, untracked, cfg.refine_radius_px, octave_factor=cfg.mono.octave_factor, exclude=exclude,
            tree=tree,
        )  # fmt: skip
        if len(ids) == 0:
            return T, tr
        lm_rows = np.flatnonzero(tr.lm >= 0)
        if len(ids) < cfg.mono.reestimate_fraction * len(lm_rows):
            # a few more points barely move a pose from many: keep T, take the matches it explains
            T_c_w = se3_inverse(T)
            proj, valid = self.camera.project(self.map.p_w[ids] @ T_c_w[:3, :3].T + T_c_w[:3, 3])
            good = valid & (np.linalg.norm(proj - feats.uv[feat], axis=1) < cfg.pnp_threshold_px)
            ids, feat = ids[good], feat[good]
            n = len(ids)
            self._tracks = tr
            self._add_tracks(feats.uv[feat], ids, np.full(n, -1), feats.uv[feat], feats.descriptors[feat])
            return T, self._tracks
        all_ids = np.concatenate([tr.lm[lm_rows], ids])
        all_uv = np.concatenate([tr.uv[lm_rows], feats.uv[feat]])
        T2, inl = self._pnp_uv(all_ids, all_uv)
        if T2 is None or inl.sum() < len(lm_rows):
            return T, tr
        keep = np.ones(len(tr), bool)
        keep[lm_rows[~inl[: len(lm_rows)]]] = False
        new_ok = inl[len(lm_rows) :]
        self._tracks = tr.take(keep)
        ids, feat = ids[new_ok], feat[new_ok]
        n = len(ids)
        self._add_tracks(feats.uv[feat], ids, np.full(n, -1), feats.uv[feat], feats.descriptors[feat])
        return T2, self._tracks

    def _tracked(
        self, obs: FrameObservation, T: FloatArray, reason: str, n_matches: int, tree: cKDTree | None
    ) -> TrackingResult:
        cfg = self.config
        tr = self._tracks
        ids = tr.lm[tr.lm >= 0]
        n_in = len(ids)
        self.map.times_found[ids] += 1
        self.map.last_seen[ids] = obs.seq
        self._last_matched_ids = ids
        state: TrackingState = "ok" if n_in >= cfg.min_inliers_ok else "weak"
        assert self._last_T_w_c is not None
        self._velocity = self._step(se3_inverse(self._last_T_w_c) @ T, max(obs.seq - self._last_seq, 1))
        self._last_T_w_c = T
        self._last_seq = obs.seq
        self._frames_since_kf += 1
        self._update_median_depth(T)
        res = TrackingResult(
            obs.seq,
            obs.t_ns,
            state,
            reason,
            T,
            -1,
            np.eye(4),
            num_matches=n_matches,
            num_inliers=n_in,
            covariance=self._covariance(self.map.p_w[ids], tr.uv[tr.lm >= 0], T),  # at the map's scale
        )
        if self._need_keyframe(obs, n_in, state):
            kf = self._make_mono_keyframe(obs, T, tree)
            res.keyframe = self._keyframe_msg
            res.ref_kf_id = kf.kf_id
            self._last_T_kf_c = np.eye(4)
        else:
            assert self._last_kf is not None
            res.ref_kf_id = self._last_kf.kf_id
            self._last_T_kf_c = se3_inverse(self._last_kf.T_w_c) @ T
        res.T_kf_c = self._last_T_kf_c
        return res

    # --- keyframes ----------------------------------------------------------------------------------------

    def _make_mono_keyframe(
        self, obs: FrameObservation, T_w_c: FloatArray, tree: cKDTree | None
    ) -> KeyframeRecord:
        """A keyframe observing the tracked landmarks; candidates with enough parallax become landmarks;
        new candidates start at the free features."""
        feats = obs.features
        kf_id = self._next_kf
        self._next_kf += 1
        tr = self._tracks
        rows = np.flatnonzero(tr.lm >= 0)
        ids, uv = tr.lm[rows], tr.uv[rows]
        # matched landmarks take this view's descriptor (the most recent appearance matches best next)
        near = features_at(feats, uv, self.config.mono.descriptor_radius_px, tree)
        self.map.descriptors[ids[near >= 0]] = feats.descriptors[near[near >= 0]]
        self.map.num_obs[ids] += 1
        kf = KeyframeRecord(kf_id, obs.seq, obs.t_ns, T_w_c.copy(), ids.copy(), uv.copy())
        self.map.keyframes[kf_id] = kf
        cfg = self.config
        self._tracks, new = triangulate_candidates(
            tr, kf, self.map, self.camera, self._cand_obs, feats, tree, frame_seq=obs.seq,
            min_parallax_deg=cfg.mono.min_parallax_deg, max_error_px=cfg.pnp_threshold_px,
            descriptor_radius_px=cfg.mono.descriptor_radius_px,
        )  # fmt: skip
        kf.landmark_ids = np.concatenate([kf.landmark_ids, new.ids])
        kf.uv = np.concatenate([kf.uv, new.uv])
        self._seed_tracks(obs, kf_id)
        # candidate observations are only needed for the keyframes a new landmark can still be seen from
        for k in [
            k
            for k in self._cand_obs
            if k not in set(sorted(self._cand_obs)[-2 * self.config.local_keyframes :])
        ]:
            del self._cand_obs[k]
        self._cull()
        self._last_kf = kf
        self._frames_since_kf = 0
        self._ref_inliers = len(kf.landmark_ids)
        n = len(kf.landmark_ids)
        self._keyframe_msg = KeyframeMsg(
            kf_id=kf_id,
            t_ns=obs.t_ns,
            T_w_c=T_w_c.copy(),
            landmark_ids=kf.landmark_ids.copy(),
            uv=kf.uv.copy(),
            u_right=np.full(n, np.nan),
            new_landmark_ids=new.ids,
            new_landmark_p_w=new.p_w,
            earlier_observations=new.earlier,
        )
        return kf
