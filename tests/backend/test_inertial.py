"""The inertial window (backend/inertial.py with window.py): what enters when the IMU is switched on,
what leaves with a keyframe (its IMU factor, velocity and bias priors), the velocity and bias anchors of
the new oldest keyframe, the ordering groups, and the recovery's rebuild of the inertial part."""

from __future__ import annotations

import numpy as np
import pytest
from gtsam.symbol_shorthand import B, V, X

from slam_service.backend.factors import FactorBuilder
from slam_service.backend.factors.imu import GRAVITY_KEY
from slam_service.backend.factors.priors import PoseMeasurement
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import Batch
from slam_service.backend.inertial import InertialWindow
from slam_service.backend.inertial_init import InertialInit
from slam_service.backend.window import Window
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel
from slam_service.messages import ImuSample, Rig

CONFIG = BackendConfig()
T_B_C = np.array([[0.0, 0, 1, 0.05], [-1, 0, 0, 0], [0, -1, 0, 0.02], [0, 0, 0, 1]])
BUILDER = FactorBuilder(Rig("stereo", CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0), 0.1), CONFIG, T_B_C)
T0 = 1_000_000_000
DT = 100_000_000  # keyframes every 0.1 s, IMU at 200 Hz


def _samples(k: int) -> tuple[ImuSample, ...]:
    """The IMU of keyframe k's interval (k = 0: its own time): at rest with the cameras at T_w_c = I,
    so the body at R_w_b = R_c_b reads the reaction to gravity R_b_w (0, 0, g)."""
    start = T0 if k == 0 else T0 + (k - 1) * DT + 5_000_000
    f_b = T_B_C[:3, :3] @ np.array([0.0, 0.0, 9.81])
    return tuple(ImuSample(t, np.zeros(3), f_b) for t in range(start, T0 + k * DT + 1, 5_000_000))


def _init(K: int) -> InertialInit:
    nan3 = np.zeros(3)
    return InertialInit(
        np.eye(3), np.array([0, 0, -9.81]), np.zeros((K, 3)), nan3, nan3, 0.0, 3, 0.05, True, "ok"
    )


class _Run:
    """A window of 3 keyframes with the IMU switched on after keyframe 2; factors get ledger indices as
    a smoother would give them."""

    def __init__(self) -> None:
        self.window = Window(3, in_keyframes=True, mono=False)
        self.inertial = InertialWindow(BUILDER, CONFIG.imu, T_B_C)
        self.window.inertial = self.inertial
        self.map = GlobalMap()
        self.next_index = 0
        self.names: dict[int, tuple] = {}

    def commit(self, batch: Batch) -> None:
        idx = list(range(self.next_index, self.next_index + len(batch.names)))
        self.window.ledger.record(batch, idx)
        self.names.update(zip(idx, batch.names, strict=True))
        self.next_index += len(batch.names)

    def keyframe(self, k: int) -> Batch:
        w, ine, b = self.window, self.inertial, Batch()
        prev = next(reversed(w.keyframes), None)
        w.add_keyframe(k, T0 + k * DT)
        self.map.add_keyframe(k, T0 + k * DT, np.eye(4))
        ine.record(k, T0 + k * DT, _samples(k))
        if k == w.first_kf:
            b.add(BUILDER.pose_prior_kind, PoseMeasurement(k, np.eye(4), BUILDER.gauge_sigmas))
        if ine.active:
            ine.add_keyframe(b, k, prev, np.eye(4) if prev is not None else None)
        w.slide(b, BUILDER, self.map)
        self.commit(b)
        return b


@pytest.fixture
def run() -> _Run:
    r = _Run()
    for k in range(3):
        r.keyframe(k)
    r.commit(r.inertial.start(_init(3), [0, 1, 2], {k: np.array([0.1 * k, 0, 0]) for k in range(3)}))
    return r


def test_switching_on_adds_the_window_inertial_variables_and_factors(run: _Run) -> None:
    ledger = run.window.ledger
    for name in [("imu", 0, 1), ("imu", 1, 2), ("vprior", 0, 0), ("bprior", 0, 0), ("gprior", 0, 0)]:
        assert name in ledger
    assert ("vprior", 1, 0) not in ledger  # the others are held by their IMU factors
    assert set(run.inertial.velocity) == {0, 1, 2}
    # the IMU factor also constrains the gravity rotation
    assert ("imu", 1, 2) in ledger.names_on(GRAVITY_KEY)


