"""Pose-graph files (DESIGN.md, "Layers"): g2o, TORO and gtsam's text dialect, 2D and 3D, read into a
gtsam ``NonlinearFactorGraph`` + ``Values``; results written back as g2o.

The semantics are gtsam 4.3.0's ``readG2o`` / ``load2D`` / ``load3D`` (``gtsam/slam/dataset.cpp``; see
``../shared/data/pose_graphs/EXPECTED.md``, "Parsing caveats"), so our graphs give gtsam's errors, but
the reader is our own: it names the line of every malformed entry where gtsam stops silently, and it
reads the files gtsam cannot (TORO 2D information order, EDGE3 without information).

Formats, detected from the tags (and for ``EDGE2`` from the information entries):

- ``g2o``: ``VERTEX_SE2`` / ``EDGE_SE2 i j x y theta`` + 6 information entries (upper triangle, order
  x, y, theta), ``VERTEX_SE3:QUAT`` / ``EDGE_SE3:QUAT i j x y z qx qy qz qw`` + 21 entries in g2o's
  (t, R) order, reordered to gtsam's (R, t). Quaternions are normalised, as gtsam does.
- ``toro``: ``VERTEX2`` / ``EDGE2`` with TORO's information order ``Ixx Ixy Iyy Itt Ixt Iyt``, ``EQUIV``
  lines (ignored, as gtsam ignores them); ``VERTEX3`` / ``EDGE3 i j x y z roll pitch yaw`` (rotation
  ``Rot3.Ypr(yaw, pitch, roll)``) with 21 information entries taken as-is in gtsam's (R, t) order, as
  gtsam does, or none (identity information, reported in ``PoseGraph.notes``).
- ``gtsam``: gtsam's own dialect, the TORO tags (``VERTEX2``/``VERTEX``, ``EDGE2``/``EDGE``/``ODOMETRY``)
  with information in g2o order, as ``readG2o`` reads them (e.g. ``w20000.txt``).

Poses without a vertex line are initialised by composing the edges in file order (gtsam's
``load2D`` rule, used for 3D too). Keys are the integer vertex ids.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, Literal

import gtsam
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
Pose = gtsam.Pose2 | gtsam.Pose3
InformationOrder = Literal["auto", "g2o", "toro"]
IndefinitePolicy = Literal["as_gtsam", "error"]


class PoseGraphError(ValueError):
    """A pose-graph file that cannot be read or written; the message names the file and the line."""

    def __init__(self, path: str | Path, message: str, line: int | None = None) -> None:
        self.path = Path(path)
        self.line = line
        where = f"{path}:{line}" if line is not None else f"{path}"
        super().__init__(f"{where}: {message}")


class GraphFormat(StrEnum):
    """The dialect a pose-graph file was written in (module docstring)."""

    G2O = "g2o"
    TORO = "toro"
    GTSAM = "gtsam"


@dataclass(frozen=True, eq=False)
class PoseGraphEdge:
    """One relative-pose measurement ``T_key1_key2`` with the file's information matrix in gtsam's
    tangent order ((x, y, theta) in 2D, (rotation, translation) in 3D)."""

    key1: int
    key2: int
    measured: Pose
    information: FloatArray
    line: int


@dataclass(frozen=True, eq=False)
class PoseGraph:
    """A pose graph as read from a file: one ``BetweenFactor`` per edge, in file order, and no prior
    (the gauge prior is the optimiser's business, see ``pose_graph.gauge_prior``)."""

    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    is3d: bool
    num_poses: int
    num_edges: int
    format: GraphFormat
    path: Path
    edges: tuple[PoseGraphEdge, ...]
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class _Tag:
    dim: Literal[2, 3]
    kind: Literal["vertex", "edge"]
    family: Literal["g2o", "toro"]
    fields: tuple[int, ...]  # allowed numbers of fields after the tag


_TAGS: dict[str, _Tag] = {
    "VERTEX_SE2": _Tag(2, "vertex", "g2o", (4,)),
    "VERTEX2": _Tag(2, "vertex", "toro", (4,)),
    "VERTEX": _Tag(2, "vertex", "toro", (4,)),
    "EDGE_SE2": _Tag(2, "edge", "g2o", (11,)),
    "EDGE2": _Tag(2, "edge", "toro", (11,)),
    "EDGE": _Tag(2, "edge", "toro", (11,)),
    "ODOMETRY": _Tag(2, "edge", "toro", (11,)),
    "VERTEX_SE3:QUAT": _Tag(3, "vertex", "g2o", (8,)),
    "VERTEX3": _Tag(3, "vertex", "toro", (7,)),
    "EDGE_SE3:QUAT": _Tag(3, "edge", "g2o", (30,)),
    "EDGE3": _Tag(3, "edge", "toro", (29, 8)),
}
# Lines that carry no pose-graph measurement; gtsam ignores them too. EQUIV (TORO: two vertices are the
# same place) and FIX (g2o: hold a vertex fixed) would change the problem; they are reported in notes.
_IGNORED = ("EQUIV", "FIX")
_LANDMARK_TAGS = ("VERTEX_XY", "EDGE_SE2_XY", "BR", "LANDMARK", "VERTEX_TRACKXYZ", "EDGE_SE3_TRACKXYZ")

# Positions (row, col) of the six 2D information entries in the file, per order.
_UPPER_2D_G2O = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # I11 I12 I13 I22 I23 I33
_UPPER_2D_TORO = ((0, 0), (0, 1), (1, 1), (2, 2), (0, 2), (1, 2))  # Ixx Ixy Iyy Itt Ixt Iyt
_UPPER_3D = tuple((i, j) for i in range(6) for j in range(i, 6))
# g2o's (t, R) order <-> gtsam's (R, t) order: gtsam[i, j] = g2o[P[i], P[j]] (and its own inverse).
_SWAP_RT = np.array([3, 4, 5, 0, 1, 2])


@dataclass
class _Line:
    line: int
    tag: str
    fields: list[str]


def _symmetric(values: FloatArray, positions: tuple[tuple[int, int], ...], n: int) -> FloatArray:
    """(N, k) upper-triangle entries at ``positions`` -> (N, n, n) symmetric matrices."""
    rows = np.array([p[0] for p in positions])
    cols = np.array([p[1] for p in positions])
    m = np.zeros((values.shape[0], n, n))
    m[:, rows, cols] = values
    m[:, cols, rows] = values
    return m


def _upper(m: FloatArray, positions: tuple[tuple[int, int], ...]) -> FloatArray:
    """(..., n, n) -> (..., k) entries at ``positions``."""
    return m[..., [p[0] for p in positions], [p[1] for p in positions]]


def _positive_definite(m: FloatArray) -> NDArray[np.bool_]:
    """(N, n, n) -> (N,) whether each symmetric matrix is finite and positive definite."""
    finite = np.isfinite(m).all(axis=(-2, -1))
    ok = np.zeros(m.shape[0], dtype=bool)
    if finite.any():
        ok[finite] = np.linalg.eigvalsh(m[finite]).min(axis=-1) > 0.0
    return ok


def _read_lines(path: Path) -> list[_Line]:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise PoseGraphError(path, f"cannot read the file: {e.strerror or e}") from e
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise PoseGraphError(path, "not a text file (invalid UTF-8)", data[: e.start].count(b"\n") + 1) from e
    out = []
    for number, raw in enumerate(text.splitlines(), start=1):
        tokens = raw.split()
        if tokens and not tokens[0].startswith("#"):
            out.append(_Line(number, tokens[0], tokens[1:]))
    return out


def _numbers(path: Path, lines: list[_Line], start: int, stop: int) -> FloatArray:
    """Fields [start, stop) of every line as floats (N, stop - start); names the first bad line."""
    try:
        values = np.array([ln.fields[start:stop] for ln in lines], dtype=np.float64)
    except ValueError as e:
        for ln in lines:  # slow path, only to name the offending line and field
            for tok in ln.fields[start:stop]:
                try:
                    float(tok)
                except ValueError:
                    raise PoseGraphError(path, f"{ln.tag}: {tok!r} is not a number", ln.line) from None
        raise PoseGraphError(path, f"numbers that numpy cannot read: {e}", lines[0].line) from e
    values = values.reshape(len(lines), stop - start)
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        ln = lines[int(np.argmax(bad))]
        raise PoseGraphError(path, f"{ln.tag}: non-finite number", ln.line)
    return values


def _ids(path: Path, lines: list[_Line], count: int) -> NDArray[np.int64]:
    """The first ``count`` fields as non-negative integer vertex ids (N, count)."""
    for ln in lines:
        for tok in ln.fields[:count]:
            if not (tok.isascii() and tok.isdigit()) or len(tok) > 18:
                raise PoseGraphError(
                    path,
                    f"{ln.tag}: vertex id {tok!r} is not a non-negative integer (at most 18 digits)",
                    ln.line,
                )
    return np.array([[int(t) for t in ln.fields[:count]] for ln in lines], dtype=np.int64).reshape(-1, count)


def _unit_quaternions(path: Path, lines: list[_Line], q_xyzw: FloatArray) -> FloatArray:
    """(N, 4) file quaternions (x, y, z, w) -> normalised (w, x, y, z), the arithmetic of gtsam's parser."""
    x, y, z, w = q_xyzw.T
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    bad = ~(norm > 1e-12)
    if bad.any():
        ln = lines[int(np.argmax(bad))]
        raise PoseGraphError(path, f"{ln.tag}: zero quaternion", ln.line)
    f = 1.0 / norm
    return np.stack([f * w, f * x, f * y, f * z], axis=1)


def _poses(path: Path, lines: list[_Line], first: int, three_d: bool) -> list[Pose]:
    """Poses from the fields after ``first`` ids: 2D ``x y theta``; 3D ``x y z qx qy qz qw`` (``:QUAT``
    tags) or ``x y z roll pitch yaw`` (TORO ``VERTEX3`` / ``EDGE3``)."""
    if not three_d:
        v = _numbers(path, lines, first, first + 3)
        return [gtsam.Pose2(a, b, c) for a, b, c in v.tolist()]
    quat = lines[0].tag.endswith(":QUAT")
    v = _numbers(path, lines, first, first + (7 if quat else 6))
    t = v[:, :3]
    if quat:
        q = _unit_quaternions(path, lines, v[:, 3:7])
        return [gtsam.Pose3(gtsam.Rot3.Quaternion(*qi), ti) for qi, ti in zip(q.tolist(), t, strict=True)]
    return [
        gtsam.Pose3(gtsam.Rot3.Ypr(yaw, pitch, roll), ti)
        for (roll, pitch, yaw), ti in zip(v[:, 3:6].tolist(), t, strict=True)
    ]


def _edge2_order(
    path: Path, lines: list[_Line], entries: FloatArray, requested: InformationOrder
) -> tuple[Literal["g2o", "toro"], str | None]:
    """Information order of TORO-tag 2D edges: the one under which every matrix is positive definite,
    else the one that passes gtsam's own test (non-zero diagonal; g2o order first, as readG2o)."""
    if requested == "g2o" or requested == "toro":
        return requested, None
    g2o, toro = _symmetric(entries, _UPPER_2D_G2O, 3), _symmetric(entries, _UPPER_2D_TORO, 3)
    ok_g2o, ok_toro = _positive_definite(g2o), _positive_definite(toro)
    if ok_g2o.all() and ok_toro.all():
        return (
            "g2o",
            "EDGE2 information is valid in both g2o and TORO order: read in g2o order, as gtsam does",
        )
    if ok_g2o.all():
        return "g2o", None
    if ok_toro.all():
        return "toro", None
    candidates: tuple[tuple[Literal["g2o", "toro"], FloatArray], ...] = (("g2o", g2o), ("toro", toro))
    for order, m in candidates:
        if (np.diagonal(m, axis1=1, axis2=2) != 0.0).all():
            return order, f"EDGE2 information is not positive definite in either order: read in {order} order"
    bad_g2o, bad_toro = lines[int(np.argmin(ok_g2o))].line, lines[int(np.argmin(ok_toro))].line
    raise PoseGraphError(
        path,
        f"{lines[0].tag} information has a zero diagonal entry in g2o order (line {bad_g2o}) "
        f"and in TORO order (line {bad_toro})",
        min(bad_g2o, bad_toro),
    )


def _information(
    path: Path, lines: list[_Line], three_d: bool, requested: InformationOrder, notes: list[str]
) -> tuple[FloatArray, Literal["g2o", "toro"]]:
    """(N, d, d) information matrices in gtsam order, and the order the entries were read in."""
    tag = lines[0].tag
    if not three_d:
        entries = _numbers(path, lines, 5, 11)
        order: Literal["g2o", "toro"] = "g2o"
        if tag != "EDGE_SE2":
            order, note = _edge2_order(path, lines, entries, requested)
            if note:
                notes.append(note)
        info = _symmetric(entries, _UPPER_2D_G2O if order == "g2o" else _UPPER_2D_TORO, 3)
    elif tag == "EDGE_SE3:QUAT":
        order = "g2o"
        info = _symmetric(_numbers(path, lines, 9, 30), _UPPER_3D, 6)[:, _SWAP_RT][:, :, _SWAP_RT]
    else:  # EDGE3: as-is in gtsam (R, t) order, like gtsam; or no information at all
        order = "toro"
        with_info = [len(ln.fields) == 29 for ln in lines]
        if all(with_info):
            info = _symmetric(_numbers(path, lines, 8, 29), _UPPER_3D, 6)
        elif not any(with_info):
            info = np.broadcast_to(np.eye(6), (len(lines), 6, 6)).copy()
            notes.append(f"{len(lines)} EDGE3 lines carry no information matrix: identity information used")
        else:
            i, j = with_info.index(True), with_info.index(False)
            raise PoseGraphError(
                path,
                f"EDGE3 with information (line {lines[i].line}) mixed with EDGE3 without (line {lines[j].line})",
                max(lines[i].line, lines[j].line),
            )
    return info, order


def _classify(path: Path, lines: list[_Line]) -> tuple[Literal[2, 3], list[_Line], list[_Line], Counter[str]]:
    """Split the lines into vertices and edges; check tags, field counts and that the tags agree (one
    dimension; one edge family; in 3D one vertex tag, since VERTEX3 and VERTEX_SE3:QUAT differ)."""
    vertices: list[_Line] = []
    edges: list[_Line] = []
    ignored: Counter[str] = Counter()
    for ln in lines:
        spec = _TAGS.get(ln.tag)
        if spec is None:
            if ln.tag in _IGNORED:
                ignored[ln.tag] += 1
                continue
            if ln.tag in _LANDMARK_TAGS:
                raise PoseGraphError(path, f"{ln.tag}: landmarks are not part of a pose graph", ln.line)
            raise PoseGraphError(
                path, f"unknown tag {ln.tag!r} (pose-graph tags: {', '.join(_TAGS)})", ln.line
            )
        if len(ln.fields) not in spec.fields:
            want = " or ".join(str(n) for n in spec.fields)
            raise PoseGraphError(path, f"{ln.tag} needs {want} fields, found {len(ln.fields)}", ln.line)
        same_kind = edges if spec.kind == "edge" else vertices
        for ref in (vertices[:1] + edges[:1]) if not same_kind else same_kind[:1]:
            ref_spec = _TAGS[ref.tag]
            if ref_spec.dim != spec.dim or (
                ref_spec.kind == spec.kind
                and ref_spec.family != spec.family
                and (spec.kind == "edge" or spec.dim == 3)
            ):
                raise PoseGraphError(path, f"{ln.tag} mixed with {ref.tag} (line {ref.line})", ln.line)
        same_kind.append(ln)
    if not edges:
        raise PoseGraphError(path, "no edges: nothing to optimise" if vertices else "no vertices or edges")
    if vertices and _TAGS[vertices[0].tag].dim != _TAGS[edges[0].tag].dim:
        ref, ln = sorted((vertices[0], edges[0]), key=lambda x: x.line)
        raise PoseGraphError(path, f"{ln.tag} mixed with {ref.tag} (line {ref.line})", ln.line)
    return _TAGS[edges[0].tag].dim, vertices, edges, ignored


def load_pose_graph(
    path: str | Path,
    information_order: InformationOrder = "auto",
    indefinite_information: IndefinitePolicy = "as_gtsam",
) -> PoseGraph:
    """Read a 2D or 3D pose graph (g2o, TORO or gtsam text); raises ``PoseGraphError`` naming the line.

    ``information_order`` applies to the TORO 2D edge tags only (``EDGE2``, ``EDGE``, ``ODOMETRY``):
    ``auto`` picks the order (g2o or TORO) under which every information matrix is positive definite.
    ``indefinite_information``: an information matrix that is not positive definite (5021 edges of
    se-sync/cubicle.g2o) is an error with ``"error"``; with ``"as_gtsam"`` the edge keeps gtsam's noise
    model of it (``noiseModel.Gaussian.Information``, whose Cholesky factor then is not the matrix's), so
    results equal gtsam's, and ``PoseGraph.notes`` says so.
    """
    path = Path(path)
    if information_order not in ("auto", "g2o", "toro"):
        raise PoseGraphError(path, f"information_order must be auto, g2o or toro, not {information_order!r}")
    if indefinite_information not in ("as_gtsam", "error"):
        raise PoseGraphError(
            path, f"indefinite_information must be as_gtsam or error, not {indefinite_information!r}"
        )
    lines = _read_lines(path)
    dim, vertex_lines, edge_lines, ignored = _classify(path, lines)
    three_d = dim == 3
    notes: list[str] = [f"{n} {tag} lines ignored" for tag, n in sorted(ignored.items())]

    # Vertices: the initial values.
    initial = gtsam.Values()
    vertex_line: dict[int, int] = {}
    if vertex_lines:
        for key, pose, ln in zip(
            _ids(path, vertex_lines, 1)[:, 0].tolist(),
            _poses(path, vertex_lines, 1, three_d),
            vertex_lines,
            strict=True,
        ):
            if key in vertex_line:
                raise PoseGraphError(
                    path, f"vertex {key} defined again (first on line {vertex_line[key]})", ln.line
                )
            vertex_line[key] = ln.line
            initial.insert(key, pose)

    # Edges: measurements, information, factors.
    ids = _ids(path, edge_lines, 2)
    self_loop = ids[:, 0] == ids[:, 1]
    if self_loop.any():
        ln = edge_lines[int(np.argmax(self_loop))]
        raise PoseGraphError(path, f"{ln.tag}: edge from vertex {ids[self_loop][0, 0]} to itself", ln.line)
    measured = _poses(path, edge_lines, 2, three_d)
    info, order = _information(path, edge_lines, three_d, information_order, notes)
    definite = _positive_definite(info)
    if not definite.all():
        first = edge_lines[int(np.argmin(definite))].line
        if indefinite_information == "error":
            raise PoseGraphError(path, "information matrix is not positive definite", first)
        notes.append(
            f"{int((~definite).sum())} information matrices (first on line {first}) are not positive "
            "definite: kept as gtsam keeps them (the Cholesky factor of noiseModel.Gaussian.Information)"
        )
    graph = gtsam.NonlinearFactorGraph()
    edges = []
    for (k1, k2), meas, m, ok, ln in zip(ids.tolist(), measured, info, definite, edge_lines, strict=True):
        model = gtsam.noiseModel.Gaussian.Information(m)
        if not ok and not np.isfinite(model.R()).all():
            raise PoseGraphError(path, "information matrix has no usable Cholesky factor", ln.line)
        if isinstance(meas, gtsam.Pose3):
            graph.add(gtsam.BetweenFactorPose3(k1, k2, meas, model))
        else:
            graph.add(gtsam.BetweenFactorPose2(k1, k2, meas, model))
        edges.append(PoseGraphEdge(k1, k2, meas, m, ln.line))

    # Poses without a vertex line: compose the edges in file order from the first one at identity
    # (gtsam's load2D rule, which EXPECTED.md also applies to the 3D edges-only file).
    composed = _compose_missing(initial, edges, three_d)
    if composed:
        notes.append(
            f"{composed} poses without a VERTEX line: initialised by composing the edges in file order"
        )
    in_edges = set(ids.ravel().tolist())
    lonely = [k for k in vertex_line if k not in in_edges]
    if lonely:
        k = min(lonely, key=vertex_line.__getitem__)
        raise PoseGraphError(path, f"vertex {k} is in no edge (nothing constrains it)", vertex_line[k])

    if _TAGS[edge_lines[0].tag].family == "g2o":
        fmt = GraphFormat.G2O
    elif three_d or order == "toro":
        fmt = GraphFormat.TORO
    else:
        fmt = GraphFormat.GTSAM
    return PoseGraph(
        graph=graph,
        initial=initial,
        is3d=three_d,
        num_poses=int(initial.size()),
        num_edges=len(edges),
        format=fmt,
        path=path,
        edges=tuple(edges),
        notes=tuple(notes),
    )


def _compose_missing(initial: gtsam.Values, edges: list[PoseGraphEdge], three_d: bool) -> int:
    """Insert the poses that have no value by composing edge measurements; returns how many."""
    count = 0
    for e in edges:
        has1, has2 = initial.exists(e.key1), initial.exists(e.key2)
        if has1 and has2:
            continue
        if isinstance(e.measured, gtsam.Pose3):
            p1 = initial.atPose3(e.key1) if has1 else None
            p2 = initial.atPose3(e.key2) if has2 else None
            if p1 is None:  # a new component starts at identity, as in gtsam; a known key2 fixes key1
                p1 = p2.compose(e.measured.inverse()) if p2 is not None else gtsam.Pose3()
            new: list[tuple[int, Pose]] = [(e.key1, p1)] if not has1 else []
            if not has2:
                new.append((e.key2, p1.compose(e.measured)))
        else:
            q1 = initial.atPose2(e.key1) if has1 else None
            q2 = initial.atPose2(e.key2) if has2 else None
            if q1 is None:
                q1 = q2.compose(e.measured.inverse()) if q2 is not None else gtsam.Pose2()
            new = [(e.key1, q1)] if not has1 else []
            if not has2:
                new.append((e.key2, q1.compose(e.measured)))
        for key, pose in new:
            initial.insert(key, pose)
        count += len(new)
    return count


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


def _t_xyzw(pose: gtsam.Pose3) -> list[float]:
    """``x y z qx qy qz qw`` of a Pose3, as g2o writes it."""
    q: Any = pose.rotation().toQuaternion()  # gtsam.Quaternion (Eigen), untyped in the stubs
    return [*pose.translation().tolist(), q.x(), q.y(), q.z(), q.w()]


def write_g2o(path: str | Path, pg: PoseGraph, values: gtsam.Values) -> None:
    """Write ``values`` (one pose per vertex of ``pg``) and ``pg``'s edges as a g2o file
    (``VERTEX_SE2``/``EDGE_SE2`` or ``VERTEX_SE3:QUAT``/``EDGE_SE3:QUAT``, 3D information in (t, R) order)."""
    path = Path(path)
    keys = sorted(pg.initial.keys())
    extra = sorted(set(values.keys()) - set(keys))
    missing = sorted(set(keys) - set(values.keys()))
    if missing or extra:
        raise PoseGraphError(
            path, f"values do not match the graph's poses (missing {missing[:5]}, extra {extra[:5]})"
        )
    out: list[str] = []
    for k in keys:
        try:
            if pg.is3d:
                out.append(f"VERTEX_SE3:QUAT {k} " + " ".join(map(_fmt, _t_xyzw(values.atPose3(k)))))
            else:
                p2 = values.atPose2(k)
                out.append(f"VERTEX_SE2 {k} " + " ".join(map(_fmt, (p2.x(), p2.y(), p2.theta()))))
        except RuntimeError as err:  # gtsam: the value has another type
            kind = "Pose3" if pg.is3d else "Pose2"
            raise PoseGraphError(path, f"value {k} is not a {kind}: {err}") from err
    for e in pg.edges:
        if isinstance(e.measured, gtsam.Pose3):
            meas = _t_xyzw(e.measured)
            info = _upper(e.information[_SWAP_RT][:, _SWAP_RT], _UPPER_3D)
            tag = "EDGE_SE3:QUAT"
        else:
            meas = [e.measured.x(), e.measured.y(), e.measured.theta()]
            info = _upper(e.information, _UPPER_2D_G2O)
            tag = "EDGE_SE2"
        out.append(f"{tag} {e.key1} {e.key2} " + " ".join(map(_fmt, [*meas, *info.tolist()])))
    try:
        path.write_text("\n".join(out) + "\n", encoding="utf-8")
    except OSError as err:
        raise PoseGraphError(path, f"cannot write the file: {err.strerror or err}") from err
