"""Which landmarks enter the graph and which leave it as outliers (notes 7.3; errata 5).

Admission: a landmark enters once it is constrained: one stereo observation in the window, or (mono) two
observations whose rays differ by ``min_parallax_deg`` (with one ray its depth is free). A landmark
behind one of the cameras that see it is a mismatch and is rejected.

Outliers: a landmark leaves when the mean chi2 / bound over its observations in the window stays over 1
for ``outlier_patience`` updates, or at once when it falls behind one of its cameras.

Both tests run over all the landmarks' observations at once: a stereo keyframe brings hundreds of new
landmarks.
"""

from __future__ import annotations

from collections.abc import Collection
from typing import Literal

import numpy as np

from slam_service.backend.factors import FactorBuilder, max_parallax_deg
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.window import Window
from slam_service.config import BackendConfig

Verdict = Literal["enter", "wait", "reject"]


def admissions(
    js: list[int],
    window: Collection[int],
    global_map: GlobalMap,
    builder: FactorBuilder,
    config: BackendConfig,
) -> list[tuple[Verdict, list[int]]]:
    """For each landmark j of ``js``: its verdict and the keyframes of ``window`` that observe it."""
    c = config
    lms = [global_map.landmarks[j] for j in js]
    kfs_of = [[k for k in lm.obs if k in window] for lm in lms]
    counts = np.array([len(kfs) for kfs in kfs_of], dtype=np.int64)
    if not counts.any():
        return [("wait", kfs) for kfs in kfs_of]
    owner = np.repeat(np.arange(len(js)), counts)  # the landmark of each window observation
    T = np.stack([global_map.keyframes[k].T_w_c for kfs in kfs_of for k in kfs])
    P = np.stack([lm.p_w for lm in lms])[owner]
    obs = np.array([lm.obs[k] for lm, kfs in zip(lms, kfs_of, strict=True) for k in kfs], dtype=np.float64)
    depth = np.einsum("kji,kj->ki", T[:, :3, :3], P - T[:, :3, 3])[:, 2]
    behind = np.bincount(owner, weights=depth < c.min_depth, minlength=len(js)) > 0
    stereo = np.bincount(owner, weights=builder.is_stereo(obs[:, :2], obs[:, 2]), minlength=len(js)) > 0
    starts = np.concatenate([[0], np.cumsum(counts)]).tolist()
    out: list[tuple[Verdict, list[int]]] = []
    for i, kfs in enumerate(kfs_of):
        if not kfs:
            out.append(("wait", kfs))
        elif behind[i]:
            out.append(("reject", kfs))
        elif stereo[i]:
            out.append(("enter", kfs))
        else:
            span = slice(starts[i], starts[i + 1])
            rays, ok = builder.bearings_w(T[span], obs[span, :2])
            two_rays = np.count_nonzero(ok) >= 2 and max_parallax_deg(rays[ok]) >= c.min_parallax_deg
            out.append(("enter" if two_rays else "wait", kfs))
    return out


def constrained(
    j: int, window: Window, global_map: GlobalMap, builder: FactorBuilder, config: BackendConfig
) -> bool:
    """Whether landmark j's observations with a factor in the window still fix it (the admission test
    without the depth check): after a rebuild, a landmark that is not waits for new observations."""
    lm = global_map.landmarks[j]
    kfs = window.observers.get(j, {})
    obs = np.array([lm.obs[k] for k in kfs], dtype=np.float64).reshape(-1, 3)
    T = np.array([global_map.keyframes[k].T_w_c for k in kfs]).reshape(-1, 4, 4)
    rays, ok = builder.bearings_w(T, obs[:, :2])
    stereo = np.any(builder.is_stereo(obs[:, :2], obs[:, 2]))
    return bool(
        stereo or (np.count_nonzero(ok) >= 2 and max_parallax_deg(rays[ok]) >= config.min_parallax_deg)
    )


class OutlierPolicy:
    """The outlier test of the window's landmarks, with the strikes each landmark has."""

    def __init__(self, builder: FactorBuilder, config: BackendConfig) -> None:
        self.builder = builder
        self.config = config
        self.strikes: dict[int, int] = {}

    def reset(self, landmark_id: int) -> None:
        """A landmark (re-)entering the graph starts without strikes."""
        self.strikes[landmark_id] = 0

    def outliers(self, window: Window, global_map: GlobalMap) -> list[int]:
        """The window's landmarks whose mean chi2 / bound over their observations in the window stayed
        over 1 for ``outlier_patience`` updates (this one included), or that lie behind one of their
        cameras now."""
        c = self.config
        kf_ids = list(window.keyframes)
        seen = [list(window.seen[k]) for k in kf_ids]  # the observations in the window, by keyframe
        counts = [len(js) for js in seen]
        if not sum(counts):
            return []
        lm_ids = list(window.landmarks)
        pos = {j: i for i, j in enumerate(lm_ids)}
        li = np.array([pos[j] for js in seen for j in js], dtype=np.int64)
        kfs, lms = global_map.keyframes, global_map.landmarks
        T = np.stack([kfs[k].T_w_c for k in kf_ids])[np.repeat(np.arange(len(kf_ids)), counts)]
        P = np.stack([lms[j].p_w for j in lm_ids])[li]
        obs = np.array(
            [lms[j].obs[k] for k, js in zip(kf_ids, seen, strict=True) for j in js], dtype=np.float64
        )
        chi2, bound, depth = self.builder.chi2(T, P, obs[:, :2], obs[:, 2])
        ratio = np.minimum(chi2 / bound, 1e12)  # +inf (behind) stays huge but summable
        mean = np.bincount(li, weights=ratio, minlength=len(lm_ids)) / np.maximum(
            np.bincount(li, minlength=len(lm_ids)), 1
        )
        behind = np.bincount(li, weights=(depth < c.min_depth).astype(np.float64), minlength=len(lm_ids)) > 0
        out: list[int] = []
        for j, m, bh in zip(lm_ids, mean.tolist(), behind.tolist(), strict=True):
            self.strikes[j] = self.strikes.get(j, 0) + 1 if m > 1.0 else 0
            if bh or self.strikes[j] >= c.outlier_patience:
                out.append(j)
        return out
