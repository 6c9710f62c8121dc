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
- ``lm_p_w.npy`` (L, 3) float64: positions in W [m; a mono map without IMU or odometry: its own unit], finite.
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

The map in memory is :class:`SlamMap` (``io/slam_map.py``, with the checks of its arrays); the header's
fields are read and written by ``io/map_header.py``.

Version rule: a reader reads its own version only; any change of a member's or a header key's meaning,
dtype or shape, or one added or removed, is a new version (a reader refuses members and keys it does not
know). Members are deflated with a fixed timestamp, so the same map
gives the same file bit for bit. :func:`load_map` checks everything above and raises one
:class:`MapFileError` naming the file, the member or field and what is wrong.

What a loader that continues a map must do (``--map-in``, not built yet): refuse a run whose setup differs
from ``setup`` (cameras, extrinsics, depth settings), whose ``features`` differ, or whose vocabulary has
another digest (``SlamMap.require_vocabulary``); rebuild the frontend's ``LocalMap`` with rows 0 ..
max(lm_ids) (rows not saved dead, ``alive`` = ``lm_tracked``, colours back to BGR, each keyframe's
``KeyframeRecord`` from its observations) and the backend's ``GlobalMap`` (keyframes with their
observations in order, landmarks with their state; the new window starts empty, so active ones become
dormant); add the bags of words to a ``PlaceIndex``; give new keyframes and landmarks ids above the map's;
relocalise before tracking (the map's W is not the new run's first camera).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Final

from numpy.typing import NDArray

from slam_service.io.array_zip import DAMAGED, npy_bytes, read_npy, zip_bytes
from slam_service.io.map_header import check_against_header, header_json, map_from_header
from slam_service.io.slam_map import (
    ARRAYS,
    LANDMARK_STATES,
    MapFileError,
    SlamMap,
    VocabularyId,
    check_map,
    require,
)

__all__ = [
    "FORMAT",
    "LANDMARK_STATES",
    "VERSION",
    "MapFileError",
    "SlamMap",
    "VocabularyId",
    "check_map",
    "load_map",
    "map_bytes",
    "map_from_bytes",
    "map_summary",
    "save_map",
]

FORMAT: Final = "slam-service-map"
VERSION: Final = 1
_MEMBERS: Final = ("header.json", *(f"{name}.npy" for name in ARRAYS))


def map_bytes(m: SlamMap, where: str = "map") -> bytes:
    """The file's bytes (module docstring); MapFileError if the map is not consistent."""
    check_map(m, where)
    try:
        text = json.dumps({"format": FORMAT, "version": VERSION, **header_json(m)}, indent=1, sort_keys=True)
    except (TypeError, ValueError) as e:  # features holding something JSON cannot write
        raise MapFileError(f"{where}: the header cannot be written as JSON ({e})") from None
    # the reader's checks of the header too: a map that is written reads back
    _validated(json.loads(text), {name: getattr(m, name) for name in ARRAYS}, where)
    payload = {"header.json": text.encode() + b"\n"}
    payload.update({f"{name}.npy": npy_bytes(getattr(m, name)) for name in ARRAYS})
    # the fastest level: most of a map is floats, which deflate hardly shrinks at any level
    return zip_bytes(payload, _MEMBERS, compresslevel=1)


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


def map_from_bytes(data: bytes, where: str = "map") -> SlamMap:
    """A map read from a file's bytes and checked (module docstring); ``where`` names the file in errors."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except DAMAGED as e:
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
            require(isinstance(header, dict), where, "header.json is not a JSON object")
            fmt = header.get("format")
            require(fmt == FORMAT, where, f"not a map file (format is {fmt!r}, not {FORMAT!r})")
            version = header.get("version")
            require(
                version == VERSION,
                where,
                f"version {version!r} is not supported (this reader reads version {VERSION})",
            )
            extra = sorted(set(zf.namelist()) - set(_MEMBERS))
            require(not extra, where, f"unknown member {', '.join(extra)}")
            arrays = {name: read_npy(zf, f"{name}.npy", where, MapFileError) for name in ARRAYS}
    except MapFileError:
        raise
    except DAMAGED as e:  # a CRC mismatch, a cut member, a damaged directory entry
        raise MapFileError(f"{where}: corrupted ({type(e).__name__}: {e})") from None
    m = _validated(header, arrays, where)
    for a in arrays.values():
        a.setflags(write=False)  # a frozen map: its arrays too
    return m


def _validated(header: dict[str, Any], arrays: dict[str, NDArray[Any]], where: str) -> SlamMap:
    """The map a header and its arrays describe, once every check passed (module docstring)."""
    m = map_from_header(header, arrays, where)
    check_map(m, where)
    check_against_header(header, m, where)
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
