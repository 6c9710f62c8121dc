"""Monocular tracking: KLT feature tracks from frame to frame, two-view
initialisation, RANSAC PnP against the tracked landmarks, and new landmarks triangulated from tracks
once their rays differ enough (notes 7.2 PnP, 7.2.1 RANSAC with errata 13, 7.3 triangulation: DLT +
refinement in ``geometry/triangulation.py``, each point checked for parallax, cheirality and
reprojection error).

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

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from slam_service.config import TrackingConfig
from slam_service.frontend.initialization import (
    InitStatus,
    initialize_two_view,
    median_ray_angle_deg,
)
from slam_service.frontend.local_map import KeyframeRecord
from slam_service.frontend.matching import track_klt
from slam_service.frontend.tracker import FrameObservation, Tracker, TrackingResult
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_exp, se3_inverse, se3_log
from slam_service.geometry.triangulation import TriangulationStatus, triangulate
from slam_service.messages import KeyframeMsg, TrackingState

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


class MonoTrackingError(ValueError):
    """A frame monocular tracking cannot use (the message names the frame and the field)."""


@dataclass
class _Tracks:
    """Points followed from frame to frame (one row each): pixel in the last frame, landmark id (-1 for a
    candidate), and for candidates the keyframe they started at, their pixel there and descriptor."""

    uv: FloatArray
    lm: IntArray
    kf0: IntArray
    uv0: FloatArray
    desc: NDArray
    uid: IntArray

    @staticmethod
    def empty(dim: int, dtype: type) -> _Tracks:
        z = np.zeros(0, np.int64)
        return _Tracks(np.zeros((0, 2)), z, z.copy(), np.zeros((0, 2)), np.zeros((0, dim), dtype), z.copy())

    def __len__(self) -> int:
        return int(self.lm.shape[0])

    def take(self, idx: NDArray) -> _Tracks:
        return _Tracks(
            self.uv[idx], self.lm[idx], self.kf0[idx], self.uv0[idx], self.desc[idx], self.uid[idx]
        )

    def concat(self, other: _Tracks) -> _Tracks:
        return _Tracks(
            np.concatenate([self.uv, other.uv]),
            np.concatenate([self.lm, other.lm]),
            np.concatenate([self.kf0, other.kf0]),
            np.concatenate([self.uv0, other.uv0]),
            np.concatenate([self.desc, other.desc]),
            np.concatenate([self.uid, other.uid]),
        )


@dataclass
class _InitState:
    """The reference frame of an initialisation and its features' KLT tracks since then."""

    ref: FrameObservation
    uv: FloatArray  # (N, 2) in the last frame, NaN once lost
    frames: list[tuple[int, int, FloatArray]] = field(default_factory=list)  # (seq, t_ns, uv) after ref
    next_attempt: int = 1  # frames after ref before the next two-view attempt


