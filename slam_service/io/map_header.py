"""The map file's ``header.json`` (``io/map_file.py``): a map's metadata (sensor, cameras, rig, frames,
features, vocabulary, counts) as JSON and back, every field checked."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, cast, get_args

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import is_se3
from slam_service.io.slam_map import (
    COUNTS,
    DESCRIPTORS,
    FloatArray,
    MapFileError,
    SlamMap,
    VocabularyId,
    counts,
    require,
)
from slam_service.messages import Rig, SensorKind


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
    require(isinstance(value, dict), where, f"header {name} must be a camera object")
    keys = ("width", "height", "fu", "fv", "cu", "cv", "skew", "distortion")
    require(set(value) == set(keys), where, f"header {name} must have the keys {', '.join(keys)}")
    for k in ("width", "height"):
        require(_is_int(value[k]), where, f"header {name}.{k} must be an integer, got {value[k]!r}")
    for k in ("fu", "fv", "cu", "cv", "skew"):
        require(_is_number(value[k]), where, f"header {name}.{k} must be a number, got {value[k]!r}")
    d = value["distortion"]
    try:
        dist: RadTan | Equidistant | None = None
        if d is not None:
            models: dict[str, tuple[Callable[..., Any], tuple[str, ...]]] = {
                "radtan": (RadTan, ("k1", "k2", "p1", "p2", "k3")),
                "equidistant": (Equidistant, ("k1", "k2", "k3", "k4")),
            }
            require(
                isinstance(d, dict) and d.get("model") in models,
                where,
                f"header {name}.distortion must be null or a radtan or equidistant model",
            )
            make, ks = models[d["model"]]
            require(
                set(d) == {"model", *ks}, where, f"header {name}.distortion must have model, {', '.join(ks)}"
            )
            require(all(_is_number(d[k]) for k in ks), where, f"header {name}.distortion needs numbers")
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
    require(ok, where, f"header {name} must be a 4x4 list of finite numbers")
    T = np.array(value, dtype=np.float64)
    require(bool(is_se3(T)), where, f"header {name} is not in SE(3)")
    return T


def header_json(m: SlamMap) -> dict[str, Any]:
    """``header.json``'s fields of ``m`` but ``format`` and ``version`` (``io/map_file.py``)."""
    return {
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
        "counts": dict(zip(COUNTS, counts(m), strict=True)),
    }


def map_from_header(h: dict[str, Any], arrays: dict[str, NDArray[Any]], where: str) -> SlamMap:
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
    require(not missing, where, f"header.json lacks {', '.join(missing)}")
    extra = sorted(set(h) - set(keys))
    require(not extra, where, f"header.json has unknown keys {', '.join(extra)}")
    sensor = h["sensor"]
    require(sensor in get_args(SensorKind), where, f"header sensor {sensor!r} is not a sensor")
    for k in ("odometry", "gps", "coloured"):
        require(isinstance(h[k], bool), where, f"header {k} must be true or false, got {h[k]!r}")
    setup = h["setup"]
    require(
        isinstance(setup, dict) and set(setup) == {"cameras", "T_b_c", "depth_scale", "depth_invalid"},
        where,
        "header setup must have the keys cameras, T_b_c, depth_scale, depth_invalid",
    )
    cams, T_b_c = setup["cameras"], setup["T_b_c"]
    n_cam = 2 if sensor.startswith("stereo") else 1
    require(
        isinstance(cams, list) and len(cams) == n_cam,
        where,
        f"header setup.cameras must list {n_cam} camera(s) for sensor {sensor}",
    )
    require(
        isinstance(T_b_c, list) and len(T_b_c) == n_cam,
        where,
        f"header setup.T_b_c must list {n_cam} pose(s) for sensor {sensor}",
    )
    cameras = tuple(_camera(c, where, f"setup.cameras[{i}]") for i, c in enumerate(cams))
    T_b_c_arr = np.stack([_pose(T, where, f"setup.T_b_c[{i}]") for i, T in enumerate(T_b_c)])
    ds, di = setup["depth_scale"], setup["depth_invalid"]
    require(_is_number(ds) and ds > 0, where, f"header setup.depth_scale must be a number > 0, got {ds!r}")
    require(
        isinstance(di, list) and len(di) >= 1 and all(_is_number(x) for x in di),
        where,
        "header setup.depth_invalid must be a list of numbers",
    )
    rig = h["rig"]
    require(
        isinstance(rig, dict) and set(rig) == {"kind", "camera", "baseline"},
        where,
        "header rig must have the keys kind, camera, baseline",
    )
    require(
        rig["kind"] in ("mono", "stereo"), where, f"header rig.kind {rig['kind']!r} is not mono or stereo"
    )
    want_kind = "mono" if sensor.startswith("mono") else "stereo"
    require(rig["kind"] == want_kind, where, f"header rig.kind must be {want_kind} for sensor {sensor}")
    b = rig["baseline"]
    require(
        _is_number(b) and (b > 0 if want_kind == "stereo" else b >= 0),
        where,
        f"header rig.baseline {b!r} must be a number, > 0 for a stereo rig",
    )
    require(isinstance(h["features"], dict), where, "header features must be an object")
    metric = h["descriptor_metric"]
    require(metric in DESCRIPTORS, where, f"header descriptor_metric {metric!r} is not hamming or l2")
    voc = h["vocabulary"]
    vocabulary = None
    if voc is not None:
        require(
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


def check_against_header(h: dict[str, Any], m: SlamMap, where: str) -> None:
    """The header's counts and descriptor metric are those of the map's (checked) arrays."""
    c = h["counts"]
    require(
        isinstance(c, dict) and set(c) == set(COUNTS) and all(_is_int(v) for v in c.values()),
        where,
        f"header counts must give the integers {', '.join(COUNTS)}",
    )
    require(
        h["descriptor_metric"] == m.descriptor_metric,
        where,
        f"header descriptor_metric is {h['descriptor_metric']}, lm_descriptors.npy holds "
        f"{m.descriptor_metric} descriptors",
    )
    for key, n in zip(COUNTS, counts(m), strict=True):
        require(c[key] == n, where, f"header counts.{key} is {c[key]}, the arrays hold {n}")