def test_a_leaving_keyframe_takes_its_imu_factor_and_priors_and_the_next_is_anchored(run: _Run) -> None:
    ledger = run.window.ledger
    index = {n: i for i, n in run.names.items()}
    b = run.keyframe(3)  # keyframe 0 leaves
    removed = {run.names[i] for i in b.remove}
    assert {("imu", 0, 1), ("vprior", 0, 0), ("bprior", 0, 0), ("prior", 0, 0)} <= removed
    assert ("imu", 1, 2) not in removed and ("gprior", 0, 0) not in removed
    assert index[("imu", 0, 1)] in b.remove
    # keyframe 1 (now the oldest) is anchored in pose, velocity and bias, at its estimates
    assert {("anchor", 1, 0), ("vanchor", 1, 0), ("banchor", 1, 0)} <= set(b.names)
    vm, bm = run.inertial.anchors[1]
    assert np.allclose(vm.v_w, [0.1, 0.0, 0.0]) and vm.sigma == CONFIG.imu.anchor_velocity_sigma
    assert bm.sigma_accel == CONFIG.imu.anchor_accel_bias_sigma
    assert bm.sigma_gyro == CONFIG.imu.anchor_gyro_bias_sigma
    # the new keyframe came in with its IMU factor from keyframe 2
    assert ("imu", 2, 3) in b.names and ("imu", 2, 3) in ledger
    assert 0 not in run.inertial.velocity and 1 not in run.inertial.intervals
    # next: keyframe 1 leaves with its anchors, keyframe 2 is anchored
    b = run.keyframe(4)
    removed = {run.names[i] for i in b.remove}
    assert {("imu", 1, 2), ("vanchor", 1, 0), ("banchor", 1, 0), ("anchor", 1, 0)} <= removed
    assert {("vanchor", 2, 0), ("banchor", 2, 0)} <= set(b.names)
    assert not ledger.names_on(V(1)) and not ledger.names_on(B(1)) and not ledger.names_on(X(1))


def test_new_velocity_guess_is_the_imu_prediction(run: _Run) -> None:
    """At rest with gravity along -z of W, the predicted velocity is the previous one, unchanged."""
    b = run.keyframe(3)
    assert np.allclose(b.values.atVector(V(3)), [0.2, 0.0, 0.0], atol=1e-9)


def test_ordering_groups_put_inertial_variables_with_the_poses(run: _Run) -> None:
    groups = run.window.ordering_groups()
    keys = [X(k) for k in (0, 1, 2)] + [V(k) for k in (0, 1, 2)] + [B(k) for k in (0, 1, 2)] + [GRAVITY_KEY]
    for key in keys:
        assert groups.at(key) == 1


def test_rebuild_brings_back_the_window_inertial_part(run: _Run) -> None:
    run.keyframe(3)
    b = Batch()
    kfs = list(run.window.keyframes)
    run.inertial.rebuild(b, kfs, [kfs[0]])
    names = set(b.names)
    assert names == {("imu", 2, 3), ("gprior", 0, 0), ("vanchor", 1, 0), ("banchor", 1, 0), ("imu", 1, 2)}
    for k in kfs:
        assert b.values.exists(V(k)) and b.values.exists(B(k))
    assert b.values.exists(GRAVITY_KEY)


def test_mono_initialisation_waits_for_the_keyframes_after_the_last_gap() -> None:
    """A mono map's reference keyframe comes seconds before the others: the span and the count start
    after that gap (``mono_init_time_s``, ``mono_init_min_keyframes``), and the refinements count from
    there too."""
    c = CONFIG.imu
    ine = InertialWindow(BUILDER, c, T_B_C, estimate_scale=True)
    ine.record(0, T0, ())
    t_start = T0 + 7_000_000_000  # 7 s later (over max_interval_s): the map's second keyframe
    step = 400_000_000
    k, t = 1, t_start
    due_at = None
    while t <= t_start + 4_000_000_000:
        ine.record(k, t, ())
        if due_at is None and ine.due(t):
            due_at = (k, t)
        k, t = k + 1, t + step
    assert due_at is not None
    kf, t_due = due_at
    # the first keyframe time at or after 2 s since the map's start, with >= 5 keyframes since then
    assert t_due == t_start + 5 * step and kf >= c.mono_init_min_keyframes
    assert ine._since_last_gap(list(ine.kf_t_ns))[0] == 1
    assert not ine.refine_due(t_start + 6 * step)  # not initialised: nothing to refine
