"""The map file: a whole SLAM map in one versioned file, so that a later run can continue mapping or localise
against it (DESIGN.md, "Global map and loops": "Map files belong to ``io``").

A zip archive of a JSON header and NumPy ``.npy`` arrays (no pickle), as the vocabulary file
(``frontend/vocabulary_file.py``). Why not SQLite: the map is a few large arrays read and written whole,
which ``.npy`` stores as they are in memory (a table would be a row per observation, and an SQLite file is
not the same bytes for the same map).

Members, in this order (K keyframes, L landmarks, N observations, B keyframes with a bag of words, P words
in those bags; ``D`` is 32 for ``uint8`` binary descriptors (metric ``hamming``), 128 for ``float32`` ones
(``l2``)):

- ``header.json``: ``{"format": "slam-service-map", "version": 1, "sensor", "odometry", "gps", "setup",
  "rig", "T_c_c0", "T_out_w", "features", "descriptor_metric", "coloured", "vocabulary", "counts"}``:

  - ``sensor``: the run's sensor (``mono``, ``stereo``, ``rgbd``, each optionally ``-inertial``);
    ``odometry``, ``gps``: whether wheel odometry and GPS were fused;
  - ``setup``: the cameras as the run read them, ``{"cameras": [camera, ...], "T_b_c": [4x4, ...],
    "depth_scale", "depth_invalid": [...]}`` (one camera, two for stereo; ``T_b_c`` camera to body);
  - ``rig``: ``{"kind": "mono" | "stereo", "camera", "baseline"}``, the camera the observations' pixels
    are in (the rectified left one of a pair, the distortion-free pinhole of RGB-D; ``messages.Rig``);
  - ``T_c_c0``: cam0 in the rig camera's frame (poses of cam0 are ``T_w_c @ T_c_c0``);
  - ``T_out_w``: the map's frame W in the output frame (the GPS fixes' frame; the identity without GPS);
  - a camera is ``{"width", "height", "fu", "fv", "cu", "cv", "skew", "distortion"}`` with
    ``distortion`` null, ``{"model": "radtan", "k1", "k2", "p1", "p2", "k3"}`` or ``{"model":
    "equidistant", "k1", "k2", "k3", "k4"}``; a 4x4 is a list of 4 rows; floats are exact (JSON's repr);
  - ``features``: the detector configuration (``config.DetectorConfig``) whose descriptors the map holds;
    ``descriptor_metric``: ``hamming`` or ``l2``; ``coloured``: whether ``lm_colour`` was sampled (RGB-D);
  - ``vocabulary``: null (no bags of words saved: B = P = 0) or ``{"digest": "sha256:<hex>", "n_words"}``,
    the vocabulary the bags are of (``frontend/vocabulary_file.vocabulary_digest``);
  - ``counts``: ``{"keyframes": K, "landmarks": L, "observations": N, "bow_keyframes": B,
    "bow_postings": P}``.
- ``kf_ids.npy`` (K,) int64: keyframe ids, distinct, >= 0, in time order.
- ``kf_t_ns.npy`` (K,) int64: their timestamps [ns], strictly increasing.
- ``kf_frame_seq.npy`` (K,) int64: the sequence number of the frame each keyframe was made from.
- ``kf_T_w_c.npy`` (K, 4, 4) float64: the rig camera's pose in W (camera to world), in SE(3).
- ``lm_ids.npy`` (L,) int64: landmark ids (the frontend's map rows), strictly increasing, >= 0.
- ``lm_p_w.npy`` (L, 3) float64: positions in W [m], finite.
- ``lm_descriptors.npy`` (L, D): each landmark's descriptor (from the keyframe that created it).
- ``lm_colour.npy`` (L, 3) uint8: RGB at the landmark's first observation (zeros when not ``coloured``).
- ``lm_state.npy`` (L,) uint8: the backend's state, 0 pending (not yet constrained enough to enter the
  graph), 1 active (in the window), 2 dormant (left the window); removed landmarks are not saved.
- ``lm_tracked.npy`` (L,) bool: still matched by the frontend (false once culled as rarely found).
- ``obs_kf_ids.npy``, ``obs_lm_ids.npy`` (N,) int64: which keyframe saw which landmark, grouped by keyframe
  in keyframe order (within a keyframe, in the order it observed them); each pair once.
- ``obs_uv.npy`` (N, 2) float64: the left-image pixel, finite.
- ``obs_u_right.npy`` (N,) float64: the right-image column (stereo, RGB-D's virtual right column), NaN
  when the observation has none (always for a mono rig).
- ``bow_kf_ids.npy`` (B,) int64: keyframes with a bag of words, in keyframe order.
- ``bow_start.npy`` (B + 1,) int64: keyframe b's words are ``bow_words[bow_start[b]:bow_start[b + 1]]``.
- ``bow_words.npy`` (P,) int32: word ids, strictly increasing within a keyframe, in 0 .. n_words - 1.
- ``bow_weights.npy`` (P,) float64: their tf-idf weights, > 0, summing to 1 within a keyframe.

Version rule: a reader reads its own version only; any change of a member's meaning, dtype or shape, or a
member added or removed, is a new version. Members are deflated with a fixed timestamp, so the same map
gives the same file bit for bit. :func:`load_map` checks everything above and raises one
:class:`MapFileError` naming the file, the member or field and what is wrong.

What a loader that continues a map must do (``--map-in``, not built yet): refuse a run whose setup differs
from ``setup`` (cameras, extrinsics, depth settings), whose ``features`` differ, or whose vocabulary has
another digest; rebuild the frontend's ``LocalMap`` with rows 0 .. max(lm_ids) (rows not saved dead,
``alive`` = ``lm_tracked``, colours back to BGR, each keyframe's ``KeyframeRecord`` from its observations)
and the backend's ``GlobalMap`` (keyframes with their observations in order, landmarks with their state;
the new window starts empty, so active ones become dormant); add the bags of words to a ``PlaceIndex``;
give new keyframes and landmarks ids above the map's; relocalise before tracking (the map's W is not the
new run's first camera).
"""

