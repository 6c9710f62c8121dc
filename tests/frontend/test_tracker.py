"""The tracker with depth (frontend/tracker.py, shared by stereo and RGB-D): descriptor distances against
OpenCV and numpy, the windowed projection search in closed form, and tracking of simulated point
observations (exact data association, pixel noise, outliers, noisy depth) against the simulator's poses."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from slam_service.config import TrackingConfig
from slam_service.frontend.features import Features
from slam_service.frontend.tracker import (
    FrameObservation,
    Tracker,
    descriptor_rows_distance,
    hamming_rows,
)
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse, so3_exp, so3_log
from slam_service.sim.observations import ObservationModel, PointObservations, observe_trajectory
from slam_service.sim.world import make_room_world

CAM = CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5)
DT_NS = 100_000_000  # 10 Hz


# --- descriptor distances ------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(
    a=hnp.arrays(np.uint8, st.tuples(st.integers(1, 6), st.sampled_from([31, 32]))),
    seed=st.integers(0, 2**31 - 1),
)
def test_hamming_rows_equals_opencv(a: np.ndarray, seed: int) -> None:
    b = np.random.default_rng(seed).integers(0, 256, a.shape, dtype=np.uint8)
    expected = [cv2.norm(a[i], b[i], cv2.NORM_HAMMING) for i in range(len(a))]
    np.testing.assert_array_equal(hamming_rows(a, b), expected)
    np.testing.assert_array_equal(descriptor_rows_distance(a, b), expected)


def test_float_descriptor_distance_is_euclidean() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 128)).astype(np.float32), rng.normal(size=(5, 128)).astype(np.float32)
    expected = [cv2.norm(a[i], b[i], cv2.NORM_L2) for i in range(5)]
    np.testing.assert_allclose(descriptor_rows_distance(a, b), expected, rtol=1e-6)


# --- projection search -----------------------------------------------------------------------------------


def _features(uv: np.ndarray, desc: np.ndarray, octave: np.ndarray | None = None) -> Features:
    n = len(uv)
    return Features(
        np.asarray(uv, np.float64),
        np.full(n, 31.0),
        np.zeros(n),
        np.ones(n),
        np.zeros(n, np.int64) if octave is None else np.asarray(octave, np.int64),
        desc,
    )


def _obs(seq: int, feats: Features, depth: np.ndarray | None = None) -> FrameObservation:
    n = len(feats)
    d = np.full(n, np.nan) if depth is None else depth
    return FrameObservation(seq, seq * DT_NS, feats, d, np.full(n, np.nan))


def test_projection_search_window_scales_with_the_octave_and_skips_excluded_features() -> None:
    """A landmark projects to (200, 100); its feature sits 6 px away. Radius 4 px finds it only when the
    feature's octave o makes 4 * 1.2**o >= 6 (o >= 3, 4 * 1.728 = 6.9), and never when excluded."""
    rng = np.random.default_rng(1)
    tracker = Tracker(CAM)
    desc = rng.integers(0, 256, (2, 32), dtype=np.uint8)
    z = 4.0
    p_w = np.array([[(200.0 - CAM.cu) * z / CAM.fu, (100.0 - CAM.cv) * z / CAM.fv, z]])
    ids = tracker.map.add_landmarks(p_w, desc[:1], 0, 0)
    # the landmark's own descriptor at (206, 100) and an unrelated one far away
    uv = np.array([[206.0, 100.0], [400.0, 300.0]])
    for octave, factor, exclude, found in [
        (0, 1.2, False, False),
        (2, 1.2, False, False),  # 4 * 1.44 = 5.76 < 6
        (3, 1.2, False, True),
        (3, 1.0, False, False),  # no scaling: 4 px
        (3, 1.2, True, False),
    ]:
        feats = _features(uv, desc, np.array([octave, 0]))
        ex = np.array([exclude, False])
        got_ids, got_feat = tracker._match_by_projection(
            _obs(1, feats), np.eye(4), ids, 4.0, octave_factor=factor, exclude=ex
        )
        assert (len(got_ids) == 1) is found, (octave, factor, exclude)
        if found:
            assert got_ids.tolist() == [0] and got_feat.tolist() == [0]


