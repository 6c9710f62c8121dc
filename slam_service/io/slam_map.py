"""A whole SLAM map as plain arrays, and the checks that make it one consistent map (the content of a map
file: ``io/map_file.py``'s docstring says what every field means)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import is_se3
from slam_service.messages import Rig, SensorKind

LANDMARK_STATES: Final = ("pending", "active", "dormant")  # lm_state's codes 0, 1, 2
DESCRIPTORS: Final = {"hamming": (np.dtype(np.uint8), 32), "l2": (np.dtype(np.float32), 128)}

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class MapFileError(ValueError):
    """A map file that is not one, of another version, truncated, corrupted or inconsistent (the message
    names the file, the member or field, and what is wrong)."""


@dataclass(frozen=True)
class VocabularyId:
    """The vocabulary a map's bags of words are of: its digest and number of words."""

    digest: str
    n_words: int


@dataclass(frozen=True, eq=False)
class SlamMap:
    """A whole map as plain arrays (``io/map_file.py``'s docstring: every field is the member or header key
    of its name). Two maps are equal when every field is (arrays: same dtype, shape and values, NaN equal)."""

    sensor: SensorKind
    odometry: bool
    gps: bool
    cameras: tuple[CameraModel, ...]
    T_b_c: FloatArray  # (C, 4, 4)
    depth_scale: float
    depth_invalid: tuple[float, ...]
    rig: Rig
    T_c_c0: FloatArray
    T_out_w: FloatArray
    features: dict[str, Any]
    coloured: bool
    vocabulary: VocabularyId | None
    kf_ids: IntArray
    kf_t_ns: IntArray
    kf_frame_seq: IntArray
    kf_T_w_c: FloatArray
    lm_ids: IntArray
    lm_p_w: FloatArray
    lm_descriptors: NDArray[Any]
    lm_colour: NDArray[np.uint8]
    lm_state: NDArray[np.uint8]
    lm_tracked: NDArray[np.bool_]
    obs_kf_ids: IntArray
    obs_lm_ids: IntArray
    obs_uv: FloatArray
    obs_u_right: FloatArray
    bow_kf_ids: IntArray = field(default_factory=lambda: np.zeros(0, np.int64))
    bow_start: IntArray = field(default_factory=lambda: np.zeros(1, np.int64))
    bow_words: NDArray[np.int32] = field(default_factory=lambda: np.zeros(0, np.int32))
    bow_weights: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def mode(self) -> str:
        """The visual sensor: ``mono``, ``stereo`` or ``rgbd``."""
        return self.sensor.removesuffix("-inertial")

    @property
    def descriptor_metric(self) -> str:
        return "l2" if self.lm_descriptors.dtype == np.float32 else "hamming"

    def keyframe_poses_c0(self) -> FloatArray:
        """(K, 4, 4) cam0's pose in the output frame, ``T_out_w T_w_c T_c_c0`` (as ``keyframes.tum``)."""
        return (self.T_out_w @ self.kf_T_w_c) @ self.T_c_c0

    def require_vocabulary(self, digest: str, where: str = "map") -> None:
        """MapFileError unless the map's bags of words are of the vocabulary with ``digest`` (a map queried
        with another vocabulary's words would match nothing it should)."""
        if self.vocabulary is None:
            raise MapFileError(f"{where}: the map holds no bags of words (saved without a place index)")
        if self.vocabulary.digest != digest:
            raise MapFileError(
                f"{where}: the map's bags of words are of vocabulary {self.vocabulary.digest}, not {digest}"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SlamMap):
            return NotImplemented
        for f in fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
                    return False
                nan = a.dtype.kind == "f" and b.dtype.kind == "f"
                if a.dtype != b.dtype or not np.array_equal(a, b, equal_nan=nan):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


