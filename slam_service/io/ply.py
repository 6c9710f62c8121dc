"""PLY point clouds with optional RGB colours: writer and reader.

Written files hold one ``vertex`` element with ``x y z`` (``double`` or ``float``) and, with colours,
``uchar red green blue``; ``binary_little_endian`` by default, or ``ascii``. The reader accepts the
three PLY encodings (ascii, binary little / big endian), any scalar type, extra properties and other
elements (including list properties, e.g. faces), and returns the vertices' x, y, z and, if present,
red, green, blue. A malformed file is a :class:`PlyError` naming the file and the header or body line
(ascii) or the byte offset (binary). Reference: Greg Turk, "The PLY Polygon File Format" (1994).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
UInt8Array = NDArray[np.uint8]
PlyFormat = Literal["ascii", "binary_little_endian", "binary_big_endian"]

_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


class PlyError(ValueError):
    """A malformed PLY file (``file:line: ...`` or ``file: byte N: ...``) or points that cannot be written."""


@dataclass(eq=False)
class PointCloud:
    """Points (N, 3) [m] and optional colours (N, 3) uint8 RGB."""

    points: FloatArray
    colors: UInt8Array | None = None


@dataclass(frozen=True)
class _Property:
    name: str
    dtype: str  # numpy type code without byte order
    count_dtype: str | None = None  # list properties: type of the length prefix


@dataclass
class _Element:
    name: str
    count: int
    line: int
    properties: list[_Property]


def _check_cloud(points: ArrayLike, colors: ArrayLike | None) -> tuple[FloatArray, UInt8Array | None]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PlyError(f"points must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise PlyError(f"points must be finite (row {int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])})")
    if colors is None:
        return p, None
    c_in = np.asarray(colors)
    if c_in.shape != p.shape:
        raise PlyError(f"colors must have shape {p.shape}, got {c_in.shape}")
    if not np.issubdtype(c_in.dtype, np.integer) or (c_in.size and (c_in.min() < 0 or c_in.max() > 255)):
        raise PlyError("colors must be integers in [0, 255]")
    return p, c_in.astype(np.uint8)


def format_ply(
    points: ArrayLike,
    colors: ArrayLike | None = None,
    *,
    binary: bool = True,
    precision: Literal["double", "float"] = "double",
    comment: str | None = None,
) -> bytes:
    """PLY bytes of a point cloud (binary little endian or ascii; coordinates double or float)."""
    p, c = _check_cloud(points, colors)
    if precision not in ("double", "float"):
        raise PlyError(f"precision must be 'double' or 'float', got {precision!r}")
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0"]
    header += [f"comment {line}" for line in (comment or "").splitlines()]
    header += [f"element vertex {p.shape[0]}"]
    header += [f"property {precision} {axis}" for axis in "xyz"]
    if c is not None:
        header += [f"property uchar {ch}" for ch in ("red", "green", "blue")]
    header += ["end_header"]
    head = ("\n".join(header) + "\n").encode("ascii")
    ftype = "<f8" if precision == "double" else "<f4"
    if binary:
        fields: list[tuple[str, str]] = [(a, ftype) for a in "xyz"]
        if c is not None:
            fields += [(ch, "u1") for ch in ("red", "green", "blue")]
        rec = np.empty(p.shape[0], dtype=np.dtype(fields))
        for i, a in enumerate("xyz"):
            rec[a] = p[:, i]
        if c is not None:
            for i, ch in enumerate(("red", "green", "blue")):
                rec[ch] = c[:, i]
        return head + rec.tobytes()
    # ascii: shortest repr that reads back to the same double (or float32)
    coords = p if precision == "double" else p.astype(np.float32)
    rows = []
    for k in range(p.shape[0]):
        xyz = " ".join(repr(float(v)) if precision == "double" else str(v) for v in coords[k])
        rows.append(xyz if c is None else f"{xyz} {c[k, 0]} {c[k, 1]} {c[k, 2]}")
    return head + "".join(r + "\n" for r in rows).encode("ascii")


def write_ply(
    path: str | os.PathLike[str],
    points: ArrayLike,
    colors: ArrayLike | None = None,
    *,
    binary: bool = True,
    precision: Literal["double", "float"] = "double",
    comment: str | None = None,
) -> None:
    """Write a point cloud as PLY (atomically: a temporary file renamed over ``path``)."""
    data = format_ply(points, colors, binary=binary, precision=precision, comment=comment)
    p = Path(path)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, p)


def _parse_header(data: bytes, name: str) -> tuple[PlyFormat, list[_Element], int, int]:
    """(format, elements, byte offset of the body, number of header lines)."""
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise PlyError(f"{name}:1: not a PLY file (it must start with 'ply')")
    lines: list[str] = []
    pos = 0
    while True:  # header lines up to the one that is exactly 'end_header'
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise PlyError(f"{name}: no 'end_header' line")
        try:
            lines.append(data[pos:nl].decode("ascii").rstrip("\r"))
        except UnicodeDecodeError:
            raise PlyError(f"{name}:{len(lines) + 1}: the header is not ASCII") from None
        pos = nl + 1
        if lines[-1].strip() == "end_header":
            break
    body = pos
    fmt: PlyFormat | None = None
    elements: list[_Element] = []
    for i, raw in enumerate(lines[1:], start=2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "format":
            if len(words) != 3 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise PlyError(f"{name}:{i}: unknown format line {raw.strip()!r}")
            if words[2] != "1.0":
                raise PlyError(f"{name}:{i}: unsupported PLY version {words[2]!r}")
            fmt = words[1]  # type: ignore[assignment]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PlyError(f"{name}:{i}: expected 'element NAME COUNT', got {raw.strip()!r}")
            elements.append(_Element(words[1], int(words[2]), i, []))
        elif key == "property":
            if not elements:
                raise PlyError(f"{name}:{i}: property before any element")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _TYPES or words[3] not in _TYPES:
                    raise PlyError(f"{name}:{i}: unknown type in {raw.strip()!r}")
                if _TYPES[words[2]][0] == "f":
                    raise PlyError(f"{name}:{i}: list count type must be an integer type")
                elements[-1].properties.append(_Property(words[4], _TYPES[words[3]], _TYPES[words[2]]))
            elif len(words) == 3:
                if words[1] not in _TYPES:
                    raise PlyError(f"{name}:{i}: unknown property type {words[1]!r}")
                elements[-1].properties.append(_Property(words[2], _TYPES[words[1]]))
            else:
                raise PlyError(f"{name}:{i}: expected 'property TYPE NAME', got {raw.strip()!r}")
        else:
            raise PlyError(f"{name}:{i}: unknown header keyword {key!r}")
    if fmt is None:
        raise PlyError(f"{name}: no 'format' line in the header")
    return fmt, elements, body, len(lines)


def _vertex_cloud(e: _Element, columns: dict[str, NDArray[np.generic]], name: str) -> PointCloud:
    for axis in "xyz":
        if axis not in columns:
            raise PlyError(f"{name}:{e.line}: element vertex has no property {axis!r}")
    pts = np.stack([np.asarray(columns[a], dtype=np.float64) for a in "xyz"], axis=1).reshape(-1, 3)
    names = ("red", "green", "blue")
    if not all(ch in columns for ch in names):
        return PointCloud(points=pts)
    raw = np.stack([np.asarray(columns[ch]) for ch in names], axis=1).reshape(-1, 3)
    if not np.issubdtype(raw.dtype, np.integer) or (raw.size and (raw.min() < 0 or raw.max() > 255)):
        raise PlyError(f"{name}:{e.line}: red/green/blue must be integers in [0, 255]")
    return PointCloud(points=pts, colors=raw.astype(np.uint8))


def parse_ply(data: bytes, name: str) -> PointCloud:
    """PLY bytes -> PointCloud of the ``vertex`` element (``name`` is used in error messages)."""
    fmt, elements, offset, n_header = _parse_header(data, name)
    if not any(e.name == "vertex" for e in elements):
        raise PlyError(f"{name}: the header has no 'element vertex'")
    if fmt == "ascii":
        body_lines = data[offset:].decode("ascii", errors="replace").splitlines()
        pos = 0
        for e in elements:
            columns = _ascii_element(e, body_lines, pos, n_header, name)
            pos += e.count
            if e.name == "vertex":
                return _vertex_cloud(e, columns, name)
    order = "<" if fmt == "binary_little_endian" else ">"
    for e in elements:
        columns, offset = _binary_element(e, data, offset, order, name)
        if e.name == "vertex":
            return _vertex_cloud(e, columns, name)
    raise AssertionError("unreachable: vertex element checked above")


def _ascii_element(
    e: _Element, lines: list[str], start: int, n_header: int, name: str
) -> dict[str, NDArray[np.generic]]:
    if start + e.count > len(lines):
        raise PlyError(
            f"{name}: element {e.name!r} needs {e.count} lines, the file ends after {len(lines) - start}"
        )
    scalar = all(p.count_dtype is None for p in e.properties)
    cols: dict[str, list[float | int]] = {p.name: [] for p in e.properties}
    for k in range(e.count):
        line_no = n_header + start + k + 1
        words = lines[start + k].split()
        if scalar and len(words) != len(e.properties):
            raise PlyError(f"{name}:{line_no}: expected {len(e.properties)} values, got {len(words)}")
        j = 0
        for p in e.properties:
            try:
                if p.count_dtype is not None:  # skip a list: its count, then the items
                    j += int(words[j]) + 1
                    continue
                word = words[j]
                cols[p.name].append(float(word) if p.dtype[0] == "f" else int(word))
            except (ValueError, IndexError):
                raise PlyError(f"{name}:{line_no}: bad value for property {p.name!r}") from None
            j += 1
        if j != len(words):
            raise PlyError(f"{name}:{line_no}: expected {j} values, got {len(words)}")
    out: dict[str, NDArray[np.generic]] = {}
    for p in e.properties:
        if p.count_dtype is not None:
            continue
        if p.dtype[0] == "f":
            out[p.name] = np.array(cols[p.name], dtype=p.dtype)
            continue
        values = np.array(cols[p.name], dtype=np.int64)
        info = np.iinfo(np.dtype(p.dtype))
        bad = np.flatnonzero((values < info.min) | (values > info.max))
        if bad.size:
            k = int(bad[0])
            raise PlyError(
                f"{name}:{n_header + start + k + 1}: value {values[k]} of property {p.name!r} is out of "
                f"range for its type {p.dtype}"
            )
        out[p.name] = values.astype(p.dtype)
    return out


def _binary_element(
    e: _Element, data: bytes, offset: int, order: str, name: str
) -> tuple[dict[str, NDArray[np.generic]], int]:
    if all(p.count_dtype is None for p in e.properties):
        dt = np.dtype([(p.name, order + p.dtype) for p in e.properties])
        size = dt.itemsize * e.count
        if offset + size > len(data):
            raise PlyError(
                f"{name}: byte {offset}: element {e.name!r} needs {size} bytes, {len(data) - offset} are left"
            )
        rec = np.frombuffer(data, dtype=dt, count=e.count, offset=offset)
        return {p.name: rec[p.name].astype(p.dtype) for p in e.properties}, offset + size
    # list properties (e.g. faces): walk the items; only their scalar properties are kept
    cols: dict[str, list[float | int]] = {p.name: [] for p in e.properties if p.count_dtype is None}
    for _ in range(e.count):
        for p in e.properties:
            if p.count_dtype is not None:
                cdt = np.dtype(order + p.count_dtype)
                if offset + cdt.itemsize > len(data):
                    raise PlyError(f"{name}: byte {offset}: file ends inside element {e.name!r}")
                n = int(np.frombuffer(data, dtype=cdt, count=1, offset=offset)[0])
                if n < 0:
                    raise PlyError(f"{name}: byte {offset}: negative list length {n}")
                offset += cdt.itemsize + n * np.dtype(p.dtype).itemsize
            else:
                sdt = np.dtype(order + p.dtype)
                if offset + sdt.itemsize > len(data):
                    raise PlyError(f"{name}: byte {offset}: file ends inside element {e.name!r}")
                cols[p.name].append(np.frombuffer(data, dtype=sdt, count=1, offset=offset)[0].item())
                offset += sdt.itemsize
    if offset > len(data):
        raise PlyError(f"{name}: byte {len(data)}: file ends inside element {e.name!r}")
    return {
        k: np.array(v, dtype=next(p.dtype for p in e.properties if p.name == k)) for k, v in cols.items()
    }, offset


def read_ply(path: str | os.PathLike[str]) -> PointCloud:
    """Read the vertices (and colours) of a PLY file."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise PlyError(f"{p}: cannot read ({e.strerror})") from None
    return parse_ply(data, str(p))
