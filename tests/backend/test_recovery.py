"""Recovery: reading gtsam's errors, and rebuilding the smoother from the window's estimate."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

from slam_service.backend.recovery import culprit, reason
from slam_service.backend.smoother import VisualBackend
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel
from slam_service.messages import KeyframeMsg, Rig

CAM = CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0)
B = 0.12
GTSAM_MESSAGE = (
    "\nIndeterminant linear system detected while working near variable\n"
    "7782220156096217093 (Symbol: l5).\n\nThrown when a linear system is ill-posed..."
)


def test_reason_and_culprit_read_gtsams_message() -> None:
    e = RuntimeError(GTSAM_MESSAGE)
    assert reason(e) == (
        "Indeterminant linear system detected while working near variable 7782220156096217093 (Symbol: l5)."
    )
    assert culprit(e) == 7782220156096217093 == gtsam.symbol("l", 5)
    assert reason(RuntimeError("")) == "RuntimeError"
    assert culprit(RuntimeError("something else")) is None


def _stereo_backend(n_kf: int, config: BackendConfig) -> VisualBackend:
    """A stereo backend fed ``n_kf`` keyframes moving along x, with exact observations of 40 points."""
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-1, 1, 40), rng.uniform(-0.7, 0.7, 40), rng.uniform(3, 6, 40)])
    backend = VisualBackend(Rig("stereo", CAM, B), config)
    for k in range(n_kf):
        T = np.eye(4)
        T[0, 3] = 0.1 * k
        p_c = P - T[:3, 3]
        u = CAM.fu * p_c[:, 0] / p_c[:, 2] + CAM.cu
        v = CAM.fv * p_c[:, 1] / p_c[:, 2] + CAM.cv
        ids = np.arange(40, dtype=np.int64)
        backend.add_keyframe(
            KeyframeMsg(
                kf_id=k,
                t_ns=k + 1,
                T_w_c=T,
                landmark_ids=ids,
                uv=np.column_stack([u, v]),
                u_right=u - CAM.fu * B / p_c[:, 2],
                new_landmark_ids=ids if k == 0 else np.zeros(0, dtype=np.int64),
                new_landmark_p_w=P if k == 0 else np.zeros((0, 3)),
            )
        )
    return backend


def test_a_rebuild_keeps_the_window_and_its_estimate() -> None:
    backend = _stereo_backend(6, BackendConfig(lag=4))
    before = backend.estimate()
    variables, _ = backend.window_size()
    backend.recovery.rebuild(poses_only=False)
    assert backend.window_size()[0] == variables  # the window's 4 poses and 40 landmarks
    assert variables == 4 + 40
    backend.global_map.set_estimate(*backend.isam.estimate())
    after = backend.estimate()
    np.testing.assert_allclose(after.T_w_c, before.T_w_c, atol=1e-6)
    np.testing.assert_allclose(after.landmark_p_w, before.landmark_p_w, atol=1e-6)


def test_a_rebuild_with_poses_only_holds_the_past() -> None:
    backend = _stereo_backend(6, BackendConfig(lag=4))
    backend.recovery.rebuild(poses_only=True)
    w = backend.window
    assert backend.window_size()[0] == 4 and not w.landmarks
    assert all(lm.state == "dormant" for lm in backend.global_map.landmarks.values())
    kfs = list(w.keyframes)
    assert sorted(w.anchors) == kfs[:-1]  # every keyframe but the newest keeps its estimate
    assert kfs[-1] in backend.priors.keyframes  # the newest one, loosely


class _Raising:
    """A smoother whose next update raises like gtsam, naming ``key``."""

    def __init__(self, inner: gtsam.ISAM2, key: int) -> None:
        self.inner, self.key = inner, key

    def update(self, *args: object) -> object:
        raise RuntimeError(
            f"\nIndeterminant linear system detected while working near variable\n{self.key}\n"
        )

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)


@pytest.mark.parametrize("what", ["landmark", "keyframe"])
def test_recover_drops_the_landmark_or_holds_the_keyframe_gtsam_names(
    what: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    backend = _stereo_backend(5, BackendConfig(lag=4))
    key = gtsam.symbol("l", 3) if what == "landmark" else gtsam.symbol("x", 4)
    real = backend.isam.new_smoother
    made: list[int] = []

    def first_fails() -> object:
        made.append(1)
        return _Raising(real(), key) if len(made) == 1 else real()

    monkeypatch.setattr(backend.isam, "new_smoother", first_fails)
    removed: list[int] = []
    status = backend.recovery.recover(RuntimeError(GTSAM_MESSAGE), removed)
    assert (
        status.startswith("gtsam raised 'Indeterminant linear system")
        and "rebuilt from the current" in status
    )
    if what == "landmark":
        assert removed == [3] and status.endswith(", without landmark 3")
        assert backend.global_map.landmarks[3].state == "removed" and 3 not in backend.window.landmarks
    else:
        assert removed == [] and status.endswith(", keyframe 4 held by a weak prior")
        assert 4 in backend.priors.keyframes
    assert len(made) == 2 and math.isfinite(backend.window_error())