# array -> (dtype, shape in terms of the counts); None: the descriptors' dtype and width D
ARRAYS: Final[dict[str, tuple[np.dtype[Any] | None, tuple[str | int, ...]]]] = {
    "kf_ids": (np.dtype(np.int64), ("K",)),
    "kf_t_ns": (np.dtype(np.int64), ("K",)),
    "kf_frame_seq": (np.dtype(np.int64), ("K",)),
    "kf_T_w_c": (np.dtype(np.float64), ("K", 4, 4)),
    "lm_ids": (np.dtype(np.int64), ("L",)),
    "lm_p_w": (np.dtype(np.float64), ("L", 3)),
    "lm_descriptors": (None, ("L", "D")),
    "lm_colour": (np.dtype(np.uint8), ("L", 3)),
    "lm_state": (np.dtype(np.uint8), ("L",)),
    "lm_tracked": (np.dtype(np.bool_), ("L",)),
    "obs_kf_ids": (np.dtype(np.int64), ("N",)),
    "obs_lm_ids": (np.dtype(np.int64), ("N",)),
    "obs_uv": (np.dtype(np.float64), ("N", 2)),
    "obs_u_right": (np.dtype(np.float64), ("N",)),
    "bow_kf_ids": (np.dtype(np.int64), ("B",)),
    "bow_start": (np.dtype(np.int64), ("B+1",)),
    "bow_words": (np.dtype(np.int32), ("P",)),
    "bow_weights": (np.dtype(np.float64), ("P",)),
}
COUNTS: Final = ("keyframes", "landmarks", "observations", "bow_keyframes", "bow_postings")


def require(cond: bool, where: str, what: str) -> None:
    if not cond:
        raise MapFileError(f"{where}: {what}")


def counts(m: SlamMap) -> tuple[int, ...]:
    """(K, L, N, B, P), each the length of the array that defines it (-1 for one that is not an array of
    at least one dimension: the shape checks then name it)."""
    arrays = (m.kf_ids, m.lm_ids, m.obs_kf_ids, m.bow_kf_ids, m.bow_words)
    return tuple(a.shape[0] if isinstance(a, np.ndarray) and a.ndim else -1 for a in arrays)


