"""The checks of a KeyframeMsg before the backend takes it (DESIGN.md, "Data flow").

A message the graph cannot represent is refused with a ``BackendError`` that names the field, before
anything changes: ids in gtsam's 56-bit symbol range and not repeated, time moving forward, a rigid
finite pose, observation arrays of matching shapes with finite pixels, and landmarks that are either
known or created by this keyframe.
"""

from __future__ import annotations

from collections.abc import Container

import numpy as np
from numpy.typing import NDArray

from slam_service.backend.factors import MAX_ID
from slam_service.messages import KeyframeMsg

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# A keyframe pose given to the backend must be rigid to this tolerance (as gtsam_interop checks).
RIGID_TOL = 1e-6


class BackendError(ValueError):
    """A keyframe message the backend cannot take (the message names the field)."""


def _as(arr: object, dtype: type, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    a = np.asarray(arr)
    if dtype is np.int64 and a.size and not np.issubdtype(a.dtype, np.integer):
        raise BackendError(f"KeyframeMsg.{name} must be integers, got dtype {a.dtype}")
    a = a.astype(dtype, copy=False)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        want = ", ".join("N" if s is None else str(s) for s in shape)
        raise BackendError(f"KeyframeMsg.{name} must have shape ({want}), got {a.shape}")
    return a


def check_keyframe(
    msg: KeyframeMsg,
    *,
    keyframes: Container[int],
    landmarks: Container[int],
    last_t_ns: int | None,
    mono: bool,
) -> None:
    """Raise a BackendError naming the field if ``msg`` cannot be added to a backend that holds
    ``keyframes`` and ``landmarks`` (ids), whose last keyframe came at ``last_t_ns``; ``mono``: the rig
    has no right image, so every ``u_right`` must be NaN."""
    kf = msg.kf_id
    if isinstance(kf, bool) or not isinstance(kf, int | np.integer) or not 0 <= int(kf) <= MAX_ID:
        raise BackendError(f"KeyframeMsg.kf_id must be an int in [0, {MAX_ID}], got {kf!r}")
    if int(kf) in keyframes:
        raise BackendError(f"KeyframeMsg.kf_id {kf} was already added (duplicate keyframe)")
    if last_t_ns is not None and int(msg.t_ns) <= last_t_ns:
        raise BackendError(f"KeyframeMsg.t_ns {msg.t_ns} must be after the previous keyframe's {last_t_ns}")
    T = _as(msg.T_w_c, np.float64, (4, 4), "T_w_c")
    if not np.all(np.isfinite(T)):
        raise BackendError(f"KeyframeMsg.T_w_c of keyframe {kf} has non-finite entries")
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOL
        or abs(np.linalg.det(R) - 1.0) > RIGID_TOL
        or np.any(T[3] != [0.0, 0.0, 0.0, 1.0])
    ):
        raise BackendError(f"KeyframeMsg.T_w_c of keyframe {kf} is not a rigid transform (tol {RIGID_TOL})")
    ids = _as(msg.landmark_ids, np.int64, (None,), "landmark_ids")
    n = ids.shape[0]
    uv = _as(msg.uv, np.float64, (n, 2), "uv")
    ur = _as(msg.u_right, np.float64, (n,), "u_right")
    _check_observations(f"keyframe {kf}", ids, uv, ur, ("landmark_ids", "uv", "u_right"), mono)
    new = _as(msg.new_landmark_ids, np.int64, (None,), "new_landmark_ids")
    p_new = _as(msg.new_landmark_p_w, np.float64, (new.shape[0], 3), "new_landmark_p_w")
    if np.unique(new).size != new.size:
        raise BackendError(f"KeyframeMsg.new_landmark_ids of keyframe {kf} has duplicates")
    if not np.all(np.isfinite(p_new)):
        raise BackendError(f"KeyframeMsg.new_landmark_p_w of keyframe {kf} has non-finite entries")
    if np.setdiff1d(new, ids).size:
        raise BackendError(f"KeyframeMsg.new_landmark_ids of keyframe {kf} must be a subset of landmark_ids")
    new_set = set(new.tolist())
    known = [j for j in new_set if j in landmarks]
    if known:
        raise BackendError(f"KeyframeMsg.new_landmark_ids: landmark {min(known)} already exists (duplicate)")
    unknown = [j for j in ids.tolist() if j not in landmarks and j not in new_set]
    if unknown:
        raise BackendError(
            f"KeyframeMsg.landmark_ids: landmark {unknown[0]} is neither known nor in new_landmark_ids"
        )
    for i, entry in enumerate(msg.earlier_observations):
        if len(entry) != 4:
            raise BackendError(f"KeyframeMsg.earlier_observations[{i}] must be (kf_id, ids, uv, u_right)")
        ekf, eids, euv, eur = entry
        if int(ekf) not in keyframes:
            raise BackendError(f"KeyframeMsg.earlier_observations[{i}]: keyframe {ekf} is unknown")
        where = f"earlier_observations[{i}]"
        e_ids = _as(eids, np.int64, (None,), f"{where}.ids")
        e_uv = _as(euv, np.float64, (e_ids.shape[0], 2), f"{where}.uv")
        e_ur = _as(eur, np.float64, (e_ids.shape[0],), f"{where}.u_right")
        _check_observations(
            where, e_ids, e_uv, e_ur, (f"{where}.ids", f"{where}.uv", f"{where}.u_right"), mono
        )
        stray = [j for j in e_ids.tolist() if j not in new_set]
        if stray:
            raise BackendError(f"KeyframeMsg.{where}: landmark {stray[0]} is not in new_landmark_ids")


def _check_observations(
    where: str, ids: IntArray, uv: FloatArray, ur: FloatArray, fields: tuple[str, str, str], mono: bool
) -> None:
    f_ids, f_uv, f_ur = fields
    if ids.size and (ids.min() < 0 or ids.max() > MAX_ID):
        raise BackendError(f"KeyframeMsg.{f_ids} of {where} must lie in [0, {MAX_ID}]")
    if np.unique(ids).size != ids.size:
        raise BackendError(f"KeyframeMsg.{f_ids} of {where} has duplicates")
    if not np.all(np.isfinite(uv)):
        raise BackendError(f"KeyframeMsg.{f_uv} of {where} has non-finite entries")
    if np.any(np.isinf(ur)):
        raise BackendError(f"KeyframeMsg.{f_ur} of {where} must be finite or NaN")
    if mono and not np.all(np.isnan(ur)):
        raise BackendError(f"KeyframeMsg.{f_ur} of {where} must be NaN for a mono rig")