from __future__ import annotations

import io
import json
import math
import os
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Final, cast, get_args

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import is_se3
from slam_service.messages import Rig, SensorKind

FORMAT: Final = "slam-service-map"
VERSION: Final = 1
LANDMARK_STATES: Final = ("pending", "active", "dormant")  # lm_state's codes 0, 1, 2
_EPOCH: Final = (1980, 1, 1, 0, 0, 0)  # zip's earliest date: no save time in the file
_DESCRIPTORS: Final = {"hamming": (np.dtype(np.uint8), 32), "l2": (np.dtype(np.float32), 128)}
# what zipfile raises on a damaged archive besides BadZipFile (as vocabulary_file.py)
_DAMAGED: Final = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    NotImplementedError,
    struct.error,
    OverflowError,
    UnicodeDecodeError,
    RuntimeError,
    OSError,
    ValueError,
)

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
    """A whole map as plain arrays (module docstring: every field is the member or header key of its
    name). Two maps are equal when every field is (arrays: same dtype, shape and values, NaN equal)."""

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


# --- the member table ------------------------------------------------------------------------------------

# member -> (dtype, shape in terms of the counts); None: the descriptors' dtype and width D
_ARRAYS: Final[dict[str, tuple[np.dtype[Any] | None, tuple[str | int, ...]]]] = {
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
_MEMBERS: Final = ("header.json", *(f"{name}.npy" for name in _ARRAYS))
_COUNTS: Final = ("keyframes", "landmarks", "observations", "bow_keyframes", "bow_postings")


def _check(cond: bool, where: str, what: str) -> None:
    if not cond:
        raise MapFileError(f"{where}: {what}")


# --- header values ---------------------------------------------------------------------------------------


def _camera_json(c: CameraModel) -> dict[str, Any]:
    d = c.distortion
    dist: dict[str, Any] | None = None
    if isinstance(d, RadTan):
        dist = {"model": "radtan", "k1": d.k1, "k2": d.k2, "p1": d.p1, "p2": d.p2, "k3": d.k3}
    elif isinstance(d, Equidistant):
        dist = {"model": "equidistant", "k1": d.k1, "k2": d.k2, "k3": d.k3, "k4": d.k4}
    return {
        "width": int(c.width),
        "height": int(c.height),
        "fu": float(c.fu),
        "fv": float(c.fv),
        "cu": float(c.cu),
        "cv": float(c.cv),
        "skew": float(c.skew),
        "distortion": dist,
    }


def _camera(value: Any, where: str, name: str) -> CameraModel:
    _check(isinstance(value, dict), where, f"header {name} must be a camera object")
    keys = ("width", "height", "fu", "fv", "cu", "cv", "skew", "distortion")
    _check(set(value) == set(keys), where, f"header {name} must have the keys {', '.join(keys)}")
    for k in ("width", "height"):
        _check(_is_int(value[k]), where, f"header {name}.{k} must be an integer, got {value[k]!r}")
    for k in ("fu", "fv", "cu", "cv", "skew"):
        _check(_is_number(value[k]), where, f"header {name}.{k} must be a number, got {value[k]!r}")
    d = value["distortion"]
    try:
        dist: RadTan | Equidistant | None = None
        if d is not None:
            models: dict[str, tuple[Callable[..., Any], tuple[str, ...]]] = {
                "radtan": (RadTan, ("k1", "k2", "p1", "p2", "k3")),
                "equidistant": (Equidistant, ("k1", "k2", "k3", "k4")),
            }
            _check(
                isinstance(d, dict) and d.get("model") in models,
                where,
                f"header {name}.distortion must be null or a radtan or equidistant model",
            )
            make, ks = models[d["model"]]
            _check(
                set(d) == {"model", *ks}, where, f"header {name}.distortion must have model, {', '.join(ks)}"
            )
            _check(all(_is_number(d[k]) for k in ks), where, f"header {name}.distortion needs numbers")
            dist = make(**{k: float(d[k]) for k in ks})
        return CameraModel(
            width=int(value["width"]),
            height=int(value["height"]),
            fu=float(value["fu"]),
            fv=float(value["fv"]),
            cu=float(value["cu"]),
            cv=float(value["cv"]),
            skew=float(value["skew"]),
            distortion=dist,
        )
    except MapFileError:
        raise
    except ValueError as e:  # the camera's own checks (positive size and focal lengths, finite values)
        raise MapFileError(f"{where}: header {name}: {e}") from None


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, int | float) and not isinstance(v, bool)) and math.isfinite(v)


