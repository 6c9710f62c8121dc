"""VisualBackend on synthetic scenes with known truth, fed keyframe by keyframe as the frontend would.

The scene: random landmarks in a corridor in front of a camera that moves forward with a gentle sway.
Observations are projected with our CameraModel (radtan distortion for mono), with Gaussian pixel noise;
pose guesses are the truth perturbed (the first one exact: it is the world frame); landmark guesses are
triangulated from the noisy measurements at the guessed poses (stereo, RGB-D) or the truth perturbed in
proportion to depth (mono). A few landmarks are outliers: mismatches in every keyframe after their
first two sightings.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import gtsam
import numpy as np
import pytest
from numpy.typing import NDArray

from slam_service.backend.bundle_adjustment import bundle_adjust
from slam_service.backend.smoother import DEPTH_LANDMARK_RELINEARIZE_M, BackendError, VisualBackend
from slam_service.config import BackendConfig, BundleAdjustmentConfig
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.geometry.lie import se3_exp, se3_inverse, transform_points
from slam_service.messages import KeyframeMsg, Rig

FloatArray = NDArray[np.float64]

W, H, F, CU, CV = 640, 480, 450.0, 319.5, 239.5
RADTAN = RadTan(k1=-0.25, k2=0.07, p1=0.0008, p2=-0.0005)


@dataclass
class Scene:
    rig: Rig
    msgs: list[KeyframeMsg]
    T_true: FloatArray  # (K, 4, 4)
    P_true: FloatArray  # (N, 3) indexed by landmark id
    outliers: set[int]


def _rig(sensor: str) -> Rig:
    if sensor == "mono":
        return Rig("mono", CameraModel(W, H, F, F, CU, CV, distortion=RADTAN))
    # stereo: a 12 cm rectified pair; RGB-D: a virtual 8 cm baseline (u_right = u - fu b / depth).
    return Rig("stereo", CameraModel(W, H, F, F, CU, CV), baseline=0.12 if sensor == "stereo" else 0.08)


def simulate(
    sensor: str,
    n_kf: int = 30,
    max_obs: int = 100,
    seed: int = 0,
    sigma_px: float = 0.7,
    n_outliers: int = 6,
    step: float = 0.25,
) -> Scene:
    """Keyframe messages of a forward-moving camera (see the module docstring)."""
    rng = np.random.default_rng(seed)
    rig = _rig(sensor)
    cam = CameraModel(W, H, F, F, CU, CV, distortion=RADTAN if sensor == "mono" else None)
    T_true = np.empty((n_kf, 4, 4))
    for k in range(n_kf):
        T = se3_exp(np.array([0.0, 0.0, 0.0, 0.02 * np.sin(0.07 * k), 0.1 * np.sin(0.05 * k), 0.0]))
        T[:3, 3] = [0.5 * np.sin(0.06 * k), 0.1 * np.sin(0.04 * k), step * k]
        T_true[k] = T
    n_lm = int(40 * n_kf + 400)
    z_far = step * n_kf + 8.0
    P = np.column_stack(
        [rng.uniform(-5, 5, n_lm), rng.uniform(-2.5, 2.5, n_lm), rng.uniform(1.5, z_far, n_lm)]
    )
    max_range = 6.0 if sensor == "rgbd" else 10.0
    baseline = rig.baseline
    # Pose guesses, as tracking gives them: the truth with a drift (a random walk of ~0.2 deg and ~1 cm
    # per keyframe) and a jitter (~0.3 deg, ~1 cm). The first keyframe is exact (it is the world frame);
    # mono, the second too: the frontend's two-view initialisation sets the scale.
    T_guess = T_true.copy()
    drift = np.eye(4)
    for k in range(2 if sensor == "mono" else 1, n_kf):
        drift = drift @ se3_exp(rng.normal(0.0, [0.003, 0.003, 0.003, 0.006, 0.006, 0.006]))
        T_guess[k] = T_true[k] @ drift @ se3_exp(rng.normal(0.0, [0.005, 0.005, 0.005, 0.006, 0.006, 0.006]))
    known: set[int] = set()
    first_seen: dict[
        int, tuple[int, FloatArray, float]
    ] = {}  # mono: the first sighting, kept for triangulation
    sightings: dict[int, int] = {}
    period = max(1, n_kf // max(1, n_outliers + 1))
    outliers: set[int] = set()
    msgs: list[KeyframeMsg] = []
    for k in range(n_kf):
        p_c = transform_points(se3_inverse(T_true[k]), P)
        uv_true, valid = cam.project(p_c)
        valid &= (p_c[:, 2] > 0.8) & (p_c[:, 2] < max_range)
        idx = np.flatnonzero(valid)
        # The frontend keeps tracking what it knows and fills up with new points, nearest first.
        tracked = np.array([i for i in idx.tolist() if i in known or i in first_seen], dtype=np.int64)
        fresh = np.setdiff1d(idx, tracked)
        fresh = fresh[np.argsort(p_c[fresh, 2], kind="stable")]
        idx = np.sort(np.concatenate([tracked[:max_obs], fresh[: max(0, max_obs - tracked.size)]]))
        uv = uv_true[idx] + rng.normal(0.0, sigma_px, (idx.size, 2))
        z = p_c[idx, 2]
        if sensor == "stereo":
            u_right = uv_true[idx, 0] - F * baseline / z + rng.normal(0.0, sigma_px, idx.size)
        elif sensor == "rgbd":
            depth = z + rng.normal(0.0, 1.5e-3 * z**2)  # Kinect-like depth noise
            u_right = uv[:, 0] - F * baseline / depth
        else:
            u_right = np.full(idx.size, np.nan)
        for i in idx.tolist():
            sightings[i] = sightings.get(i, 0) + 1
        # Outliers: every `period` keyframes one well-tracked landmark turns into a mismatch for good.
        if k % period == period // 2 and len(outliers) < n_outliers:
            grown = [i for i in idx.tolist() if sightings[i] >= 3 and i not in outliers]
            if grown:
                outliers.add(grown[len(grown) // 2])
        for row, i in enumerate(idx.tolist()):
            if i in outliers:
                a = rng.uniform(0.0, 2.0 * np.pi)
                uv[row] += rng.uniform(12.0, 30.0) * np.array([np.cos(a), np.sin(a)])
                if sensor != "mono":
                    u_right[row] = uv[row, 0] - (uv_true[i, 0] - u_right[row])
        new_ids: list[int] = []
        new_p: list[FloatArray] = []
        earlier: dict[int, tuple[list[int], list[FloatArray], list[float]]] = {}
        ids_out: list[int] = []
        rows_out: list[int] = []
        for row, i in enumerate(idx.tolist()):
            if i in known:
                ids_out.append(i)
                rows_out.append(row)
            elif sensor == "mono":
                if i not in first_seen:
                    first_seen[i] = (k, uv[row], float("nan"))
                    continue  # one ray: the frontend waits for a second keyframe to triangulate
                k0, uv0, _ = first_seen.pop(i)
                known.add(i)
                new_ids.append(i)
                depth_err = rng.normal(0.0, 0.03) * (P[i] - T_true[k, :3, 3])
                new_p.append(P[i] + depth_err + rng.normal(0.0, 0.01, 3))
                e = earlier.setdefault(k0, ([], [], []))
                e[0].append(i)
                e[1].append(uv0)
                e[2].append(float("nan"))
                ids_out.append(i)
                rows_out.append(row)
            else:
                known.add(i)
                new_ids.append(i)
                # Triangulated from this keyframe's (noisy) stereo measurement at the guessed pose.
                zz = F * baseline / (uv[row, 0] - u_right[row])
                x_c = np.array([(uv[row, 0] - CU) / F * zz, (uv[row, 1] - CV) / F * zz, zz])
                new_p.append(transform_points(T_guess[k], x_c))
                ids_out.append(i)
                rows_out.append(row)
        rows = np.array(rows_out, dtype=np.int64)
        msgs.append(
            KeyframeMsg(
                kf_id=100 + k,
                t_ns=1_000_000_000 + k * 200_000_000,
                T_w_c=T_guess[k].copy(),
                landmark_ids=np.array(ids_out, dtype=np.int64),
                uv=uv[rows].reshape(-1, 2),
                u_right=u_right[rows].reshape(-1),
                new_landmark_ids=np.array(new_ids, dtype=np.int64),
                new_landmark_p_w=np.array(new_p).reshape(-1, 3),
                earlier_observations=tuple(
                    (100 + k0, np.array(e[0], dtype=np.int64), np.array(e[1]), np.array(e[2]))
                    for k0, e in sorted(earlier.items())
                ),
            )
        )
    return Scene(rig=rig, msgs=msgs, T_true=T_true, P_true=P, outliers=outliers)


# --- helpers -----------------------------------------------------------------------------------------------


def run(scene: Scene, config: BackendConfig | None = None) -> tuple[VisualBackend, list]:
    backend = VisualBackend(scene.rig, config or BackendConfig())
    updates = [backend.add_keyframe(m) for m in scene.msgs]
    return backend, updates


def mean_position_error(T: FloatArray, T_true: FloatArray) -> float:
    """Mean distance between camera centres; the gauge is fixed by the first-pose prior, so no alignment."""
    return float(np.linalg.norm(T[:, :3, 3] - T_true[:, :3, 3], axis=1).mean())


def landmark_guesses(scene: Scene) -> dict[int, FloatArray]:
    return {
        j: p for m in scene.msgs for j, p in zip(m.new_landmark_ids.tolist(), m.new_landmark_p_w, strict=True)
    }


def sim3_align(A: FloatArray, B: FloatArray) -> FloatArray:
    """Umeyama: s R A + t closest to B (N, 3); returns the aligned A."""
    ma, mb = A.mean(0), B.mean(0)
    a, b = A - ma, B - mb
    U, S, Vt = np.linalg.svd(b.T @ a / len(A))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / a.var(0).sum()
    return (s * (R @ a.T)).T + mb


# --- accuracy against the truth ----------------------------------------------------------------------------


@pytest.mark.parametrize("sensor", ["mono", "stereo", "rgbd"])
def test_estimate_beats_the_guesses_and_removes_the_outliers(sensor: str) -> None:
    scene = simulate(sensor, n_kf=30, seed=1)
    assert len(scene.outliers) == 6
    backend, updates = run(scene)
    assert all(u.status == "ok" for u in updates)
    kf_ids, T = backend.keyframe_poses()
    assert kf_ids.tolist() == [m.kf_id for m in scene.msgs]
    T_guess = np.array([m.T_w_c for m in scene.msgs])
    err, err_guess = mean_position_error(T, scene.T_true), mean_position_error(T_guess, scene.T_true)
    assert err < 0.75 * err_guess, (err, err_guess)
    # The first keyframe is the world frame: the gauge prior holds it.
    np.testing.assert_allclose(T[0], scene.T_true[0], atol=1e-3)
    # Shape of the trajectory, free of the gauge: the Sim(3)-aligned error improves too.
    assert np.linalg.norm(
        sim3_align(T[:, :3, 3], scene.T_true[:, :3, 3]) - scene.T_true[:, :3, 3], axis=1
    ).mean() < (
        np.linalg.norm(
            sim3_align(T_guess[:, :3, 3], scene.T_true[:, :3, 3]) - scene.T_true[:, :3, 3], axis=1
        ).mean()
    )
    lm_ids, P = backend.landmarks()
    guesses = landmark_guesses(scene)
    P_guess = np.array([guesses[j] for j in lm_ids.tolist()])
    lm_err = np.linalg.norm(P - scene.P_true[lm_ids], axis=1)
    lm_err_guess = np.linalg.norm(P_guess - scene.P_true[lm_ids], axis=1)
    assert np.median(lm_err) < np.median(lm_err_guess)
    removed = set(np.concatenate([u.removed_landmark_ids for u in updates]).tolist())
    assert scene.outliers <= removed
    assert removed == set(backend.removed_landmark_ids().tolist())
    assert not removed & set(lm_ids.tolist())
    assert len(removed - scene.outliers) <= 0.02 * len(guesses)  # few good landmarks lost


def test_mono_factors_use_the_distortion() -> None:
    # The same mono scene with the distortion left out of the rig: the structure bends to explain the
    # pixels (the cost barely changes) but the trajectory is several times worse.
    scene = simulate("mono", n_kf=12, seed=2, n_outliers=0)
    good, _ = run(scene)
    bad, _ = run(replace(scene, rig=replace(scene.rig, camera=replace(scene.rig.camera, distortion=None))))
    err_good = mean_position_error(good.keyframe_poses()[1], scene.T_true)
    err_bad = mean_position_error(bad.keyframe_poses()[1], scene.T_true)
    assert err_bad > 3.0 * err_good, (err_good, err_bad)


# --- the window ----------------------------------------------------------------------------------------------


def test_active_problem_stays_bounded() -> None:
    scene = simulate("stereo", n_kf=60, max_obs=60, seed=3, n_outliers=0)
    lag = 5
    backend = VisualBackend(scene.rig, BackendConfig(lag=lag))
    sizes = []
    for i, m in enumerate(scene.msgs):
        u = backend.add_keyframe(m)
        assert u.kf_ids.tolist() == [m.kf_id for m in scene.msgs[max(0, i - lag + 1) : i + 1]]
        sizes.append(backend.window_size())
    n_vars = np.array([s[0] for s in sizes])
    n_factors = np.array([s[1] for s in sizes])
    # Once the window is full the problem no longer grows with the run.
    assert n_vars[40:].max() <= 1.25 * n_vars[10:20].max()
    assert n_factors[40:].max() <= 1.25 * n_factors[10:20].max()
    # The oracle: iSAM2 without a lag keeps every variable.
    full, _ = run(replace(scene, msgs=scene.msgs[:30]), BackendConfig(lag=1000))
    assert full.window_size()[0] > 2 * n_vars[20:30].max()


@pytest.mark.parametrize(
    ("sensor", "factor", "window"), [("mono", 1.5, 6), ("mono", 1.0, 4), ("stereo", 1.5, 4)]
)
def test_a_mono_window_is_longer_by_its_factor(sensor: str, factor: float, window: int) -> None:
    scene = simulate(sensor, n_kf=14, max_obs=60, seed=3, n_outliers=0)
    backend = VisualBackend(scene.rig, BackendConfig(lag=4, mono_lag_factor=factor))
    assert backend.window_lag == window
    for i, m in enumerate(scene.msgs):
        u = backend.add_keyframe(m)
        assert u.kf_ids.tolist() == [m.kf_id for m in scene.msgs[max(0, i - window + 1) : i + 1]]
    seconds = BackendConfig(lag_unit="seconds", lag=0.9, mono_lag_factor=factor)
    assert VisualBackend(scene.rig, seconds).window_lag == pytest.approx(
        0.9 * (factor if sensor == "mono" else 1)
    )


def test_landmarks_are_marginalised_after_their_last_observer() -> None:
    scene = simulate("stereo", n_kf=25, max_obs=60, seed=4, n_outliers=0)
    lag = 4
    backend = VisualBackend(scene.rig, BackendConfig(lag=lag))
    seen_in: dict[int, list[int]] = {}
    for i, m in enumerate(scene.msgs):
        u = backend.add_keyframe(m)
        for j in m.landmark_ids.tolist():
            seen_in.setdefault(j, []).append(i)
        window = set(range(max(0, i - lag + 1), i + 1))
        active = set(u.landmark_ids.tolist())
        map_ids = set(backend.landmarks()[0].tolist())
        for j in map_ids:
            assert (j in active) == bool(window & set(seen_in[j])), (i, j)
    # Some active landmarks were first seen by a keyframe that has left the window: their timestamps moved.
    assert any(seen_in[j][0] < len(scene.msgs) - lag for j in u.landmark_ids.tolist())


def test_lag_in_seconds() -> None:
    scene = simulate("stereo", n_kf=15, max_obs=40, seed=5, n_outliers=0)  # keyframes 0.2 s apart
    backend = VisualBackend(scene.rig, BackendConfig(lag_unit="seconds", lag=0.9))
    for m in scene.msgs:
        u = backend.add_keyframe(m)
    assert u.kf_ids.tolist() == [m.kf_id for m in scene.msgs[-5:]]


# --- determinism and agreement with batch -----------------------------------------------------------------


def test_same_input_gives_the_same_output_bit_for_bit() -> None:
    scene = simulate("stereo", n_kf=15, max_obs=60, seed=6)
    _, a = run(scene)
    _, b = run(scene)
    for ua, ub in zip(a, b, strict=True):
        for name in ("kf_ids", "T_w_c", "landmark_ids", "landmark_p_w", "removed_landmark_ids"):
            assert np.array_equal(getattr(ua, name), getattr(ub, name)), name
        assert ua.status == ub.status


def test_landmarks_measured_in_depth_relinearize_at_a_coarser_threshold() -> None:
    stereo, mono = simulate("stereo", n_kf=3, seed=1).rig, simulate("mono", n_kf=3, seed=1).rig
    assert VisualBackend(stereo).landmark_relinearize_threshold == DEPTH_LANDMARK_RELINEARIZE_M == 0.1
    assert (
        VisualBackend(mono, BackendConfig(relinearize_threshold=0.02)).landmark_relinearize_threshold == 0.02
    )
    given = BackendConfig(relinearize_threshold_landmark=0.005)
    assert VisualBackend(stereo, given).landmark_relinearize_threshold == 0.005
    # what iSAM2 is given: gtsam prints its parameters, the thresholds per symbol character
    text = str(VisualBackend(stereo, BackendConfig(relinearize_threshold=0.02)).isam.smoother.params())
    assert "'l' -> [0.1 0.1 0.1 ]" in text and "'x' -> [0.02 0.02 0.02 0.02 0.02 0.02 ]" in text


@pytest.mark.parametrize("sensor", ["stereo", "mono"])
def test_isam2_agrees_with_batch_lm_on_the_same_graph(sensor: str) -> None:
    scene = simulate(sensor, n_kf=12, max_obs=60, seed=7, n_outliers=0)
    # No marginalisation (lag > run), and relinearization tight enough for iSAM2 to reach the optimum.
    config = BackendConfig(lag=100, relinearize_threshold=0.001, relinearize_threshold_landmark=0.001)
    backend, updates = run(scene, config)
    assert all(u.status == "ok" for u in updates)
    problem = backend.map_problem()
    # The batch graph is the smoother's: the same error at the same values (gtsam evaluates both).
    from slam_service.backend.bundle_adjustment import build_graph
    from slam_service.backend.factors import FactorBuilder

    graph, values = build_graph(problem, FactorBuilder(scene.rig, config))
    assert graph.size() == backend.window_size()[1]
    assert graph.error(values) == pytest.approx(backend.window_error(), rel=1e-9)
    # LM from the frontend's guesses reaches the same optimum.
    guesses = landmark_guesses(scene)
    start = replace(
        problem,
        T_w_c=np.array([m.T_w_c for m in scene.msgs]),
        landmark_p_w=np.array([guesses[j] for j in problem.landmark_ids.tolist()]),
    )
    lm = bundle_adjust(start, scene.rig, config)
    assert lm.status == "ok" and lm.cost_after < 0.1 * lm.cost_before
    assert backend.window_error() == pytest.approx(lm.cost_after, rel=2e-3)
    np.testing.assert_allclose(lm.T_w_c[:, :3, 3], problem.T_w_c[:, :3, 3], atol=2e-3)
    depth = np.linalg.norm(problem.landmark_p_w - scene.T_true[0, :3, 3], axis=1)
    assert np.median(np.linalg.norm(lm.landmark_p_w - problem.landmark_p_w, axis=1) / depth) < 1e-3


def test_final_bundle_adjustment_after_a_windowed_run() -> None:
    scene = simulate("stereo", n_kf=30, max_obs=60, seed=8)
    backend, _ = run(scene, BackendConfig(lag=5))
    problem = backend.map_problem()
    assert problem.kf_ids.size == 30 and set(problem.landmark_ids.tolist()) == set(
        backend.landmarks()[0].tolist()
    )
    for method in ("lm", "gn", "dogleg"):
        config = BackendConfig(bundle_adjustment=BundleAdjustmentConfig(method=method))
        result = bundle_adjust(problem, scene.rig, config)
        assert result.status == "ok" and result.method == method
        assert result.cost_after <= result.cost_before
        assert result.rms_px_after <= result.rms_px_before
        assert mean_position_error(result.T_w_c, scene.T_true) < mean_position_error(
            np.array([m.T_w_c for m in scene.msgs]), scene.T_true
        )


# --- admission ---------------------------------------------------------------------------------------------


def test_stereo_landmark_enters_with_one_observation() -> None:
    scene = simulate("stereo", n_kf=1, max_obs=50, seed=9, n_outliers=0)
    _, (u,) = run(scene)
    assert set(u.landmark_ids.tolist()) == set(scene.msgs[0].new_landmark_ids.tolist())
    np.testing.assert_allclose(u.T_w_c[0], scene.T_true[0], atol=1e-6)


def test_mono_landmark_waits_for_parallax() -> None:
    rig = _rig("mono")
    cam = CameraModel(W, H, F, F, CU, CV, distortion=RADTAN)
    rng = np.random.default_rng(10)
    P = np.column_stack([rng.uniform(-2, 2, 40), rng.uniform(-1.5, 1.5, 40), rng.uniform(4, 8, 40)])
    T0 = np.eye(4)
    T1 = se3_exp(np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0]))  # rotated about the same centre: no parallax
    T2 = T0.copy()
    T2[:3, 3] = [0.4, 0.0, 0.0]  # a baseline of 0.4 m: ~3-6 degrees
    backend = VisualBackend(rig)

    def msg(k: int, T: FloatArray, new: bool) -> KeyframeMsg:
        uv, valid = cam.project(transform_points(se3_inverse(T), P))
        assert valid.all()
        ids = np.arange(40, dtype=np.int64)
        return KeyframeMsg(
            kf_id=k,
            t_ns=k + 1,
            T_w_c=T,
            landmark_ids=ids,
            uv=uv,
            u_right=np.full(40, np.nan),
            new_landmark_ids=ids if new else np.zeros(0, dtype=np.int64),
            new_landmark_p_w=P if new else np.zeros((0, 3)),
        )

    assert backend.add_keyframe(msg(0, T0, True)).landmark_ids.size == 0
    assert backend.add_keyframe(msg(1, T1, False)).landmark_ids.size == 0  # two rays, no parallax
    u = backend.add_keyframe(msg(2, T2, False))
    assert u.landmark_ids.tolist() == list(range(40))
    np.testing.assert_allclose(u.landmark_p_w, P, atol=1e-3)  # exact pixels: the truth
    # The scale prior is on the first baseline that exists (keyframes 0 and 2, 0.4 m), not 0 -> 1.
    np.testing.assert_allclose(u.T_w_c[:, :3, 3], [T0[:3, 3], T1[:3, 3], T2[:3, 3]], atol=1e-3)


# --- bad input and recovery --------------------------------------------------------------------------------


def _bad(msg: KeyframeMsg, what: str) -> KeyframeMsg:
    if what == "nan uv":
        uv = msg.uv.copy()
        uv[3, 1] = np.nan
        return replace(msg, uv=uv)
    if what == "nan pose":
        T = msg.T_w_c.copy()
        T[0, 3] = np.nan
        return replace(msg, T_w_c=T)
    if what == "nan guess":
        p = msg.new_landmark_p_w.copy()
        p[0, 0] = np.nan
        return replace(msg, new_landmark_p_w=p)
    if what == "inf u_right":
        ur = msg.u_right.copy()
        ur[0] = np.inf
        return replace(msg, u_right=ur)
    if what == "non-rigid pose":
        T = msg.T_w_c.copy()
        T[:3, :3] *= 1.01
        return replace(msg, T_w_c=T)
    if what == "duplicate landmark":
        ids = msg.landmark_ids.copy()
        ids[1] = ids[0]
        return replace(msg, landmark_ids=ids)
    if what == "unknown landmark":
        ids = msg.landmark_ids.copy()
        ids[0] = 10**9
        return replace(msg, landmark_ids=ids)
    if what == "duplicate keyframe":
        return replace(msg, kf_id=100)
    if what == "time backwards":
        return replace(msg, t_ns=0)
    if what == "shape":
        return replace(msg, uv=msg.uv[:-1])
    if what == "new not observed":
        return replace(msg, new_landmark_ids=np.array([10**9]), new_landmark_p_w=np.zeros((1, 3)))
    raise AssertionError(what)


@pytest.mark.parametrize(
    "what",
    [
        "nan uv",
        "nan pose",
        "nan guess",
        "inf u_right",
        "non-rigid pose",
        "duplicate landmark",
        "unknown landmark",
        "duplicate keyframe",
        "time backwards",
        "shape",
        "new not observed",
    ],
)
def test_bad_keyframes_are_rejected_before_gtsam(what: str) -> None:
    scene = simulate("stereo", n_kf=4, max_obs=30, seed=11, n_outliers=0)
    backend = VisualBackend(scene.rig)
    for m in scene.msgs[:2]:
        backend.add_keyframe(m)
    before = backend.estimate()
    with pytest.raises(BackendError):
        backend.add_keyframe(_bad(scene.msgs[2], what))
    after = backend.estimate()
    assert np.array_equal(before.T_w_c, after.T_w_c) and np.array_equal(
        before.landmark_ids, after.landmark_ids
    )
    # The run goes on with the good keyframe.
    assert backend.add_keyframe(scene.msgs[2]).status == "ok"
    assert isinstance(BackendError("x"), ValueError)


def test_duplicate_new_landmark_and_mono_u_right_are_rejected() -> None:
    scene = simulate("stereo", n_kf=3, max_obs=30, seed=12, n_outliers=0)
    backend = VisualBackend(scene.rig)
    backend.add_keyframe(scene.msgs[0])
    m = scene.msgs[1]
    again = np.setdiff1d(scene.msgs[0].new_landmark_ids, m.landmark_ids)[:1]
    assert again.size == 1
    dup = replace(
        m,
        landmark_ids=np.concatenate([m.landmark_ids, again]),
        uv=np.concatenate([m.uv, m.uv[:1]]),
        u_right=np.concatenate([m.u_right, m.u_right[:1]]),
        new_landmark_ids=np.concatenate([m.new_landmark_ids, again]),
        new_landmark_p_w=np.concatenate([m.new_landmark_p_w, np.zeros((1, 3))]),
    )
    with pytest.raises(BackendError, match="already exists"):
        backend.add_keyframe(dup)
    mono = VisualBackend(_rig("mono"))
    with pytest.raises(BackendError, match="NaN for a mono rig"):
        mono.add_keyframe(scene.msgs[0])


def test_landmarks_behind_the_camera_are_removed_not_fatal() -> None:
    scene = simulate("stereo", n_kf=8, max_obs=50, seed=13, n_outliers=0)
    backend = VisualBackend(scene.rig)
    for m in scene.msgs[:4]:
        backend.add_keyframe(m)
    m = scene.msgs[4]
    # A new landmark whose guess lies behind the camera, and an existing one moved behind it.
    new_j = int(m.new_landmark_ids[0])
    p_new = m.new_landmark_p_w.copy()
    p_new[0] = transform_points(m.T_w_c, np.array([0.1, 0.0, -3.0]))
    m_bad = replace(m, new_landmark_p_w=p_new)
    u = backend.add_keyframe(m_bad)
    assert new_j in u.removed_landmark_ids.tolist() and u.status == "ok"
    m5 = scene.msgs[5]
    old_j = int(next(j for j in m5.landmark_ids.tolist() if j in set(u.landmark_ids.tolist())))
    T_flipped = m5.T_w_c @ se3_exp(np.array([0.0, np.pi, 0.0, 0.0, 0.0, 0.0]))  # looks backwards
    with pytest.raises(BackendError):
        backend.add_keyframe(replace(m5, T_w_c=T_flipped[:3]))  # malformed pose: shape
    u5 = backend.add_keyframe(replace(m5, T_w_c=T_flipped))
    assert old_j in u5.removed_landmark_ids.tolist()
    assert np.all(np.isfinite(u5.T_w_c)) and np.all(np.isfinite(u5.landmark_p_w))
    for m in scene.msgs[6:]:
        assert np.all(np.isfinite(backend.add_keyframe(m).T_w_c))


class _FailingSmoother:
    """Stands in for gtsam's smoother and raises like gtsam does on its next ``fail`` updates."""

    def __init__(self, inner: gtsam.IncrementalFixedLagSmoother, fail: int, key: int | None = None) -> None:
        self.inner, self.fail, self.key = inner, fail, key

    def update(self, *args: Any) -> object:
        if self.fail > 0:
            self.fail -= 1
            near = f"\nnear variable {self.key} (Symbol: x)" if self.key is not None else ""
            raise RuntimeError(f"\nIndeterminate linear system detected while working{near}\nThrown when ...")
        return self.inner.update(*args)

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