def test_projection_search_keeps_one_landmark_per_feature() -> None:
    """Two landmarks project next to one feature: the one with the closer descriptor wins."""
    rng = np.random.default_rng(2)
    tracker = Tracker(CAM)
    base = rng.integers(0, 256, 32, dtype=np.uint8)
    near = base.copy()
    near[0] ^= 0b1  # 1 bit from the feature's descriptor
    far = base.copy()
    far[:4] ^= 0xFF  # 32 bits
    z = 5.0
    p_w = np.array([[0.0, 0.0, z], [2.0 * z / CAM.fu, 0.0, z]])  # 2 px apart
    ids = tracker.map.add_landmarks(p_w, np.stack([far, near]), 0, 0)
    feats = _features(np.array([[CAM.cu + 1.0, CAM.cv]]), base[None])
    got_ids, got_feat = tracker._match_by_projection(_obs(1, feats), np.eye(4), ids, 4.0)
    assert got_ids.tolist() == [1] and got_feat.tolist() == [0]


# --- tracking simulated observations with depth -------------------------------------------------------------


def _path(n: int) -> np.ndarray:
    """T_w_c (n, 4, 4): 1.2 m above the floor, 5 cm a frame along +x, looking along +x with a yaw swing."""
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: x_c, y_c, z_c in W
    T = np.tile(np.eye(4), (n, 1, 1))
    for k in range(n):
        T[k, :3, :3] = so3_exp(np.array([0.0, 0.0, 0.25 * math.sin(k / 8.0)])) @ base
        T[k, :3, 3] = [-2.5 + 0.05 * k, 0.3 * math.sin(k / 10.0), 1.2]
    return T


@pytest.fixture(scope="module")
def observations() -> tuple[np.ndarray, list[PointObservations], np.ndarray]:
    """Truth T_w_c, point observations (0.5 px noise, 5 % outliers) and a 256-bit descriptor per landmark."""
    world = make_room_world(seed=5, n_boxes=3, n_landmarks=6000, keep_out_xy=_path(40)[:, :2, 3])
    T = _path(40)
    model = ObservationModel(sigma_px=0.5, outlier_fraction=0.05, outlier_min_px=20.0)
    obs = observe_trajectory(CAM, T, np.arange(40) * DT_NS, world, model, np.random.default_rng(3))
    desc = np.random.default_rng(4).integers(0, 256, (len(world.landmarks), 32), dtype=np.uint8)
    return T, obs, desc


def _frame(k: int, o: PointObservations, desc: np.ndarray, rng: np.random.Generator) -> FrameObservation:
    # each view flips ~3 % of a landmark's descriptor bits; depth has 0.5 % noise
    d = desc[o.landmark_ids].copy()
    flips = rng.random((len(d), 256)) < 0.03
    d ^= np.packbits(flips, axis=1)
    depth = o.depth * (1.0 + 0.005 * rng.standard_normal(len(o)))
    return _obs(k, _features(o.pixels, d), depth)


def test_tracks_simulated_rgbd_frames_to_the_simulators_poses(
    observations: tuple[np.ndarray, list[PointObservations], np.ndarray],
) -> None:
    T_true, obs, desc = observations
    rng = np.random.default_rng(6)
    tracker = Tracker(CAM)
    kf_frames = []
    for k, o in enumerate(obs):
        res = tracker.track(_frame(k, o, desc, rng))
        assert res.state == "ok", (k, res.reason)
        if res.keyframe is not None:
            kf_frames.append(k)
        # the tracker's world is the first camera
        T_ref = se3_inverse(T_true[0]) @ T_true[k]
        dR = res.T_w_c[:3, :3].T @ T_ref[:3, :3]
        angle = math.degrees(math.acos(min(1.0, (np.trace(dR) - 1.0) / 2.0)))
        assert angle < 0.2, (k, angle)
        assert np.linalg.norm(res.T_w_c[:3, 3] - T_ref[:3, 3]) < 0.02, k
        assert res.num_inliers >= TrackingConfig().min_inliers_ok
        if k > 0:  # tracked by PnP: a symmetric positive-definite pose covariance of plausible size
            C = res.covariance
            assert C is not None and np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0.0
            assert 1e-5 < math.sqrt(np.trace(C[3:, 3:])) < 0.02, k
    # keyframes: the first frame, then at least every kf_max_interval_s (0.5 s = 5 frames)
    assert kf_frames[0] == 0
    assert max(np.diff(kf_frames)) <= 5
    assert tracker.losses == 0 and tracker.segments == 1