def _pose(value: Any, where: str, name: str) -> FloatArray:
    ok = (
        isinstance(value, list)
        and len(value) == 4
        and all(isinstance(r, list) and len(r) == 4 and all(_is_number(x) for x in r) for r in value)
    )
    _check(ok, where, f"header {name} must be a 4x4 list of finite numbers")
    T = np.array(value, dtype=np.float64)
    _check(bool(is_se3(T)), where, f"header {name} is not in SE(3)")
    return T


def _header(m: SlamMap) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": VERSION,
        "sensor": m.sensor,
        "odometry": m.odometry,
        "gps": m.gps,
        "setup": {
            "cameras": [_camera_json(c) for c in m.cameras],
            "T_b_c": np.asarray(m.T_b_c, np.float64).tolist(),
            "depth_scale": float(m.depth_scale),
            "depth_invalid": [float(x) for x in m.depth_invalid],
        },
        "rig": {"kind": m.rig.kind, "camera": _camera_json(m.rig.camera), "baseline": float(m.rig.baseline)},
        "T_c_c0": np.asarray(m.T_c_c0, np.float64).tolist(),
        "T_out_w": np.asarray(m.T_out_w, np.float64).tolist(),
        "features": m.features,
        "descriptor_metric": m.descriptor_metric,
        "coloured": m.coloured,
        "vocabulary": None
        if m.vocabulary is None
        else {"digest": m.vocabulary.digest, "n_words": m.vocabulary.n_words},
        "counts": dict(zip(_COUNTS, _counts(m), strict=True)),
    }


