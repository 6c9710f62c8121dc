"""Frame-to-local-map tracking with depth (stereo, RGB-D): predict with a constant-velocity motion model,
match the projected local map in a window, estimate the pose with RANSAC PnP (notes 7.2, 7.2.1), decide
keyframes and create landmarks from depth. Mono runs through the same loop once
``frontend/mono.py`` has initialised a map.

With another sensor's prediction (the IMU's, ``pipeline/imu_prediction.py``) the prediction replaces the
constant-velocity model in every search, and a frame the images cannot place is reported at it (state
``inertial``) instead of lost: the map goes on, with no re-initialisation (DESIGN.md, "Sensor fusion").

The tracker never calls the backend: it returns a :class:`TrackingResult` whose ``keyframe`` the pipeline
hands to the backend, and the pipeline hands the backend's update back through :meth:`apply_update`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from slam_service.config import TrackingConfig
from slam_service.frontend.features import FLOAT_DISTANCE_FACTOR, Features
from slam_service.frontend.local_map import KeyframeRecord, LocalMap
from slam_service.frontend.matching import match_descriptors_bf
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.estimator_common import EstimatorError
from slam_service.geometry.lie import se3_inverse
from slam_service.geometry.pnp import PnPResult, estimate_pnp, pose_covariance, refine_pnp
from slam_service.messages import BackendUpdate, KeyframeMsg, TrackingState

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Located:
    """A frame placed against a set of map landmarks without a prior pose (``Tracker.locate``): its pose,
    and the landmarks matched to its features after the search by projection (the inliers)."""

    T_w_c: FloatArray
    num_matches: int  # descriptor matches
    num_inliers: int  # RANSAC PnP inliers among them
    landmark_ids: NDArray[np.int64]  # (n,) the refined inliers
    feature_idx: NDArray[np.int64]  # (n,) their features in the frame


@dataclass(frozen=True)
class FrameObservation:
    """What the tracker sees of one frame: features, and per feature the depth [m] and the (virtual)
    right-image column, NaN where unknown. ``colour`` (N, 3) BGR is used to colour new landmarks;
    ``image`` is the grey image, which monocular tracking needs for its KLT tracks."""

    seq: int
    t_ns: int
    features: Features
    depth: FloatArray
    u_right: FloatArray
    colour: NDArray[np.uint8] | None = None
    # the grey image (mono: KLT tracks follow features from frame to frame on it)
    image: NDArray[np.uint8] | None = None


@dataclass
class TrackingResult:
    """The outcome of tracking one frame (DESIGN.md data flow)."""

    seq: int
    t_ns: int
    state: TrackingState
    reason: str
    T_w_c: FloatArray
    ref_kf_id: int
    T_kf_c: FloatArray
    num_matches: int = 0
    num_inliers: int = 0
    keyframe: KeyframeMsg | None = None
    new_segment: bool = False
    timings_ms: dict[str, float] = field(default_factory=dict)
    # 6x6 covariance of T_w_c from the PnP inliers (rx ry rz tx ty tz, right perturbation as gtsam's
    # Pose3; geometry.pnp.pose_covariance); None when the frame was not tracked by PnP
    covariance: FloatArray | None = None
    # keyframes to hand to the backend before ``keyframe`` (mono initialisation creates two at once)
    earlier_keyframes: tuple[KeyframeMsg, ...] = ()
    # frames tracked after the fact: (seq, t_ns, ref_kf_id, T_kf_c), e.g. the initialisation's first view
    recovered_frames: tuple[tuple[int, int, int, FloatArray], ...] = ()


def scaled_translation(T: FloatArray, s: float) -> FloatArray:
    """A copy of the pose or motion T with its translation times s."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= s
    return out


def hamming_rows(a: NDArray[np.uint8], b: NDArray[np.uint8]) -> NDArray[np.int64]:
    """Hamming distance between corresponding rows (..., D) of two uint8 descriptor arrays."""
    if a.shape[-1] % 8 == 0:
        a = np.ascontiguousarray(a).view(np.uint64)
        b = np.ascontiguousarray(b).view(np.uint64)
    return np.bitwise_count(np.bitwise_xor(a, b)).sum(axis=-1, dtype=np.int64)