def test_unrelated_frames_are_lost_then_tracking_restarts_in_the_same_world(
    observations: tuple[np.ndarray, list[PointObservations], np.ndarray],
) -> None:
    _truth, obs, desc = observations
    rng = np.random.default_rng(7)
    cfg = TrackingConfig()
    tracker = Tracker(CAM, cfg)
    for k in range(10):
        tracker.track(_frame(k, obs[k], desc, rng))
    junk_rng = np.random.default_rng(8)
    for j in range(cfg.max_lost_frames):
        n = 300
        uv = junk_rng.uniform([0, 0], [639, 479], (n, 2))
        junk = _features(uv, junk_rng.integers(0, 256, (n, 32), dtype=np.uint8))
        res = tracker.track(_obs(10 + j, junk, junk_rng.uniform(1.0, 5.0, n)))
        if j < cfg.max_lost_frames - 1:
            assert res.state == "lost" and res.reason.startswith("PnP failed")
    # the last junk frame re-initialised the map at the motion model's prediction: same world, segment 1
    assert res.state == "ok" and res.reason == "re-initialised after loss" and not res.new_segment
    assert tracker.losses == 1 and tracker.segments == 1


# --- another sensor's prediction (the IMU's) ---------------------------------------------------------------


def _turned(T_w_c: np.ndarray, yaw: float) -> np.ndarray:
    """T_w_c turned by ``yaw`` [rad] about W's vertical (z), in place: a fast turn of the camera."""
    T = T_w_c.copy()
    T[:3, :3] = so3_exp(np.array([0.0, 0.0, yaw])) @ T[:3, :3]
    return T


def test_a_fast_turn_is_tracked_with_the_predicted_rotation_and_lost_without(
    observations: tuple[np.ndarray, list[PointObservations], np.ndarray],
) -> None:
    """Frame 10 turns 0.3 rad (150 px at f = 500) beyond the path in one frame: the constant-velocity model
    searches 150 px off and loses it; a gyroscope-like prediction (the true rotation, the motion model's
    position) puts every search window on it."""
    T_true, _obs, desc = observations
    world = make_room_world(seed=5, n_boxes=3, n_landmarks=6000, keep_out_xy=_path(40)[:, :2, 3])
    T_fast = T_true[:12].copy()
    T_fast[10:] = [_turned(T, 0.3) for T in T_fast[10:]]
    obs = observe_trajectory(
        CAM, T_fast, np.arange(12) * DT_NS, world, ObservationModel(sigma_px=0.5), np.random.default_rng(9)
    )
    for with_prediction in (False, True):
        rng = np.random.default_rng(10)
        tracker = Tracker(CAM)
        for k in range(10):
            assert tracker.track(_frame(k, obs[k], desc, rng)).state == "ok"
        T_w0 = se3_inverse(T_fast[0])  # the tracker's world is the first camera
        guess = None
        if with_prediction:
            last = tracker.last_T_w_c
            assert last is not None
            guess = last @ (se3_inverse(T_true[9]) @ T_true[10])  # the path's step ...
            guess[:3, :3] = (T_w0 @ T_fast[10])[:3, :3]  # ... with the gyroscope's rotation
        res = tracker.track(_frame(10, obs[10], desc, rng), guess)
        if not with_prediction:
            assert res.state == "lost" and res.reason.startswith("PnP failed"), res.reason
            continue
        assert res.state == "ok", res.reason
        T_ref = T_w0 @ T_fast[10]
        assert np.linalg.norm(res.T_w_c[:3, 3] - T_ref[:3, 3]) < 0.02
        assert np.linalg.norm(so3_log(res.T_w_c[:3, :3].T @ T_ref[:3, :3])) < math.radians(0.2)