def _counts(m: SlamMap) -> tuple[int, ...]:
    """(K, L, N, B, P), each the length of the array that defines it (-1 for one that is not an array of
    at least one dimension: the shape checks then name it)."""
    arrays = (m.kf_ids, m.lm_ids, m.obs_kf_ids, m.bow_kf_ids, m.bow_words)
    return tuple(a.shape[0] if isinstance(a, np.ndarray) and a.ndim else -1 for a in arrays)


def _from_header(h: dict[str, Any], arrays: dict[str, NDArray[Any]], where: str) -> SlamMap:
    """The map the header and arrays describe (the header's own fields checked here, the arrays in
    :func:`check_map`)."""
    keys = (
        "format",
        "version",
        "sensor",
        "odometry",
        "gps",
        "setup",
        "rig",
        "T_c_c0",
        "T_out_w",
        "features",
        "descriptor_metric",
        "coloured",
        "vocabulary",
        "counts",
    )
    missing = [k for k in keys if k not in h]
    _check(not missing, where, f"header.json lacks {', '.join(missing)}")
    extra = sorted(set(h) - set(keys))
    _check(not extra, where, f"header.json has unknown keys {', '.join(extra)}")
    sensor = h["sensor"]
    _check(sensor in get_args(SensorKind), where, f"header sensor {sensor!r} is not a sensor")
    for k in ("odometry", "gps", "coloured"):
        _check(isinstance(h[k], bool), where, f"header {k} must be true or false, got {h[k]!r}")
    setup = h["setup"]
    _check(
        isinstance(setup, dict) and set(setup) == {"cameras", "T_b_c", "depth_scale", "depth_invalid"},
        where,
        "header setup must have the keys cameras, T_b_c, depth_scale, depth_invalid",
    )
    cams, T_b_c = setup["cameras"], setup["T_b_c"]
    n_cam = 2 if sensor.startswith("stereo") else 1
    _check(
        isinstance(cams, list) and len(cams) == n_cam,
        where,
        f"header setup.cameras must list {n_cam} camera(s) for sensor {sensor}",
    )
    _check(
        isinstance(T_b_c, list) and len(T_b_c) == n_cam,
        where,
        f"header setup.T_b_c must list {n_cam} pose(s) for sensor {sensor}",
    )
    cameras = tuple(_camera(c, where, f"setup.cameras[{i}]") for i, c in enumerate(cams))
    T_b_c_arr = np.stack([_pose(T, where, f"setup.T_b_c[{i}]") for i, T in enumerate(T_b_c)])
    ds, di = setup["depth_scale"], setup["depth_invalid"]
    _check(_is_number(ds) and ds > 0, where, f"header setup.depth_scale must be a number > 0, got {ds!r}")
    _check(
        isinstance(di, list) and len(di) >= 1 and all(_is_number(x) for x in di),
        where,
        "header setup.depth_invalid must be a list of numbers",
    )
    rig = h["rig"]
    _check(
        isinstance(rig, dict) and set(rig) == {"kind", "camera", "baseline"},
        where,
        "header rig must have the keys kind, camera, baseline",
    )
    _check(rig["kind"] in ("mono", "stereo"), where, f"header rig.kind {rig['kind']!r} is not mono or stereo")
    want_kind = "mono" if sensor.startswith("mono") else "stereo"
    _check(rig["kind"] == want_kind, where, f"header rig.kind must be {want_kind} for sensor {sensor}")
    b = rig["baseline"]
    _check(
        _is_number(b) and (b > 0 if want_kind == "stereo" else b >= 0),
        where,
        f"header rig.baseline {b!r} must be a number, > 0 for a stereo rig",
    )
    _check(isinstance(h["features"], dict), where, "header features must be an object")
    metric = h["descriptor_metric"]
    _check(metric in _DESCRIPTORS, where, f"header descriptor_metric {metric!r} is not hamming or l2")
    voc = h["vocabulary"]
    vocabulary = None
    if voc is not None:
        _check(
            isinstance(voc, dict)
            and set(voc) == {"digest", "n_words"}
            and isinstance(voc["digest"], str)
            and voc["digest"].startswith("sha256:")
            and len(voc["digest"]) == 7 + 64
            and _is_int(voc["n_words"])
            and voc["n_words"] >= 1,
            where,
            'header vocabulary must be null or {"digest": "sha256:<64 hex digits>", "n_words": >= 1}',
        )
        vocabulary = VocabularyId(voc["digest"], voc["n_words"])
    return SlamMap(
        sensor=cast(SensorKind, sensor),
        odometry=h["odometry"],
        gps=h["gps"],
        cameras=cameras,
        T_b_c=T_b_c_arr,
        depth_scale=float(ds),
        depth_invalid=tuple(float(x) for x in di),
        rig=Rig(kind=rig["kind"], camera=_camera(rig["camera"], where, "rig.camera"), baseline=float(b)),
        T_c_c0=_pose(h["T_c_c0"], where, "T_c_c0"),
        T_out_w=_pose(h["T_out_w"], where, "T_out_w"),
        features=h["features"],
        coloured=h["coloured"],
        vocabulary=vocabulary,
        **arrays,
    )