def test_a_runtime_error_from_gtsam_is_recovered_by_rebuilding(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = simulate("stereo", n_kf=20, max_obs=60, seed=14)
    backend = VisualBackend(scene.rig)
    updates = [backend.add_keyframe(m) for m in scene.msgs[:8]]
    backend.isam.smoother = _FailingSmoother(backend.isam.smoother, fail=1)  # type: ignore[assignment]
    u = backend.add_keyframe(scene.msgs[8])
    assert "gtsam raised" in u.status and "rebuilt from the current estimate" in u.status
    assert u.kf_ids.tolist() == [m.kf_id for m in scene.msgs[:9]]

    def failing_smoothers(n: int, key: int | None) -> None:
        """The next n smoothers the backend builds raise on their first update, naming ``key``."""
        made: list[int] = []
        real = backend.isam.new_smoother

        def factory() -> object:
            made.append(1)
            return _FailingSmoother(real(), fail=1 if len(made) <= n else 0, key=key)

        monkeypatch.setattr(backend.isam, "new_smoother", factory)

    # The rebuilt smoother fails too, naming a landmark: that landmark is dropped and reported.
    j = int(u.landmark_ids[0])
    key = gtsam.symbol("l", j)
    backend.isam.smoother = _FailingSmoother(backend.isam.smoother, fail=1, key=key)  # type: ignore[assignment]
    failing_smoothers(1, key)
    u = backend.add_keyframe(scene.msgs[9])
    assert f"without landmark {j}" in u.status and j in u.removed_landmark_ids.tolist()
    assert j not in u.landmark_ids.tolist()
    # Every rebuild fails, naming nothing: the window keeps its poses and the run goes on.
    backend.isam.smoother = _FailingSmoother(backend.isam.smoother, fail=1)  # type: ignore[assignment]
    failing_smoothers(1, None)
    u = backend.add_keyframe(scene.msgs[10])
    assert "poses only" in u.status and u.landmark_ids.size == 0
    monkeypatch.undo()
    updates += [backend.add_keyframe(m) for m in scene.msgs[11:]]
    assert updates[-1].status == "ok" and updates[-1].landmark_ids.size > 0
    _, T = backend.keyframe_poses()
    T_guess = np.array([m.T_w_c for m in scene.msgs])
    assert mean_position_error(T, scene.T_true) < mean_position_error(T_guess, scene.T_true)


def test_gtsam_failure_without_regularisation_does_not_end_the_run() -> None:
    # Without the landmark depth prior and with zero-parallax admission, gtsam's Cholesky meets
    # depth-free landmarks and raises IndeterminantLinearSystem (a RuntimeError): each time the backend
    # drops the landmark gtsam names and goes on.
    scene = simulate("mono", n_kf=30, seed=0)
    config = BackendConfig(
        landmark_prior_depth_ratio=0.0,
        min_parallax_deg=0.0,
        robust_threshold=1.345,
        keyframe_prior_min_observations=0,
    )
    backend, updates = run(scene, config)
    recovered = [u for u in updates if u.status != "ok"]
    assert recovered and all("Indeterminate linear system" in u.status for u in recovered)
    _, T = backend.keyframe_poses()
    assert np.all(np.isfinite(T)) and mean_position_error(T, scene.T_true) < 0.1


# --- the global map ------------------------------------------------------------------------------------------


def test_the_global_map_holds_every_observation_of_the_run() -> None:
    scene = simulate("stereo", n_kf=12, max_obs=60, seed=3)
    backend, _ = run(scene, BackendConfig(lag=4))
    gm = backend.global_map
    in_map = set(backend.landmarks()[0].tolist())
    # The oracle: what each keyframe observed, from the messages themselves.
    seen: dict[int, set[int]] = {m.kf_id: set(m.landmark_ids.tolist()) for m in scene.msgs}
    for m in scene.msgs:
        for k, ids, _, _ in m.earlier_observations:
            seen[int(k)] |= set(ids.tolist())
    assert list(gm.keyframes) == [m.kf_id for m in scene.msgs]  # every keyframe, not only the window's
    assert len(backend.window.keyframes) == 4
    for a in seen:
        assert set(gm.landmarks_of(a).tolist()) == seen[a] & in_map
        expected = {b: len(seen[a] & seen[b] & in_map) for b in seen if b != a}
        assert gm.covisible(a) == {b: n for b, n in expected.items() if n}