def descriptor_rows_distance(a: NDArray, b: NDArray) -> FloatArray:
    """Row-wise distance: Hamming for binary descriptors, L2 for float ones."""
    if a.dtype == np.uint8:
        return hamming_rows(a, b).astype(np.float64)
    return np.linalg.norm(a.astype(np.float64) - b.astype(np.float64), axis=-1)


class Tracker:
    """Tracks frames against the local map for a camera with per-feature depth (stereo or RGB-D)."""

    def __init__(
        self,
        camera: CameraModel,
        config: TrackingConfig | None = None,
        binary: bool = True,
        pixel_sigma: float = 1.0,
    ) -> None:
        self.camera = camera
        self.config = config or TrackingConfig()
        self.binary = binary
        self.pixel_sigma = pixel_sigma  # the pixel noise of the pose covariance (the backend's model)
        self.map = LocalMap(
            descriptor_dim=32 if binary else 128, descriptor_dtype=np.uint8 if binary else np.float32
        )
        self._next_kf = 0
        self._last_T_w_c: FloatArray | None = None
        self._velocity = np.eye(4)  # T_prev_curr of the last two frames
        self._last_kf: KeyframeRecord | None = None
        self._ref_inliers = 0
        self._frames_since_kf = 0
        self._lost_frames = 0
        self._last_matched_ids = np.zeros(0, np.int64)
        self._last_T_kf_c = np.eye(4)
        self._keyframe_msg: KeyframeMsg | None = None
        self.segments = 0
        self.losses = 0
        self.localize_only = False  # tracking in a restored map that it must not change (``resume``)

    # --- public -------------------------------------------------------------------------------------

    @property
    def initialised(self) -> bool:
        return self._last_T_w_c is not None

    @property
    def last_T_w_c(self) -> FloatArray | None:
        """The pose of the last frame placed (after the backend's latest correction); None before a map."""
        return None if self._last_T_w_c is None else self._last_T_w_c.copy()

    def track(
        self, obs: FrameObservation, prediction: FloatArray | None = None, reinitialise: bool = True
    ) -> TrackingResult:
        """Track one frame; the first frame (or a frame after a loss) initialises a map from depth.
        ``prediction``: T_w_c from another sensor, in place of the constant-velocity model (module
        docstring). ``reinitialise=False``: a loss does not start a map again (the caller is trying to
        relocalise, ``relocalise``)."""
        if self._last_T_w_c is None:
            return self._initialise(obs, np.eye(4), new_segment=True)
        pred = self._last_T_w_c @ self._velocity if prediction is None else prediction
        res = self._track_local_map(obs, pred)
        if res.state == "lost" and prediction is not None:
            if len(obs.features):
                # after frames the images missed, the local map may be out of view: the prediction is
                # good enough to search every landmark of the map
                res = self._track_local_map(obs, prediction, whole_map=True)
            if res.state == "lost":
                return self._predicted(res, prediction)
        if res.state == "lost":
            self._lost_frames += 1
            if self._lost_frames >= self.config.max_lost_frames and reinitialise:
                # Keep the world frame: re-initialise at the motion model's prediction.
                self.losses += 1
                self._velocity = np.eye(4)
                return self._initialise(obs, pred, new_segment=False, reason="re-initialised after loss")
            return res
        self._lost_frames = 0
        return res

    def apply_update(self, update: BackendUpdate) -> None:
        """Take the backend's corrections: keyframe poses, landmark positions, removed landmarks."""
        self.map.apply_update(update)
        if self._last_kf is not None and self._last_T_w_c is not None:
            # the latest frame is the latest keyframe when the update arrives: follow its correction
            kf = self.map.keyframes.get(self._last_kf.kf_id)
            if kf is not None:
                self._last_T_w_c = kf.T_w_c @ self._last_T_kf_c

    def locate(
        self,
        obs: FrameObservation,
        landmark_ids: NDArray[np.int64],
        min_matches: int,
        min_inliers: int,
        min_refined: int,
    ) -> Located | None:
        """Place ``obs`` against the landmarks ``landmark_ids`` with no pose to start from (ORB-SLAM's
        relocalisation and loop verification; notes 7.2.1): descriptor matches (ratio test, mutual), RANSAC
        PnP on them, then a search by projection of the same landmarks from that pose and a refinement on
        its matches. None unless each step keeps its minimum. The culling statistics are left alone."""
        cfg = self.config
        ids = landmark_ids[self.map.alive[landmark_ids]]
        if len(ids) < min_matches or len(obs.features) < min_matches:
            return None
        bound = cfg.max_descriptor_distance * (1.0 if self.binary else FLOAT_DISTANCE_FACTOR)
        m = match_descriptors_bf(obs.features.descriptors, self.map.descriptors[ids], 0.8, bound)
        if len(m.query) < min_matches:
            return None
        T, inl = self._pnp(obs, ids[m.train], m.query)
        if T is None or inl.sum() < min_inliers:
            return None
        tree = cKDTree(obs.features.uv)
        ids2, feat2 = self._match_by_projection(
            obs, T, ids, cfg.search_radius_px, tree=tree, count_visible=False
        )
        if len(ids2) < min_refined:
            return None
        r = self._refine(obs, T, ids2, feat2)
        if not r.success or r.num_inliers < min_refined:
            return None
        assert r.T_w_c is not None
        keep = np.asarray(r.inlier_mask, bool)
        return Located(r.T_w_c, len(m.query), int(inl.sum()), ids2[keep], feat2[keep])

    def resume(self, localize_only: bool) -> None:
        """Go on from a restored map (``LocalMap.restore``): lost at its last keyframe, so that the first
        frame is tracked from there or relocalised. ``localize_only``: no keyframes and no new landmarks;
        the local map is the keyframes that see the last frame's landmarks."""
        last = max(self.map.keyframes.values(), key=lambda k: k.t_ns)
        self._next_kf = max(self.map.keyframes) + 1
        self._last_kf = last
        self._last_T_w_c = last.T_w_c.copy()
        self._last_T_kf_c = np.eye(4)
        self._velocity = np.eye(4)
        self._lost_frames = 1
        self._ref_inliers = len(last.landmark_ids)
        self.segments = 1
        self.localize_only = localize_only

    def relocalise(self, obs: FrameObservation, T_w_c: FloatArray) -> TrackingResult:
        """Track a lost frame from the pose ``locate`` found for it, against every landmark of the map; on
        success tracking goes on from there, with no motion (the last one is stale)."""
        res = self._track_local_map(obs, T_w_c, whole_map=True)
        if res.state != "lost":
            self._lost_frames = 0
            self._velocity = np.eye(4)
            res.reason = "relocalised"
        return res

    def take_loop(self, update: BackendUpdate, fused: dict[int, int]) -> None:
        """A loop correction (``pipeline/loop_closing.py``): the backend's corrected keyframes and landmarks,
        and the landmarks fused into older ones (``fused``: new id -> old id) replaced by them in the
        keyframes' records, so that the local map goes on with the older landmarks."""
        if fused:
            new = np.fromiter(fused, np.int64, len(fused))
            old = np.fromiter(fused.values(), np.int64, len(fused))
            for kf in self.map.keyframes.values():
                hit = np.isin(kf.landmark_ids, new)
                if hit.any():
                    kf.landmark_ids = kf.landmark_ids.copy()
                    kf.landmark_ids[hit] = [fused[int(j)] for j in kf.landmark_ids[hit]]
            self.map.alive[old] = True
            self.map.remove(new)
            if len(self._last_matched_ids):
                last = self._last_matched_ids.copy()
                hit = np.isin(last, new)
                last[hit] = [fused[int(j)] for j in last[hit]]
                self._last_matched_ids = np.unique(last)
        self.apply_update(update)

    def rescale(self, s: float) -> None:
        """The backend scaled its map by ``s`` (``BackendUpdate.scale``): so do the local map and the poses
        and motion the tracker keeps; called before that update is applied."""
        self.map.rescale(s)
        # new arrays: a TrackingResult of this frame may hold the old ones
        if self._last_T_w_c is not None:
            self._last_T_w_c = scaled_translation(self._last_T_w_c, s)
        self._velocity = scaled_translation(self._velocity, s)
        self._last_T_kf_c = scaled_translation(self._last_T_kf_c, s)

    # --- steps --------------------------------------------------------------------------------------

    def _predicted(self, lost: TrackingResult, T_w_c: FloatArray) -> TrackingResult:
        """The images placed nothing: the frame is reported at the other sensor's prediction, relative to
        the last keyframe, and the next frame is predicted from it; the lost count does not grow."""
        assert self._last_T_w_c is not None and self._last_kf is not None
        self._velocity = se3_inverse(self._last_T_w_c) @ T_w_c
        self._last_T_w_c = T_w_c.copy()
        self._last_T_kf_c = se3_inverse(self._last_kf.T_w_c) @ T_w_c
        self._lost_frames = 0
        lost.state, lost.reason = "inertial", f"predicted by the IMU ({lost.reason})"
        lost.T_w_c, lost.ref_kf_id, lost.T_kf_c = T_w_c.copy(), self._last_kf.kf_id, self._last_T_kf_c
        return lost

    def _initialise(
        self, obs: FrameObservation, T_w_c: FloatArray, new_segment: bool, reason: str = "initialised"
    ) -> TrackingResult:
        good = (
            np.isfinite(obs.depth)
            & (obs.depth > self.config.min_depth_m)
            & (obs.depth < self.config.max_depth_m)
        )
        if good.sum() < self.config.min_inliers_weak:
            self._last_T_w_c = None if new_segment else self._last_T_w_c
            return TrackingResult(
                obs.seq,
                obs.t_ns,
                "lost",
                f"initialisation needs depth: {int(good.sum())} features with depth",
                T_w_c,
                -1,
                np.eye(4),
            )
        if new_segment:
            self.segments += 1
        idx = np.flatnonzero(good)
        kf = self._make_keyframe(
            obs, T_w_c, matched_feat=np.zeros(0, np.int64), matched_ids=np.zeros(0, np.int64), new_feat=idx
        )
        self._last_T_w_c = T_w_c
        self._last_T_kf_c = np.eye(4)
        self._lost_frames = 0
        return TrackingResult(
            obs.seq,
            obs.t_ns,
            "ok",
            reason,
            T_w_c,
            kf.kf_id,
            np.eye(4),
            num_matches=len(idx),
            num_inliers=len(idx),
            keyframe=self._keyframe_msg,
            new_segment=new_segment,
        )

    def _local_landmarks(self) -> NDArray[np.int64]:
        if self.localize_only:
            kf_ids = self.map.covisible_keyframes(self._last_matched_ids, self.config.local_keyframes)
        else:
            kf_ids = sorted(self.map.keyframes)[-self.config.local_keyframes :]
        ids = self.map.local_ids(kf_ids)
        if len(self._last_matched_ids):
            ids = np.union1d(ids, self._last_matched_ids[self.map.alive[self._last_matched_ids]])
        return ids

    def _match_by_projection(
        self,
        obs: FrameObservation,
        T_w_c: FloatArray,
        ids: NDArray[np.int64],
        radius: float,
        *,
        octave_factor: float = 1.0,
        exclude: NDArray[np.bool_] | None = None,
        tree: cKDTree | None = None,
        count_visible: bool = True,
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Landmark ids and feature indices matched by projecting ``ids`` with the pose ``T_w_c``.

        A feature of octave o is searched within ``radius * octave_factor**o`` (a coarser keypoint is
        less precise: ORB-SLAM's scale-dependent window); features flagged in ``exclude`` are skipped;
        ``tree`` is a cKDTree of the features' pixels when the caller has one. ``count_visible`` adds one
        to the visibility count of the landmarks that project into the image (the culling statistics);
        retries from other guesses of the same frame do not count."""
        feats = obs.features
        if len(ids) == 0 or len(feats) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        T_c_w = se3_inverse(T_w_c)
        p_c = self.map.p_w[ids] @ T_c_w[:3, :3].T + T_c_w[:3, 3]
        uv, valid = self.camera.project(p_c)
        ids, uv = ids[valid], uv[valid]
        if count_visible:
            self.map.times_visible[ids] += 1
        if len(ids) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        k = min(8, len(feats))
        max_radius = radius * octave_factor ** float(feats.octave.max(initial=0))
        dist, cand = (tree or cKDTree(feats.uv)).query(uv, k=k, distance_upper_bound=max_radius)
        if k == 1:
            dist, cand = dist[:, None], cand[:, None]
        has = np.isfinite(dist)
        cand_safe = np.where(has, cand, 0)
        if octave_factor != 1.0:
            has &= dist <= radius * octave_factor ** feats.octave[cand_safe].astype(np.float64)
        if exclude is not None:
            has &= ~exclude[cand_safe]
        d = descriptor_rows_distance(self.map.descriptors[ids][:, None, :], feats.descriptors[cand_safe])
        d = np.where(has, d, np.inf)
        order = np.argsort(d, axis=1)
        best = np.take_along_axis(d, order[:, :1], axis=1)[:, 0]
        second = np.take_along_axis(d, order[:, 1:2], axis=1)[:, 0] if k > 1 else np.full(len(ids), np.inf)
        best_feat = np.take_along_axis(cand_safe, order[:, :1], axis=1)[:, 0]
        bound = self.config.max_descriptor_distance * (1.0 if self.binary else FLOAT_DISTANCE_FACTOR)
        ok = (
            np.isfinite(best) & (best <= bound) & ((best < self.config.ratio * second) | ~np.isfinite(second))
        )
        ids, best_feat, best = ids[ok], best_feat[ok], best[ok]
        # one landmark per feature: keep the closest descriptor
        order = np.lexsort((best, best_feat))
        ids, best_feat = ids[order], best_feat[order]
        first = np.ones(len(best_feat), bool)
        first[1:] = best_feat[1:] != best_feat[:-1]
        return ids[first], best_feat[first]

    def _pnp(
        self, obs: FrameObservation, ids: NDArray[np.int64], feat: NDArray[np.int64]
    ) -> tuple[FloatArray | None, NDArray[np.bool_]]:
        return self._pnp_uv(ids, obs.features.uv[feat])

    def _pnp_uv(self, ids: NDArray[np.int64], uv: FloatArray) -> tuple[FloatArray | None, NDArray[np.bool_]]:
        """RANSAC PnP of landmarks ``ids`` seen at pixels ``uv``: (T_w_c or None, inlier mask)."""
        if len(ids) < 6:
            return None, np.zeros(len(ids), bool)
        r = estimate_pnp(
            self.map.p_w[ids],
            uv,
            self.camera,
            threshold_px=self.config.pnp_threshold_px,
            confidence=self.config.pnp_confidence,
            method=self.config.pnp_method,
            seed=self.config.seed,
        )
        if not r.success:
            return None, np.zeros(len(ids), bool)
        return r.T_w_c, np.asarray(r.inlier_mask, bool)

    def _track_local_map(
        self, obs: FrameObservation, pred: FloatArray, whole_map: bool = False
    ) -> TrackingResult:
        """Track against the local map (``whole_map``: every landmark, which leaves the culling statistics
        alone: most of them are not where this frame could see them)."""
        cfg = self.config
        local = self.map.ids_alive() if whole_map else self._local_landmarks()
        tree = cKDTree(obs.features.uv) if len(obs.features) else None  # one per frame, for every search
        count = not whole_map
        ids, feat = self._match_by_projection(
            obs, pred, local, cfg.search_radius_px, tree=tree, count_visible=count
        )
        if len(ids) < 2 * cfg.min_inliers_weak:
            ids, feat = self._match_by_projection(
                obs, pred, local, cfg.search_radius_wide_px, tree=tree, count_visible=False
            )
        # ORB-SLAM's TrackWithMotionModel: refine the predicted pose on the matches (Gauss-Newton, the
        # outliers are those it cannot explain); RANSAC only when the prediction explains too few.
        T, inl = self._refine_prediction(obs, pred, ids, feat)
        if T is None:
            T, inl = self._pnp(obs, ids, feat)
        if T is None or inl.sum() < cfg.min_inliers_ok:
            # The motion model missed (a sudden change of speed or turn rate): search wide around it,
            # then around the last pose (no motion), and keep the pose with the most inliers.
            assert self._last_T_w_c is not None
            for guess in (pred, self._last_T_w_c):
                ids_g, feat_g = self._match_by_projection(
                    obs, guess, local, cfg.search_radius_wide_px, tree=tree, count_visible=False
                )
                T_g, inl_g = self._pnp(obs, ids_g, feat_g)
                if T_g is not None and inl_g.sum() > inl.sum():
                    T, inl, ids, feat = T_g, inl_g, ids_g, feat_g
                if T is not None and inl.sum() >= cfg.min_inliers_ok:
                    break
        if T is None or inl.sum() < cfg.min_inliers_weak:
            return TrackingResult(
                obs.seq,
                obs.t_ns,
                "lost",
                f"PnP failed: {int(inl.sum())} inliers of {len(ids)} matches",
                pred,
                -1,
                np.eye(4),
                num_matches=len(ids),
                num_inliers=int(inl.sum()),
            )
        # second pass: with the pose known, search a small window for more matches, then refine the pose
        # on them (no second RANSAC: the first pose already tells inliers from outliers)
        ids2, feat2 = self._match_by_projection(
            obs, T, local, cfg.refine_radius_px, tree=tree, count_visible=count
        )
        if len(ids2) > inl.sum():
            r2 = self._refine(obs, T, ids2, feat2)
            if r2.success and r2.num_inliers >= inl.sum():
                assert r2.T_w_c is not None
                T, inl, ids, feat = r2.T_w_c, np.asarray(r2.inlier_mask, bool), ids2, feat2
        ids_in, feat_in = ids[inl], feat[inl]
        n_in = len(ids_in)
        self.map.times_found[ids_in] += 1
        self.map.last_seen[ids_in] = obs.seq
        self._last_matched_ids = ids_in
        state: TrackingState = "ok" if n_in >= cfg.min_inliers_ok else "weak"
        assert self._last_T_w_c is not None
        self._velocity = se3_inverse(self._last_T_w_c) @ T
        self._last_T_w_c = T
        self._frames_since_kf += 1
        res = TrackingResult(
            obs.seq,
            obs.t_ns,
            state,
            "tracked",
            T,
            -1,
            np.eye(4),
            num_matches=len(ids),
            num_inliers=n_in,
            covariance=self._covariance(self.map.p_w[ids_in], obs.features.uv[feat_in], T),
        )
        if self._need_keyframe(obs, n_in, state):
            used = np.zeros(len(obs.features), bool)
            used[feat_in] = True
            good = np.isfinite(obs.depth) & (obs.depth > cfg.min_depth_m) & (obs.depth < cfg.max_depth_m)
            new_feat = np.flatnonzero(good & ~used)
            kf = self._make_keyframe(obs, T, feat_in, ids_in, new_feat)
            self._ref_inliers = n_in
            res.keyframe = self._keyframe_msg
            res.ref_kf_id = kf.kf_id
            self._last_T_kf_c = np.eye(4)
        else:
            assert self._last_kf is not None
            res.ref_kf_id = self._last_kf.kf_id
            self._last_T_kf_c = se3_inverse(self._last_kf.T_w_c) @ T
        res.T_kf_c = self._last_T_kf_c
        return res

    def _refine(
        self, obs: FrameObservation, T_w_c: FloatArray, ids: NDArray[np.int64], feat: NDArray[np.int64]
    ) -> PnPResult:
        """Gauss-Newton refinement of T_w_c on the matches of landmarks ``ids`` with features ``feat``."""
        return refine_pnp(
            self.map.p_w[ids],
            obs.features.uv[feat],
            self.camera,
            T_w_c,
            threshold_px=self.config.pnp_threshold_px,
            max_iterations=self.config.refine_iterations,
        )

    def _refine_prediction(
        self, obs: FrameObservation, pred: FloatArray, ids: NDArray[np.int64], feat: NDArray[np.int64]
    ) -> tuple[FloatArray | None, NDArray[np.bool_]]:
        """The predicted pose refined on the matches when it explains ``motion_model_inlier_ratio`` of them
        and at least ``min_inliers_ok``; else (None, no inliers) and the caller runs RANSAC PnP."""
        cfg = self.config
        none = (None, np.zeros(len(ids), bool))
        if cfg.motion_model_inlier_ratio >= 1.0 or len(ids) < cfg.min_inliers_ok:
            return none
        r = self._refine(obs, pred, ids, feat)
        if not r.success or r.num_inliers < max(cfg.min_inliers_ok, cfg.motion_model_inlier_ratio * len(ids)):
            return none
        assert r.T_w_c is not None
        return r.T_w_c, np.asarray(r.inlier_mask, bool)

    def _covariance(self, p_w: FloatArray, uv: FloatArray, T_w_c: FloatArray) -> FloatArray | None:
        """The pose covariance from the inliers at the backend's pixel noise model (None if degenerate)."""
        try:
            return pose_covariance(p_w, uv, self.camera, T_w_c, sigma_px=self.pixel_sigma)
        except EstimatorError:
            return None

    def _need_keyframe(self, obs: FrameObservation, n_inliers: int, state: TrackingState) -> bool:
        cfg = self.config
        if self.localize_only:
            return False
        if self._last_kf is None:
            return True
        if self._frames_since_kf < cfg.kf_min_frames:
            return False
        if (obs.t_ns - self._last_kf.t_ns) * 1e-9 >= cfg.kf_max_interval_s:
            return True
        if state == "weak":
            return True
        return n_inliers < cfg.kf_tracked_ratio * self._ref_inliers

    def _make_keyframe(
        self,
        obs: FrameObservation,
        T_w_c: FloatArray,
        matched_feat: NDArray[np.int64],
        matched_ids: NDArray[np.int64],
        new_feat: NDArray[np.int64],
    ) -> KeyframeRecord:
        cfg = self.config
        feats = obs.features
        kf_id = self._next_kf
        self._next_kf += 1
        # new landmarks: closest first (their depth is the most accurate), at most max_new_landmarks
        if len(new_feat) > cfg.max_new_landmarks:
            new_feat = new_feat[np.argsort(obs.depth[new_feat], kind="stable")[: cfg.max_new_landmarks]]
        rays, ok = self.camera.unproject(feats.uv[new_feat])
        new_feat, rays = new_feat[ok], rays[ok]
        p_c = rays * (obs.depth[new_feat] / rays[:, 2])[:, None]
        p_w = p_c @ T_w_c[:3, :3].T + T_w_c[:3, 3]
        colour = obs.colour[new_feat] if obs.colour is not None else None
        new_ids = self.map.add_landmarks(p_w, feats.descriptors[new_feat], kf_id, obs.seq, colour)
        # matched landmarks take this view's descriptor (the most recent appearance matches best next)
        if len(matched_ids):
            self.map.descriptors[matched_ids] = feats.descriptors[matched_feat]
            self.map.num_obs[matched_ids] += 1
        all_ids = np.concatenate([matched_ids, new_ids])
        all_feat = np.concatenate([matched_feat, new_feat])
        kf = KeyframeRecord(kf_id, obs.seq, obs.t_ns, T_w_c.copy(), all_ids, feats.uv[all_feat].copy())
        self.map.keyframes[kf_id] = kf
        self._cull()
        self._last_kf = kf
        self._frames_since_kf = 0
        if self._ref_inliers == 0:
            self._ref_inliers = len(all_ids)
        self._keyframe_msg = KeyframeMsg(
            kf_id=kf_id,
            t_ns=obs.t_ns,
            T_w_c=T_w_c.copy(),
            landmark_ids=all_ids,
            uv=feats.uv[all_feat].copy(),
            u_right=obs.u_right[all_feat].copy(),
            new_landmark_ids=new_ids,
            new_landmark_p_w=p_w.copy(),
        )
        return kf

    def _cull(self) -> None:
        """Drop landmarks that are rarely found where they should be visible (ORB-SLAM's culling)."""
        ids = self.map.ids_alive()
        seen = self.map.times_visible[ids]
        ratio = self.map.times_found[ids] / np.maximum(seen, 1)
        bad = (seen >= 8) & (ratio < self.config.cull_min_found_ratio)
        self.map.remove(ids[bad])