def check_map(m: SlamMap, where: str = "map") -> None:
    """Raise MapFileError (naming ``where`` and the member) unless every array has its dtype and shape and
    the map is consistent (``io/map_file.py``'s docstring)."""
    K, L, N, B, P = counts(m)
    dtype, D = DESCRIPTORS[m.descriptor_metric]
    dims: dict[str, int] = {"K": K, "L": L, "N": N, "B": B, "B+1": B + 1, "P": P, "D": D}
    for name, (want, shape) in ARRAYS.items():
        a = getattr(m, name)
        require(isinstance(a, np.ndarray), where, f"{name}.npy is not an array")
        want_dtype = dtype if want is None else want
        want_shape = tuple(dims[s] if isinstance(s, str) else s for s in shape)
        # a count that is not known (its own array is not one) is shown by its name
        text = ", ".join(str(n) if n >= 0 else str(s) for n, s in zip(want_shape, shape, strict=True))
        require(
            a.dtype == want_dtype and a.shape == want_shape,
            where,
            f"{name}.npy must be ({text}{',' if len(shape) == 1 else ''}) {want_dtype}, "
            f"got {a.shape} {a.dtype}",
        )
    # keyframes: distinct ids in time order, rigid poses
    require(bool((m.kf_ids >= 0).all()), where, "kf_ids.npy has a negative id")
    require(_distinct(m.kf_ids), where, "kf_ids.npy has a repeated keyframe id")
    require(bool((np.diff(m.kf_t_ns) > 0).all()), where, "kf_t_ns.npy must increase strictly (time order)")
    require(bool((m.kf_frame_seq >= 0).all()), where, "kf_frame_seq.npy has a negative frame number")
    rigid = is_se3(m.kf_T_w_c) if K else np.ones(0, bool)
    if not rigid.all():
        i = int(np.flatnonzero(~rigid)[0])
        raise MapFileError(
            f"{where}: kf_T_w_c.npy: the pose of keyframe {int(m.kf_ids[i])} (row {i}) is not a finite SE(3) "
            "matrix"
        )
    # landmarks: increasing ids, finite points, known states
    require(bool((m.lm_ids >= 0).all()), where, "lm_ids.npy has a negative id")
    require(bool((np.diff(m.lm_ids) > 0).all()), where, "lm_ids.npy must increase strictly")
    _first_non_finite(m.lm_p_w, "lm_p_w", where)
    if m.descriptor_metric == "l2":
        _first_non_finite(m.lm_descriptors, "lm_descriptors", where)
    require(
        bool((m.lm_state < len(LANDMARK_STATES)).all()),
        where,
        f"lm_state.npy has a code outside 0 .. {len(LANDMARK_STATES) - 1} ({', '.join(LANDMARK_STATES)})",
    )
    require(m.coloured or not m.lm_colour.any(), where, "lm_colour.npy has colours but the header says none")
    # observations: of known keyframes and landmarks, grouped by keyframe in keyframe order, each pair once
    kf_row = _rows(m.kf_ids, m.obs_kf_ids, "obs_kf_ids", "kf_ids", where)
    lm_row = np.searchsorted(m.lm_ids, m.obs_lm_ids)
    known = (lm_row < L) & (m.lm_ids[np.minimum(lm_row, max(L - 1, 0))] == m.obs_lm_ids) if L else lm_row < 0
    if not known.all():
        i = int(np.flatnonzero(~known)[0])
        raise MapFileError(
            f"{where}: obs_lm_ids.npy: row {i} names landmark {int(m.obs_lm_ids[i])}, not in lm_ids"
        )
    require(
        bool((np.diff(kf_row) >= 0).all()),
        where,
        "obs_kf_ids.npy must be grouped by keyframe in kf_ids order",
    )
    pairs = kf_row.astype(np.int64) * max(L, 1) + lm_row
    require(_distinct(pairs), where, "obs_kf_ids/obs_lm_ids: a keyframe observes a landmark twice")
    _first_non_finite(m.obs_uv, "obs_uv", where)
    require(not np.isinf(m.obs_u_right).any(), where, "obs_u_right.npy has an infinite value (NaN: none)")
    if m.rig.kind == "mono":
        require(bool(np.isnan(m.obs_u_right).all()), where, "obs_u_right.npy must be NaN for a mono rig")
    # bags of words
    if m.vocabulary is None:
        require(B == 0 and P == 0, where, "bow_*.npy hold bags of words but the header names no vocabulary")
    bow_row = _rows(m.kf_ids, m.bow_kf_ids, "bow_kf_ids", "kf_ids", where)
    require(bool((np.diff(bow_row) > 0).all()), where, "bow_kf_ids.npy must be distinct, in kf_ids order")
    s = m.bow_start
    require(
        s[0] == 0 and s[-1] == P and bool((np.diff(s) >= 0).all()),
        where,
        f"bow_start.npy must rise from 0 to {P} (the number of postings)",
    )
    if P:
        assert m.vocabulary is not None
        n_words = m.vocabulary.n_words
        require(
            int(m.bow_words.min()) >= 0 and int(m.bow_words.max()) < n_words,
            where,
            f"bow_words.npy has a word outside 0 .. {n_words - 1}",
        )
        first = np.zeros(P, bool)
        first[s[:-1][np.diff(s) > 0]] = True  # the first posting of each keyframe
        require(
            bool((np.diff(m.bow_words.astype(np.int64))[~first[1:]] > 0).all()),
            where,
            "bow_words.npy must increase strictly within a keyframe",
        )
        w = m.bow_weights
        require(bool((np.isfinite(w) & (w > 0)).all()), where, "bow_weights.npy must be finite and > 0")
        sums = np.add.reduceat(w, s[:-1][np.diff(s) > 0])
        require(bool((np.abs(sums - 1.0) < 1e-9).all()), where, "bow_weights.npy must sum to 1 per keyframe")


def _distinct(a: IntArray) -> bool:
    """No value twice (by sorting: numpy's hashing unique is slower on a million ids)."""
    return bool((np.diff(np.sort(a)) != 0).all())


def _rows(ids: IntArray, refs: IntArray, name: str, of: str, where: str) -> IntArray:
    """The row in ``ids`` of each entry of ``refs``; MapFileError naming the first that is not there."""
    order = np.argsort(ids, kind="stable")
    at = np.minimum(np.searchsorted(ids[order], refs), max(len(ids) - 1, 0))
    found = ids[order][at] == refs if len(ids) else np.zeros(len(refs), bool)
    out = order[at] if len(ids) else np.zeros(len(refs), np.int64)
    if not found.all():
        i = int(np.flatnonzero(~found)[0])
        raise MapFileError(f"{where}: {name}.npy: row {i} names keyframe {int(refs[i])}, not in {of}")
    return out


def _first_non_finite(a: NDArray[Any], name: str, where: str) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        raise MapFileError(f"{where}: {name}.npy has a non-finite value (row {int(np.argwhere(bad)[0][0])})")