def test_frames_without_images_are_placed_at_the_prediction_and_the_map_goes_on(
    observations: tuple[np.ndarray, list[PointObservations], np.ndarray],
) -> None:
    """Frames 10-19 have no features (a black camera): with a prediction they are reported at it as
    state inertial (no loss, no re-initialisation, no keyframe), and frame 20 is tracked against the
    landmarks of before; without one, they are lost and the tracker tries to re-initialise."""
    T_true, obs, desc = observations
    T_w0 = se3_inverse(T_true[0])
    nothing = _obs(0, _features(np.zeros((0, 2)), np.zeros((0, 32), np.uint8)))
    for with_prediction in (False, True):
        rng = np.random.default_rng(11)
        tracker = Tracker(CAM)
        for k in range(10):
            tracker.track(_frame(k, obs[k], desc, rng))
        old_landmarks = len(tracker.map)
        states = []
        for k in range(10, 20):
            guess = T_w0 @ T_true[k] if with_prediction else None
            black = FrameObservation(k, k * DT_NS, nothing.features, nothing.depth, nothing.u_right)
            res = tracker.track(black, guess)
            states.append(res.state)
            if with_prediction:
                assert res.keyframe is None and res.reason.startswith("predicted by the IMU")
                assert guess is not None and np.array_equal(res.T_w_c, guess)
                kf = tracker.map.keyframes[res.ref_kf_id]
                np.testing.assert_allclose(kf.T_w_c @ res.T_kf_c, guess, atol=1e-12)
        if not with_prediction:
            # lost, and each frame from the max_lost_frames-th on tries to re-initialise (it needs depth)
            assert set(states) == {"lost"} and tracker.losses == 10 - TrackingConfig().max_lost_frames + 1
            continue
        assert set(states) == {"inertial"} and tracker.losses == 0
        guess = T_w0 @ T_true[20]
        res = tracker.track(_frame(20, obs[20], desc, rng), guess)
        assert res.state == "ok" and res.reason == "tracked", res.reason
        assert res.keyframe is not None  # 1 s since the last keyframe
        seen_before = res.keyframe.landmark_ids[res.keyframe.landmark_ids < old_landmarks]
        assert len(seen_before) >= TrackingConfig().min_inliers_ok
        assert np.linalg.norm(res.T_w_c[:3, 3] - guess[:3, 3]) < 0.02
        assert tracker.losses == 0 and tracker.segments == 1


# --- placing a frame without a prior pose (relocalisation, loop verification) -------------------------------


def test_locate_places_a_frame_against_the_map_without_a_prior_pose(
    observations: tuple[np.ndarray, list[PointObservations], np.ndarray],
) -> None:
    T_true, obs, desc = observations
    rng = np.random.default_rng(7)
    tracker = Tracker(CAM)
    for k in range(20):
        tracker.track(_frame(k, obs[k], desc, rng))
    # frame 30 from nowhere: the tracker never saw frames 20-29, and locate gets no pose to start from
    frame = _frame(30, obs[30], desc, rng)
    located = tracker.locate(frame, tracker.map.ids_alive(), 20, 15, 50)
    assert located is not None
    T_ref = se3_inverse(T_true[0]) @ T_true[30]
    assert np.linalg.norm(located.T_w_c[:3, 3] - T_ref[:3, 3]) < 0.02
    assert math.degrees(np.linalg.norm(so3_log(located.T_w_c[:3, :3].T @ T_ref[:3, :3]))) < 0.2
    assert len(located.landmark_ids) >= 50 and located.num_inliers <= located.num_matches
    # a frame of other descriptors (another place) is not placed
    other = _obs(31, _features(obs[30].pixels, rng.integers(0, 256, (len(obs[30]), 32), dtype=np.uint8)))
    assert tracker.locate(other, tracker.map.ids_alive(), 20, 15, 50) is None
