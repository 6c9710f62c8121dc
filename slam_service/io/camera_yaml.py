"""``camera.yaml``: the calibration of a sequence without one of its own.

The format is that of ``../shared/data/tum_7scenes_a/camera.yaml``::

    model: pinhole            # pinhole | fisheye
    width: 640
    height: 480
    fu: 585.0
    fv: 585.0
    cu: 320.0                 # pixel (0, 0) is the centre of the top-left pixel (DESIGN.md)
    cv: 240.0
    skew: 0.0                 # optional, default 0
    distortion: {model: radtan, k1: 0.0, k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0}
    depth_scale: 1000.0       # optional: depth image value per metre
    depth_invalid: [0, 65535] # optional: depth values that mean "no measurement"
    T_b_c: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # optional, camera -> body

``model: pinhole`` takes ``distortion.model`` ``radtan`` (k1, k2 required; p1, p2, k3 default 0, the
notes' 2.1 radial model is p1 = p2 = k3 = 0) or ``none``; ``model: fisheye`` takes ``equidistant``
(k1..k4, all required). ``T_b_c`` may be a 4x4 nested list, 16 numbers row-major, or EuRoC's
``{rows: 4, cols: 4, data: [...]}``. Validation is strict: unknown or duplicate keys, wrong types and
out-of-range values are a :class:`CameraYamlError` naming the file, the field and its line.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan
from slam_service.geometry.rotations import ROTATION_TOL, is_rotation_matrix

FloatArray = NDArray[np.float64]

_TOP_KEYS = ("model", "width", "height", "fu", "fv", "cu", "cv", "skew", "distortion")
_OPTIONAL_KEYS = ("depth_scale", "depth_invalid", "T_b_c")
_REQUIRED = ("model", "width", "height", "fu", "fv", "cu", "cv")
_DIST_KEYS = {
    "radtan": (("k1", "k2"), ("p1", "p2", "k3")),
    "equidistant": (("k1", "k2", "k3", "k4"), ()),
    "none": ((), ()),
}
# YAML 1.1 (PyYAML) reads "1e-5" as a string: such strings are accepted as numbers.
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


class CameraYamlError(ValueError):
    """A malformed camera.yaml / sensor.yaml: ``file:line: field 'x': what is wrong``."""


@dataclass(frozen=True, eq=False)
class CameraConfig:
    """A camera.yaml: the camera model, the depth encoding and, optionally, ``T_b_c`` (camera -> body)."""

    camera: CameraModel
    depth_scale: float | None = None
    depth_invalid: tuple[int, ...] = ()
    T_b_c: FloatArray | None = None


# ------------------------------------------------------------------------------------- yaml helpers
@dataclass(frozen=True)
class YamlDoc:
    """A parsed YAML document with the 1-based line of every mapping key (dotted path, e.g. 'a.b')."""

    data: Any
    lines: dict[str, int]
    name: str

    def where(self, path: str) -> str:
        """``file:line`` of key ``path``, else of its nearest enclosing key, else just ``file``."""
        p = path
        while p:
            if p in self.lines:
                return f"{self.name}:{self.lines[p]}"
            p = re.sub(r"(\.[^.\[]*|\[\d+\])$", "", p) if re.search(r"[.\[]", p) else ""
        return self.name

    def error(self, path: str, message: str) -> CameraYamlError:
        return CameraYamlError(f"{self.where(path)}: field {path!r}: {message}")


def load_yaml(text: str, name: str) -> YamlDoc:
    """Parse YAML (safe loader) keeping key lines; duplicate keys and syntax errors name their line."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            raise CameraYamlError(f"{name}: empty YAML document")
        lines: dict[str, int] = {}
        _collect_lines(node, "", lines, name)
        data = loader.construct_document(node)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"{name}:{mark.line + 1}" if mark is not None else name
        raise CameraYamlError(f"{where}: invalid YAML ({e.problem or e.context})") from None
    except yaml.YAMLError as e:
        raise CameraYamlError(f"{name}: invalid YAML ({e})") from None
    finally:
        loader.dispose()
    return YamlDoc(data=data, lines=lines, name=name)


def _collect_lines(node: yaml.Node, prefix: str, out: dict[str, int], name: str) -> None:
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = str(key_node.value)
            path = f"{prefix}.{key}" if prefix else key
            if path in out:
                raise CameraYamlError(
                    f"{name}:{key_node.start_mark.line + 1}: field {path!r} appears twice "
                    f"(first on line {out[path]})"
                )
            out[path] = key_node.start_mark.line + 1
            _collect_lines(value_node, path, out, name)


def _to_number(v: Any) -> float | None:
    """A finite float from a YAML value, or None (booleans and non-numeric strings are not numbers)."""
    if isinstance(v, str) and _NUMBER.match(v.strip()):
        v = float(v)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
        return None
    return float(v)


def get_number(doc: YamlDoc, mapping: dict[str, Any], key: str, path: str | None = None) -> float:
    """A finite real number field (ints accepted; booleans and non-numeric strings are not)."""
    f = _to_number(mapping[key])
    if f is None:
        raise doc.error(path or key, f"must be a finite number, got {mapping[key]!r}")
    return f