def _skew(t: FloatArray) -> FloatArray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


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
        self._tracks = _Tracks.empty(self._desc_dim, self._desc_dtype)
        self._next_uid = 0
        self._init: _InitState | None = None
        self._prev_image: NDArray[np.uint8] | None = None
        self._ref_T_w_c = np.eye(4)
        self._reinit_speed: float | None = None  # step length [map units / frame] carried over a loss
        self._anchor: tuple[int, FloatArray, FloatArray] | None = None  # last tracked (seq, T_w_c, velocity)
        self._last_seq = -1
        self._cand_obs: dict[int, tuple[IntArray, FloatArray]] = {}  # kf -> (uid, uv) of its candidates
        self._median_depth = 1.0
        self.init_attempts = 0

    # --- public -------------------------------------------------------------------------------------

    def track(self, obs: FrameObservation) -> TrackingResult:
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
            res = self._track_frame(obs)
            if res.state == "lost":
                self._lost_frames += 1
                if self._lost_frames >= self.config.max_lost_frames:
                    self._restart()
            else:
                self._lost_frames = 0
        self._prev_image = obs.image
        return res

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
        self._tracks = _Tracks.empty(self._desc_dim, self._desc_dtype)
        self._cand_obs = {}

    def _try_initialise(self, obs: FrameObservation) -> TrackingResult:
        st, opt, cfg = self._init, self.init_options, self.config
        if st is None or self._prev_image is None:
            return self._new_reference(obs)
        alive = np.flatnonzero(np.isfinite(st.uv[:, 0]))
        uv1, ok = track_klt(
            self._prev_image,
            obs.image,  # type: ignore[arg-type]
            st.uv[alive],
            window=cfg.mono.klt_window_px,
            levels=cfg.mono.klt_levels,
            fb_threshold=cfg.mono.klt_fb_threshold_px,
        )
        st.uv[:] = np.nan
        st.uv[alive[ok]] = uv1[ok]
        alive = alive[ok]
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
                # parallax grows about linearly with the baseline: try again when it should be enough
                # (a two-view attempt costs far more than tracking a frame)
                st.next_attempt = math.ceil(
                    len(st.frames) * min(max(opt.min_median_parallax_deg / p, 1.1), 2.0)
                )
            return self._lost(obs, f"initialising: {init.reason}")
        sel, points = alive[init.indices], init.points
        cap = cfg.mono.init_max_points
        if cap and len(sel) > cap:
            # the lowest feature indices: the strongest of each image cell, so the kept points stay spread
            keep = np.sort(np.argsort(sel, kind="stable")[:cap])
            sel, points = sel[keep], points[keep]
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
        self._init = _InitState(obs, obs.features.uv.copy())
        return self._lost(obs, "initialising: reference frame" + (f" ({why})" if why else ""))

    def _create_initial_map(
        self, obs: FrameObservation, sel: IntArray, points_c0: FloatArray, T_c1_c0: FloatArray
    ) -> TrackingResult:
        """Keyframes 0 (the reference) and 1 (this frame), the landmarks of ``sel`` (reference features),
        the frames in between localised by PnP, and the tracks that go on from here."""
        st = self._init
        assert st is not None
        ref = st.ref
        frames = max(obs.seq - ref.seq, 1)
        s = 1.0  # the first map keeps the initialiser's scale (median depth 1)
        if self._reinit_speed is not None:
            # after a loss: the baseline the motion model's speed gives, so the scale stays about the same
            s = self._reinit_speed * frames / max(float(np.linalg.norm(T_c1_c0[:3, 3])), 1e-12)
        T_c1_c0 = T_c1_c0.copy()
        T_c1_c0[:3, 3] *= s
        T_w_c0 = self._ref_T_w_c
        T_w_c1 = T_w_c0 @ se3_inverse(T_c1_c0)
        p_w = (points_c0 * s) @ T_w_c0[:3, :3].T + T_w_c0[:3, 3]
        first = self._ref_inliers == 0 and not self.map.keyframes
        self.segments += 1 if first else 0
        uv0, uv1 = ref.features.uv[sel], st.uv[sel]
        # landmarks take the descriptor of this frame's feature at their track (the latest appearance)
        desc = ref.features.descriptors[sel].copy()
        near = self._features_at(obs, uv1)
        desc[near >= 0] = obs.features.descriptors[near[near >= 0]]
        kf0_id = self._next_kf
        kf1_id = kf0_id + 1
        self._next_kf += 2
        ids = self.map.add_landmarks(p_w, desc, kf0_id, ref.seq, None)
        self.map.num_obs[ids] = 2
        kf0 = KeyframeRecord(kf0_id, ref.seq, ref.t_ns, T_w_c0.copy(), ids.copy(), uv0.copy())
        kf1 = KeyframeRecord(kf1_id, obs.seq, obs.t_ns, T_w_c1.copy(), ids.copy(), uv1.copy())
        self.map.keyframes[kf0_id] = kf0
        self.map.keyframes[kf1_id] = kf1
        nan = np.full(len(ids), np.nan)
        msg0 = KeyframeMsg(
            kf0_id, ref.t_ns, T_w_c0.copy(), ids.copy(), uv0.copy(), nan, ids.copy(), p_w.copy()
        )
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
            T, _inl = self._pnp_uv(ids[ok], uv[sel][ok])
            if T is not None:
                recovered.append((seq, t_ns, kf0_id, se3_inverse(T_w_c0) @ T))
                T_prev, prev_seq = T, seq
        # the motion model: the last localised frame to this one
        self._velocity = self._step(se3_inverse(T_prev) @ T_w_c1, obs.seq - prev_seq)
        # tracks: the landmarks, then candidates at this frame's free features. The reference's other tracks
        # are not kept: triangulated later, they would tie hundreds more landmarks to keyframe 0, each a
        # variable of every backend update while keyframe 0 is in the window (``init_max_points`` bounds
        # the initial map for the same reason)
        self._tracks = _Tracks.empty(self._desc_dim, self._desc_dtype)
        self._add_tracks(uv1, ids, np.full(len(ids), -1), uv1, desc)
        self._cand_obs = {}
        self._seed_tracks(obs, kf1_id)
        self._last_kf = kf1
        self._keyframe_msg = msg1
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
            obs.seq, obs.t_ns, "ok", f"initialised ({len(ids)} points)", T_w_c1, kf1_id, np.eye(4),
            num_matches=len(ids), num_inliers=len(ids), keyframe=msg1, new_segment=first,
        )  # fmt: skip
        res.earlier_keyframes = (msg0,)
        res.recovered_frames = tuple(recovered)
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
        n = len(uv)
        uid = np.arange(self._next_uid, self._next_uid + n, dtype=np.int64)
        self._next_uid += n
        new = _Tracks(
            np.asarray(uv, np.float64).reshape(-1, 2), np.asarray(lm, np.int64), np.asarray(kf0, np.int64),
            np.asarray(uv0, np.float64).reshape(-1, 2), np.asarray(desc), uid,
        )  # fmt: skip
        self._tracks = self._tracks.concat(new)

    def _features_at(self, obs: FrameObservation, uv: FloatArray, tree: cKDTree | None = None) -> IntArray:
        """Index of the detected feature within ``descriptor_radius_px`` of each pixel, -1 where none."""
        if len(uv) == 0 or len(obs.features) == 0:
            return np.full(len(uv), -1, np.int64)
        d, i = (tree or cKDTree(obs.features.uv)).query(
            uv, distance_upper_bound=self.config.mono.descriptor_radius_px
        )
        return np.where(np.isfinite(d), i, -1).astype(np.int64)

    def _seed_tracks(self, obs: FrameObservation, kf_id: int) -> None:
        """New candidates at the features of keyframe ``kf_id`` that are far from every track, until there
        are as many tracks as features (the features come strongest-per-cell first: they stay spread)."""
        feats = obs.features
        cap = self.config.mono.max_tracks or len(feats)
        room = min(cap, len(feats)) - len(self._tracks)
        if room <= 0 or len(feats) == 0:
            return
        free = np.ones(len(feats), bool)
        if len(self._tracks):
            d, _ = cKDTree(self._tracks.uv).query(
                feats.uv, distance_upper_bound=self.config.mono.track_spacing_px
            )
            free = ~np.isfinite(d)
        idx = np.flatnonzero(free)
        # thin the free features among themselves too
        keep: list[int] = []
        if len(idx):
            pts = feats.uv[idx]
            pairs = cKDTree(pts).query_pairs(self.config.mono.track_spacing_px, output_type="ndarray")
            taken = np.zeros(len(idx), bool)
            blocked = np.zeros(len(idx), bool)
            nbrs: dict[int, list[int]] = {}
            for a, b in pairs.tolist():
                nbrs.setdefault(a, []).append(b)
                nbrs.setdefault(b, []).append(a)
            count = 0
            for i in range(len(idx)):  # greedy in feature order: the stronger of two close features wins
                if blocked[i]:
                    continue
                taken[i] = True
                count += 1
                for j in nbrs.get(i, ()):
                    blocked[j] = True
                if count >= room:
                    break
            keep = np.flatnonzero(taken).tolist()
        sel = idx[np.asarray(keep, np.int64)]
        n = len(sel)
        self._add_tracks(
            feats.uv[sel], np.full(n, -1), np.full(n, kf_id), feats.uv[sel], feats.descriptors[sel]
        )
        cand = self._tracks.lm < 0
        self._cand_obs[kf_id] = (self._tracks.uid[cand], self._tracks.uv[cand])

    def _predict(self, tr: _Tracks, T_w_prev: FloatArray, T_w_pred: FloatArray) -> FloatArray:
        """Where the tracks should be in the new frame (KLT starts there): landmarks projected with the
        predicted pose, candidates moved as points at the scene's median depth in the previous frame."""
        guess = tr.uv.copy()
        if len(tr) == 0:
            return guess
        p_w = np.empty((len(tr), 3))
        lm = tr.lm >= 0
        p_w[lm] = self.map.p_w[tr.lm[lm]]
        rays, ok = self.camera.unproject(tr.uv[~lm])
        with np.errstate(divide="ignore", invalid="ignore"):
            p_prev = rays * (self._median_depth / rays[:, 2:3])
        p_w[~lm] = p_prev @ T_w_prev[:3, :3].T + T_w_prev[:3, 3]
        T_c_w = se3_inverse(T_w_pred)
        uv, valid = self.camera.project(p_w @ T_c_w[:3, :3].T + T_c_w[:3, 3])
        cand_ok = np.ones(len(tr), bool)
        cand_ok[~lm] = ok & (rays[:, 2] > 0)
        valid = valid & cand_ok & np.all(np.isfinite(uv), axis=1)
        guess[valid] = uv[valid]
        return guess

    def _update_median_depth(self, T_w_c: FloatArray) -> None:
        lm = self._tracks.lm[self._tracks.lm >= 0]
        if len(lm) == 0:
            return
        T_c_w = se3_inverse(T_w_c)
        z = (self.map.p_w[lm] @ T_c_w[:3, :3].T + T_c_w[:3, 3])[:, 2]
        z = z[z > 0]
        if len(z):
            self._median_depth = float(np.median(z))

    # --- tracking ---------------------------------------------------------------------------------------

    def _track_frame(self, obs: FrameObservation) -> TrackingResult:
        cfg = self.config
        assert self._last_T_w_c is not None and self._prev_image is not None and obs.image is not None
        gap = max(obs.seq - self._last_seq, 1)  # frames since the last tracked one
        # the tracks are at their pixels in the previous image (also when that frame was lost)
        prev = self._last_T_w_c @ np.linalg.matrix_power(self._velocity, gap - 1)
        pred = prev @ self._velocity
        tr = self._tracks
        uv, ok = track_klt(
            self._prev_image,
            obs.image,
            tr.uv,
            self._predict(tr, prev, pred),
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
        tr = self._check_candidates(tr, T)
        self._tracks = tr
        return self._tracked(obs, T, reason, n_klt, tree)

    def _relocate_by_search(
        self, obs: FrameObservation, pred: FloatArray, tr: _Tracks, tree: cKDTree | None
    ) -> tuple[FloatArray | None, _Tracks]:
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
        self, obs: FrameObservation, T: FloatArray, tr: _Tracks, tree: cKDTree | None
    ) -> tuple[FloatArray, _Tracks]:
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

    def _check_candidates(self, tr: _Tracks, T_w_c: FloatArray) -> _Tracks:
        """Drop candidates whose pixel left the epipolar line of their first keyframe's ray (a KLT drift
        or a track that slid onto another point)."""
        cand = np.flatnonzero(tr.lm < 0)
        if len(cand) == 0:
            return tr
        kfs = self.map.keyframes
        known = np.array([int(k) in kfs for k in tr.kf0[cand].tolist()], bool)
        bad = np.zeros(len(tr), bool)
        bad[cand[~known]] = True
        cand = cand[known]
        T_c1_w = se3_inverse(T_w_c)
        thr = self.config.pnp_threshold_px / self.camera.fu
        for k0 in np.unique(tr.kf0[cand]).tolist():
            rows = cand[tr.kf0[cand] == k0]
            T_c1_c0 = T_c1_w @ kfs[k0].T_w_c
            t = T_c1_c0[:3, 3]
            if np.linalg.norm(t) < 1e-9:
                continue
            E = _skew(t / np.linalg.norm(t)) @ T_c1_c0[:3, :3]
            r0, ok0 = self.camera.unproject(tr.uv0[rows])
            r1, ok1 = self.camera.unproject(tr.uv[rows])
            with np.errstate(divide="ignore", invalid="ignore"):
                x0 = r0 / r0[:, 2:3]
                x1 = r1 / r1[:, 2:3]
            line = x0 @ E.T
            d = np.abs(np.sum(line * x1, axis=1)) / np.maximum(np.linalg.norm(line[:, :2], axis=1), 1e-12)
            bad[rows] = ~(ok0 & ok1 & (d < thr))
        return tr.take(~bad)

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
        near = self._features_at(obs, uv, tree)
        self.map.descriptors[ids[near >= 0]] = feats.descriptors[near[near >= 0]]
        self.map.num_obs[ids] += 1
        kf = KeyframeRecord(kf_id, obs.seq, obs.t_ns, T_w_c.copy(), ids.copy(), uv.copy())
        self.map.keyframes[kf_id] = kf
        new_ids, new_uv, new_p, earlier = self._triangulate_candidates(obs, kf, tree)
        kf.landmark_ids = np.concatenate([kf.landmark_ids, new_ids])
        kf.uv = np.concatenate([kf.uv, new_uv])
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
            new_landmark_ids=new_ids,
            new_landmark_p_w=new_p,
            earlier_observations=earlier,
        )
        return kf

    def _triangulate_candidates(
        self, obs: FrameObservation, kf: KeyframeRecord, tree: cKDTree | None
    ) -> tuple[IntArray, FloatArray, FloatArray, tuple[tuple[int, IntArray, FloatArray, FloatArray], ...]]:
        """Candidates whose rays in their first keyframe and in ``kf`` differ by ``min_parallax_deg``:
        triangulated (checked for parallax, cheirality, reprojection); the landmarks, their pixels in kf,
        positions, and their observations in the earlier keyframes the tracks passed."""
        cfg = self.config
        tr = self._tracks
        empty: tuple[IntArray, FloatArray, FloatArray, tuple[tuple[int, IntArray, FloatArray, FloatArray], ...]] = (
            np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 3)), (),
        )  # fmt: skip
        cand = np.flatnonzero((tr.lm < 0) & (tr.kf0 != kf.kf_id))
        if len(cand) == 0:
            return empty
        kfs = self.map.keyframes
        T_w_0 = np.stack([kfs[int(k)].T_w_c for k in tr.kf0[cand].tolist()])
        r0, ok0 = self.camera.unproject(tr.uv0[cand])
        r1, ok1 = self.camera.unproject(tr.uv[cand])
        w0 = np.einsum("nij,nj->ni", T_w_0[:, :3, :3], r0)
        w1 = r1 @ kf.T_w_c[:3, :3].T
        cos = np.sum(w0 * w1, axis=1) / np.maximum(
            np.linalg.norm(w0, axis=1) * np.linalg.norm(w1, axis=1), 1e-12
        )
        ready = ok0 & ok1 & (cos < math.cos(math.radians(cfg.mono.min_parallax_deg)))
        cand, T_w_0 = cand[ready], T_w_0[ready]
        if len(cand) == 0:
            return empty
        T_c_w = np.stack([se3_inverse(T_w_0), np.broadcast_to(se3_inverse(kf.T_w_c), T_w_0.shape)], axis=1)
        pix = np.stack([tr.uv0[cand], tr.uv[cand]], axis=1)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            tri = triangulate(
                self.camera,
                T_c_w,
                pix,
                min_parallax_rad=math.radians(cfg.mono.min_parallax_deg),
                max_reprojection_error_px=cfg.pnp_threshold_px,
            )
        ok = tri.ok
        # a track that triangulates badly for any reason but its parallax slid between two points: drop it
        drop = cand[~ok & (tri.status != TriangulationStatus.LOW_PARALLAX)]
        rows = cand[ok]
        p_w = tri.points[ok]
        desc = tr.desc[rows].copy()
        near = self._features_at(obs, tr.uv[rows], tree)
        desc[near >= 0] = obs.features.descriptors[near[near >= 0]]
        new_ids = self.map.add_landmarks(p_w, desc, kf.kf_id, obs.seq, None)
        # observations in earlier keyframes: the first one, and those in between where the track was seen
        # and the point reprojects within the PnP threshold
        earlier: list[tuple[int, IntArray, FloatArray, FloatArray]] = []
        k0s = tr.kf0[rows]
        uid = tr.uid[rows]
        nobs = np.ones(len(rows), np.int64)
        for k, (c_uid, c_uv) in sorted(self._cand_obs.items()):
            if k == kf.kf_id or k not in kfs:
                continue
            pos = {u: i for i, u in enumerate(c_uid.tolist())}
            at = np.array([pos.get(u, -1) for u in uid.tolist()], np.int64)
            sel = (at >= 0) & (k0s <= k)
            first = k0s == k
            if not sel.any():
                continue
            o_uv = c_uv[np.maximum(at, 0)]
            T_c = se3_inverse(kfs[k].T_w_c)
            proj, valid = self.camera.project(p_w @ T_c[:3, :3].T + T_c[:3, 3])
            err = np.linalg.norm(proj - o_uv, axis=1)
            sel &= first | (valid & (err < cfg.pnp_threshold_px))
            if not sel.any():
                continue
            o_ids, o_uv = new_ids[sel], o_uv[sel]
            earlier.append((int(k), o_ids, o_uv.copy(), np.full(len(o_ids), np.nan)))
            rec = kfs[k]
            rec.landmark_ids = np.concatenate([rec.landmark_ids, o_ids])
            rec.uv = np.concatenate([rec.uv, o_uv])
            nobs[sel] += 1
        self.map.num_obs[new_ids] = nobs
        tr.lm[rows] = new_ids
        tr.kf0[rows] = -1
        if len(drop):
            keep = np.ones(len(tr), bool)
            keep[drop] = False
            self._tracks = tr.take(keep)
        return new_ids, tr.uv[rows].copy(), p_w, tuple(earlier)