# --- the arrays' consistency -----------------------------------------------------------------------------


def check_map(m: SlamMap, where: str = "map") -> None:
    """Raise MapFileError (naming ``where`` and the member) unless every array has its dtype and shape and
    the map is consistent (module docstring)."""
    K, L, N, B, P = _counts(m)
    dtype, D = _DESCRIPTORS.get(m.descriptor_metric, (None, -1))
    dims: dict[str, int] = {"K": K, "L": L, "N": N, "B": B, "B+1": B + 1, "P": P, "D": D}
    for name, (want, shape) in _ARRAYS.items():
        a = getattr(m, name)
        _check(isinstance(a, np.ndarray), where, f"{name}.npy is not an array")
        want_dtype = dtype if want is None else want
        want_shape = tuple(dims[s] if isinstance(s, str) else s for s in shape)
        # a count that is not known (its own array is not one) is shown by its name
        text = ", ".join(str(n) if n >= 0 else str(s) for n, s in zip(want_shape, shape, strict=True))
        _check(
            a.dtype == want_dtype and a.shape == want_shape,
            where,
            f"{name}.npy must be ({text}{',' if len(shape) == 1 else ''}) {want_dtype}, got {a.shape} {a.dtype}",
        )
    # keyframes: distinct ids in time order, rigid poses
    _check(bool((m.kf_ids >= 0).all()), where, "kf_ids.npy has a negative id")
    _check(np.unique(m.kf_ids).size == K, where, "kf_ids.npy has a repeated keyframe id")
    _check(bool((np.diff(m.kf_t_ns) > 0).all()), where, "kf_t_ns.npy must increase strictly (time order)")
    _check(bool((m.kf_frame_seq >= 0).all()), where, "kf_frame_seq.npy has a negative frame number")
    rigid = is_se3(m.kf_T_w_c) if K else np.ones(0, bool)
    if not rigid.all():
        i = int(np.flatnonzero(~rigid)[0])
        raise MapFileError(
            f"{where}: kf_T_w_c.npy: the pose of keyframe {int(m.kf_ids[i])} (row {i}) is not a finite SE(3) "
            "matrix"
        )
    # landmarks: increasing ids, finite points, known states
    _check(bool((m.lm_ids >= 0).all()), where, "lm_ids.npy has a negative id")
    _check(bool((np.diff(m.lm_ids) > 0).all()), where, "lm_ids.npy must increase strictly")
    _first_non_finite(m.lm_p_w, "lm_p_w", where)
    if m.descriptor_metric == "l2":
        _first_non_finite(m.lm_descriptors, "lm_descriptors", where)
    _check(
        bool((m.lm_state < len(LANDMARK_STATES)).all()),
        where,
        f"lm_state.npy has a code outside 0 .. {len(LANDMARK_STATES) - 1} ({', '.join(LANDMARK_STATES)})",
    )
    _check(m.coloured or not m.lm_colour.any(), where, "lm_colour.npy has colours but the header says none")
    # observations: of known keyframes and landmarks, grouped by keyframe in keyframe order, each pair once
    kf_row = _rows(m.kf_ids, m.obs_kf_ids, "obs_kf_ids", "kf_ids", where)
    lm_row = np.searchsorted(m.lm_ids, m.obs_lm_ids)
    known = (lm_row < L) & (m.lm_ids[np.minimum(lm_row, max(L - 1, 0))] == m.obs_lm_ids) if L else lm_row < 0
    if not known.all():
        i = int(np.flatnonzero(~known)[0])
        raise MapFileError(
            f"{where}: obs_lm_ids.npy: row {i} names landmark {int(m.obs_lm_ids[i])}, not in lm_ids"
        )
    _check(
        bool((np.diff(kf_row) >= 0).all()),
        where,
        "obs_kf_ids.npy must be grouped by keyframe in kf_ids order",
    )
    pairs = kf_row.astype(np.int64) * max(L, 1) + lm_row
    _check(np.unique(pairs).size == N, where, "obs_kf_ids/obs_lm_ids: a keyframe observes a landmark twice")
    _first_non_finite(m.obs_uv, "obs_uv", where)
    _check(not np.isinf(m.obs_u_right).any(), where, "obs_u_right.npy has an infinite value (NaN: none)")
    if m.rig.kind == "mono":
        _check(bool(np.isnan(m.obs_u_right).all()), where, "obs_u_right.npy must be NaN for a mono rig")
    # bags of words
    if m.vocabulary is None:
        _check(B == 0 and P == 0, where, "bow_*.npy hold bags of words but the header names no vocabulary")
    bow_row = _rows(m.kf_ids, m.bow_kf_ids, "bow_kf_ids", "kf_ids", where)
    _check(bool((np.diff(bow_row) > 0).all()), where, "bow_kf_ids.npy must be distinct, in kf_ids order")
    s = m.bow_start
    _check(
        s[0] == 0 and s[-1] == P and bool((np.diff(s) >= 0).all()),
        where,
        f"bow_start.npy must rise from 0 to {P} (the number of postings)",
    )
    if P:
        assert m.vocabulary is not None
        n_words = m.vocabulary.n_words
        _check(
            int(m.bow_words.min()) >= 0 and int(m.bow_words.max()) < n_words,
            where,
            f"bow_words.npy has a word outside 0 .. {n_words - 1}",
        )
        first = np.zeros(P, bool)
        first[s[:-1][np.diff(s) > 0]] = True  # the first posting of each keyframe
        _check(
            bool((np.diff(m.bow_words.astype(np.int64))[~first[1:]] > 0).all()),
            where,
            "bow_words.npy must increase strictly within a keyframe",
        )
        w = m.bow_weights
        _check(bool((np.isfinite(w) & (w > 0)).all()), where, "bow_weights.npy must be finite and > 0")
        sums = np.add.reduceat(w, s[:-1][np.diff(s) > 0])
        _check(bool((np.abs(sums - 1.0) < 1e-9).all()), where, "bow_weights.npy must sum to 1 per keyframe")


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