def get_int(doc: YamlDoc, mapping: dict[str, Any], key: str, path: str | None = None) -> int:
    """An integer field (a float like 640.0 is not accepted: sizes are counts)."""
    p = path or key
    v = mapping[key]
    if isinstance(v, bool) or not isinstance(v, int):
        raise doc.error(p, f"must be an integer, got {v!r}")
    return v


def get_numbers(doc: YamlDoc, value: Any, path: str, count: int | None = None) -> list[float]:
    """A list of finite numbers (of length ``count`` if given)."""
    if not isinstance(value, list):
        raise doc.error(path, f"must be a list of numbers, got {value!r}")
    if count is not None and len(value) != count:
        raise doc.error(path, f"must have {count} numbers, got {len(value)}")
    out = []
    for i, v in enumerate(value):
        f = _to_number(v)
        if f is None:
            raise doc.error(path, f"element {i} must be a finite number, got {v!r}")
        out.append(f)
    return out


def get_transform(doc: YamlDoc, value: Any, path: str) -> FloatArray:
    """A rigid 4x4 transform: nested 4x4 list, 16 numbers, or EuRoC ``{rows, cols, data}``."""
    if isinstance(value, dict):
        extra = set(value) - {"rows", "cols", "data"}
        if extra:
            raise doc.error(path, f"unknown keys {sorted(extra)} (expected rows, cols, data)")
        for k in ("rows", "cols"):
            if k in value and value[k] != 4:
                raise doc.error(f"{path}.{k}", f"must be 4, got {value[k]!r}")
        if "data" not in value:
            raise doc.error(path, "has no 'data' list")
        flat = get_numbers(doc, value["data"], f"{path}.data", 16)
    elif isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) for r in value):
        flat = [x for i, r in enumerate(value) for x in get_numbers(doc, r, f"{path}[{i}]", 4)]
    else:
        flat = get_numbers(doc, value, path, 16)
    T = np.array(flat, dtype=np.float64).reshape(4, 4)
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise doc.error(path, f"last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not bool(is_rotation_matrix(T[:3, :3], ROTATION_TOL)):
        err = float(np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max())
        raise doc.error(path, f"rotation block is not orthonormal (max|R^T R - I| = {err:.3g})")
    return T


def check_keys(
    doc: YamlDoc, mapping: Any, path: str, allowed: tuple[str, ...], required: tuple[str, ...]
) -> None:
    """``mapping`` is a dict with only ``allowed`` keys and every ``required`` one."""
    if not isinstance(mapping, dict):
        raise doc.error(path or "(document)", f"must be a mapping, got {type(mapping).__name__}")
    for k in mapping:
        if k not in allowed:
            p = f"{path}.{k}" if path else str(k)
            raise doc.error(p, f"unknown field (allowed: {', '.join(allowed)})")
    for k in required:
        if k not in mapping:
            p = f"{path}.{k}" if path else k
            raise CameraYamlError(f"{doc.where(path) if path else doc.name}: required field {p!r} is missing")


# ------------------------------------------------------------------------------------------- reader
def parse_camera_yaml(text: str, name: str) -> CameraConfig:
    """Parse camera.yaml text (``name`` is used in error messages)."""
    doc = load_yaml(text, name)
    d = doc.data
    check_keys(doc, d, "", _TOP_KEYS + _OPTIONAL_KEYS, _REQUIRED)
    model = d["model"]
    if model not in ("pinhole", "fisheye"):
        raise doc.error("model", f"must be 'pinhole' or 'fisheye', got {model!r}")
    width, height = get_int(doc, d, "width"), get_int(doc, d, "height")
    for k, v in (("width", width), ("height", height)):
        if v <= 0:
            raise doc.error(k, f"must be > 0, got {v}")
    fu, fv = get_number(doc, d, "fu"), get_number(doc, d, "fv")
    for k, f in (("fu", fu), ("fv", fv)):
        if f <= 0.0:
            raise doc.error(k, f"must be > 0, got {f}")
    cu, cv = get_number(doc, d, "cu"), get_number(doc, d, "cv")
    skew = get_number(doc, d, "skew") if "skew" in d else 0.0
    distortion = _parse_distortion(doc, d.get("distortion"), model)
    depth_scale = None
    if d.get("depth_scale") is not None:
        depth_scale = get_number(doc, d, "depth_scale")
        if depth_scale <= 0.0:
            raise doc.error("depth_scale", f"must be > 0, got {depth_scale}")
    depth_invalid: tuple[int, ...] = ()
    if d.get("depth_invalid") is not None:
        raw = d["depth_invalid"]
        if not isinstance(raw, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in raw):
            raise doc.error("depth_invalid", f"must be a list of integers, got {raw!r}")
        if any(v < 0 for v in raw):
            raise doc.error("depth_invalid", f"values must be >= 0, got {raw!r}")
        depth_invalid = tuple(raw)
    T_b_c = get_transform(doc, d["T_b_c"], "T_b_c") if d.get("T_b_c") is not None else None
    try:
        camera = CameraModel(width, height, fu, fv, cu, cv, skew=skew, distortion=distortion)
    except CameraError as e:
        raise CameraYamlError(f"{name}: invalid camera: {e}") from None
    return CameraConfig(camera=camera, depth_scale=depth_scale, depth_invalid=depth_invalid, T_b_c=T_b_c)


def _parse_distortion(doc: YamlDoc, dist: Any, model: str) -> RadTan | Equidistant | None:
    if dist is None:
        if model == "fisheye":
            raise CameraYamlError(
                f"{doc.where('model')}: field 'distortion' is required for model 'fisheye' "
                "({model: equidistant, k1, k2, k3, k4})"
            )
        return None
    if not isinstance(dist, dict) or "model" not in dist:
        raise doc.error("distortion", f"must be a mapping with a 'model' key, got {dist!r}")
    kind = dist["model"]
    if kind not in _DIST_KEYS:
        raise doc.error("distortion.model", f"must be radtan, equidistant or none, got {kind!r}")
    allowed_for = {"pinhole": ("radtan", "none"), "fisheye": ("equidistant",)}[model]
    if kind not in allowed_for:
        raise doc.error("distortion.model", f"{kind!r} does not go with model {model!r} (use {allowed_for})")
    required, optional = _DIST_KEYS[kind]
    check_keys(doc, dist, "distortion", ("model", *required, *optional), required)
    k = {
        key: get_number(doc, dist, key, f"distortion.{key}") for key in (*required, *optional) if key in dist
    }
    try:
        if kind == "radtan":
            return RadTan(**k)
        if kind == "equidistant":
            return Equidistant(**k)
    except CameraError as e:
        raise doc.error("distortion", str(e)) from None
    return None


def read_camera_yaml(path: str | os.PathLike[str]) -> CameraConfig:
    """Read a camera.yaml file from disk."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise CameraYamlError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CameraYamlError(f"{p}: cannot read ({e})") from None
    return parse_camera_yaml(text, str(p))


# ------------------------------------------------------------------------------------------- writer
def _num(x: float) -> str:
    """A float that YAML 1.1 reads back as the same float (it needs '.' and a signed exponent)."""
    s = repr(float(x))
    if "e" in s:
        mant, exp = s.split("e")
        if "." not in mant:
            mant += ".0"
        if exp[0] not in "+-":
            exp = "+" + exp
        s = f"{mant}e{exp}"
    return s


def format_camera_yaml(
    config: CameraConfig, comment: str | None = None, field_comments: Mapping[str, str] | None = None
) -> str:
    """camera.yaml text of ``config`` (floats written exactly, so parsing gives the same values).

    ``comment`` lines head the file; ``field_comments`` maps a top-level field (e.g. ``depth_scale``)
    to a comment written at the end of its line.
    """
    c = config.camera
    d = c.distortion
    notes = dict(field_comments or {})
    unknown = set(notes) - set(_TOP_KEYS + _OPTIONAL_KEYS)
    if unknown:
        raise ValueError(f"field_comments: unknown fields {sorted(unknown)}")
    fields = [
        ("model", "fisheye" if isinstance(d, Equidistant) else "pinhole"),
        ("width", str(int(c.width))),
        ("height", str(int(c.height))),
        ("fu", _num(c.fu)),
        ("fv", _num(c.fv)),
        ("cu", _num(c.cu)),
        ("cv", _num(c.cv)),
        ("skew", _num(c.skew)),
    ]
    if isinstance(d, RadTan):
        ks = ", ".join(f"{k}: {_num(getattr(d, k))}" for k in ("k1", "k2", "p1", "p2", "k3"))
        fields.append(("distortion", f"{{model: radtan, {ks}}}"))
    elif isinstance(d, Equidistant):
        ks = ", ".join(f"{k}: {_num(getattr(d, k))}" for k in ("k1", "k2", "k3", "k4"))
        fields.append(("distortion", f"{{model: equidistant, {ks}}}"))
    else:
        fields.append(("distortion", "{model: none}"))
    if config.depth_scale is not None:
        fields.append(("depth_scale", _num(config.depth_scale)))
    if config.depth_invalid:
        fields.append(("depth_invalid", f"[{', '.join(str(int(v)) for v in config.depth_invalid)}]"))
    if config.T_b_c is not None:
        T = np.asarray(config.T_b_c, dtype=np.float64).reshape(4, 4)
        rows = ", ".join("[" + ", ".join(_num(x) for x in row) + "]" for row in T)
        fields.append(("T_b_c", f"[{rows}]"))
    lines = [f"# {line}" for line in (comment or "").splitlines()]
    for key, value in fields:
        lines.append(f"{key}: {value}" + (f"   # {notes[key]}" if key in notes else ""))
    return "\n".join(lines) + "\n"


def write_camera_yaml(
    path: str | os.PathLike[str],
    config: CameraConfig,
    comment: str | None = None,
    field_comments: Mapping[str, str] | None = None,
) -> None:
    """Write ``config`` as camera.yaml (atomically: a temporary file renamed over ``path``)."""
    p = Path(path)
    text = format_camera_yaml(config, comment, field_comments)
    parse_camera_yaml(text, str(p))  # what is written must read back
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
