"""A mono map taken to metres: every position of the backend scaled by the initialisation's s about W's
origin (DESIGN.md, "Sensor fusion"; ORB-SLAM3's ``Map::ApplyScaledRotation``, without the rotation:
gravity is a window variable, ``inertial``).

What holds a position in map units: the global map's keyframes and landmarks, the window's anchors, the
priors on keyframes and landmarks (their translation sigmas too). Rotations and pixels do not change.
The mono scale prior goes: the IMU measures the scale now, and the window anchors one keyframe only
(with its velocity and bias), as a stereo one. The smoother is then rebuilt from the scaled estimate
(``Recovery.rebuild``), since iSAM2's linearisation points and factors hold the old unit.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import GraphPriors
from slam_service.backend.window import Window

FloatArray = NDArray[np.float64]


def scaled_pose(T: FloatArray, s: float) -> FloatArray:
    """The pose T with its translation multiplied by s (a new array)."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] *= s
    return out


def rescale_map(s: float, global_map: GlobalMap, window: Window, priors: GraphPriors) -> None:
    """Scale every position of the backend's map and priors by ``s`` (module docstring), in place."""
    if not (np.isfinite(s) and s > 0.0):
        raise ValueError(f"rescale_map: the scale must be positive and finite, got {s}")
    for kf in global_map.keyframes.values():
        kf.T_w_c = scaled_pose(kf.T_w_c, s)
    for lm in global_map.landmarks.values():
        lm.p_w = np.asarray(lm.p_w, dtype=np.float64) * s
    # one anchor: two anchored poses would hold the scale as vision left it, against the IMU
    oldest = next(iter(window.keyframes), None)
    window.anchors = {k: scaled_pose(T, s) for k, T in window.anchors.items() if k == oldest}
    trans = np.array([1.0, 1.0, 1.0, s, s, s])  # gtsam's Pose3 tangent: rotation, then translation
    priors.keyframes = {k: (scaled_pose(T, s), sig * trans) for k, (T, sig) in priors.keyframes.items()}
    priors.landmarks = {j: [(p * s, sigma * s) for p, sigma in ps] for j, ps in priors.landmarks.items()}
    priors.scale = None
    window.n_anchored = 1