# --- bytes and files -------------------------------------------------------------------------------------


def _npy(a: NDArray[Any]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def map_bytes(m: SlamMap, where: str = "map") -> bytes:
    """The file's bytes (module docstring); MapFileError if the map is not consistent."""
    check_map(m, where)
    payload = {"header.json": json.dumps(_header(m), indent=1, sort_keys=True).encode() + b"\n"}
    payload.update({f"{name}.npy": _npy(getattr(m, name)) for name in _ARRAYS})
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for name in _MEMBERS:
            info = zipfile.ZipInfo(name, date_time=_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, payload[name], compresslevel=6)
    return out.getvalue()


def save_map(m: SlamMap, path: str | os.PathLike[str]) -> None:
    """Write ``m`` to ``path`` atomically: a temporary file beside it, flushed to disk, then renamed over
    it, so that ``path`` is the old file or the whole new one, never a part (a crash mid-write)."""
    p = Path(path)
    data = map_bytes(m, str(p))
    if p.is_dir():
        raise MapFileError(f"{p}: is a directory")
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
        tmp = None
    except OSError as e:
        raise MapFileError(f"{p}: cannot write ({e.strerror or e})") from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def _array(zf: zipfile.ZipFile, name: str, where: str) -> NDArray[Any]:
    try:
        data = zf.read(name)
    except KeyError:
        raise MapFileError(f"{where}: member {name} is missing") from None
    try:
        return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
    except (ValueError, EOFError, OSError) as e:
        raise MapFileError(f"{where}: member {name} is not a valid .npy array ({e})") from None


def map_from_bytes(data: bytes, where: str = "map") -> SlamMap:
    """A map read from a file's bytes and checked (module docstring); ``where`` names the file in errors."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except _DAMAGED as e:
        raise MapFileError(f"{where}: not a map file (not a zip archive: {e})") from None
    try:
        with zf:
            try:
                header_bytes = zf.read("header.json")
            except KeyError:
                raise MapFileError(f"{where}: not a map file (member header.json is missing)") from None
            try:
                header = json.loads(header_bytes)
            except (ValueError, UnicodeDecodeError) as e:
                raise MapFileError(f"{where}: header.json is not valid JSON ({e})") from None
            _check(isinstance(header, dict), where, "header.json is not a JSON object")
            fmt = header.get("format")
            _check(fmt == FORMAT, where, f"not a map file (format is {fmt!r}, not {FORMAT!r})")
            version = header.get("version")
            _check(
                version == VERSION,
                where,
                f"version {version!r} is not supported (this reader reads version {VERSION})",
            )
            extra = sorted(set(zf.namelist()) - set(_MEMBERS))
            _check(not extra, where, f"unknown member {', '.join(extra)}")
            arrays = {name: _array(zf, f"{name}.npy", where) for name in _ARRAYS}
    except MapFileError:
        raise
    except _DAMAGED as e:  # a CRC mismatch, a cut member, a damaged directory entry
        raise MapFileError(f"{where}: corrupted ({type(e).__name__}: {e})") from None
    m = _from_header(header, arrays, where)
    counts = header["counts"]
    _check(
        isinstance(counts, dict) and set(counts) == set(_COUNTS) and all(_is_int(v) for v in counts.values()),
        where,
        f"header counts must give the integers {', '.join(_COUNTS)}",
    )
    check_map(m, where)
    _check(
        header["descriptor_metric"] == m.descriptor_metric,
        where,
        f"header descriptor_metric is {header['descriptor_metric']}, lm_descriptors.npy holds "
        f"{m.descriptor_metric} descriptors",
    )
    for key, n in zip(_COUNTS, _counts(m), strict=True):
        _check(counts[key] == n, where, f"header counts.{key} is {counts[key]}, the arrays hold {n}")
    for a in arrays.values():
        a.setflags(write=False)  # a frozen map: its arrays too
    return m


def load_map(path: str | os.PathLike[str]) -> SlamMap:
    """Read and check a map file (module docstring); MapFileError naming the file when it is not valid."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise MapFileError(f"{p}: cannot read ({e.strerror or e})") from None
    return map_from_bytes(data, str(p))


def map_summary(m: SlamMap) -> dict[str, Any]:
    """What ``slam-service map info`` prints: the format, the sensor and the counts."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "sensor": m.sensor,
        "odometry": m.odometry,
        "gps": m.gps,
        "rig": m.rig.kind,
        "descriptor_metric": m.descriptor_metric,
        "keyframes": len(m.kf_ids),
        "landmarks": len(m.lm_ids),
        "landmark_states": {s: int((m.lm_state == i).sum()) for i, s in enumerate(LANDMARK_STATES)},
        "observations": len(m.obs_kf_ids),
        "vocabulary": None if m.vocabulary is None else m.vocabulary.digest,
        "bow_keyframes": len(m.bow_kf_ids),
        "t_first_ns": int(m.kf_t_ns[0]) if len(m.kf_t_ns) else None,
        "t_last_ns": int(m.kf_t_ns[-1]) if len(m.kf_t_ns) else None,
    }
