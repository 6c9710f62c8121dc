"""Pose-graph files against gtsam's own readers (readG2o, load2D with TORO noise order) and writer, closed
forms (scipy's ZYX Euler angles for TORO 3D, the g2o (t, R) -> gtsam (R, t) block swap) and round trips."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.backend.g2o import GraphFormat, PoseGraph, PoseGraphError, load_pose_graph, write_g2o

PG = Path("pose_graphs")
# Small files gtsam reads (TORO w100 with load2D's TORO noise format): (file, is3d, gtsam reader).
GTSAM_READABLE = [
    ("gtsam/toyExample.g2o", True),
    ("gtsam/pose2example.txt", False),
    ("gtsam/pose3example.txt", True),
    ("gtsam/pose3example-grid.txt", True),
    ("gtsam/pose3example-offdiagonal.txt", True),
    ("gtsam/noisyToyGraph.txt", False),
    ("gtsam/Klaus3.g2o", True),
    ("gtsam/w100.graph", False),
    ("gtsam/sphere2500.txt", True),
    ("se-sync/smallGrid3D.g2o", True),
    ("se-sync/tinyGrid3D.g2o", True),
    ("se-sync/CSAIL.g2o", False),
    ("factrs/M3500.g2o", False),
]


def gtsam_read(path: Path, is3d: bool) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    if path.name == "w100.graph":  # readG2o refuses TORO information order; load2D can be told
        return gtsam.load2D(str(path), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    return gtsam.readG2o(str(path), is3d)


def perturbed(values: gtsam.Values, is3d: bool, rng: np.random.Generator, scale: float = 0.3) -> gtsam.Values:
    """Random values near ``values`` (so factor errors are compared away from the file's estimate)."""
    delta = gtsam.VectorValues()
    for k in values.keys():
        delta.insert(k, scale * rng.standard_normal(6 if is3d else 3))
    return values.retract(delta)


def pose(values: gtsam.Values, key: int, is3d: bool) -> np.ndarray:
    return values.atPose3(key).matrix() if is3d else values.atPose2(key).matrix()


def assert_same_factors(
    a: gtsam.NonlinearFactorGraph, b: gtsam.NonlinearFactorGraph, values: gtsam.Values, rtol: float = 1e-12
) -> None:
    assert a.size() == b.size()
    for i in range(a.size()):
        fa, fb = a.at(i), b.at(i)
        assert list(fa.keys()) == list(fb.keys()), i
        assert fa.error(values) == pytest.approx(fb.error(values), rel=rtol, abs=1e-14), i


@pytest.mark.parametrize(("name", "is3d"), GTSAM_READABLE)
def test_same_graph_as_gtsam(shared_data: Path, name: str, is3d: bool) -> None:
    path = shared_data / PG / name
    pg = load_pose_graph(path)
    graph, values = gtsam_read(path, is3d)
    assert pg.is3d is is3d
    assert pg.num_edges == graph.size() == len(pg.edges)
    if values.size():  # gtsam's 3D reader gives no values for an edges-only file
        assert sorted(pg.initial.keys()) == sorted(values.keys())
        for k in values.keys():
            np.testing.assert_array_equal(pose(pg.initial, k, is3d), pose(values, k, is3d))
    rng = np.random.default_rng(4)
    for vals in (pg.initial, perturbed(pg.initial, is3d, rng)):
        assert_same_factors(pg.graph, graph, vals)


def test_edges_only_3d_is_composed_from_identity(shared_data: Path) -> None:
    """sphere2500.txt has no vertices: poses are the composed odometry chain from identity."""
    pg = load_pose_graph(shared_data / PG / "gtsam/sphere2500.txt")
    assert pg.num_poses == 2500 and pg.format is GraphFormat.TORO
    assert any("without a VERTEX line" in n for n in pg.notes)
    chain = gtsam.Pose3()
    for e in pg.edges[:50]:  # the file starts with the odometry chain 0-1, 1-2, ...
        assert e.key2 == e.key1 + 1 and isinstance(e.measured, gtsam.Pose3)
        chain = chain.compose(e.measured)
        np.testing.assert_allclose(pg.initial.atPose3(e.key2).matrix(), chain.matrix(), atol=1e-12)


@pytest.mark.parametrize(
    ("name", "fmt", "is3d", "poses", "edges", "note"),
    [
        ("gtsam/pose2example.txt", GraphFormat.G2O, False, 11, 12, None),
        ("gtsam/toyExample.g2o", GraphFormat.G2O, True, 5, 6, None),
        ("gtsam/w100.graph", GraphFormat.TORO, False, 100, 300, "40 EQUIV lines ignored"),
        ("gtsam/sphere_smallnoise.graph", GraphFormat.TORO, True, 2200, 8647, "no information matrix"),
    ],
)
def test_format_detection(
    shared_data: Path, name: str, fmt: GraphFormat, is3d: bool, poses: int, edges: int, note: str | None
) -> None:
    pg = load_pose_graph(shared_data / PG / name)
    assert (pg.format, pg.is3d, pg.num_poses, pg.num_edges) == (fmt, is3d, poses, edges)
    if note is not None:
        assert any(note in n for n in pg.notes)


def test_gtsam_dialect_edge2_in_g2o_order(shared_data: Path, tmp_path: Path) -> None:
    """w20000.txt's EDGE2 lines carry g2o-order information: detected, and read as readG2o reads them."""
    head = (shared_data / PG / "gtsam/w20000.txt").read_text().splitlines()[:60]
    path = tmp_path / "w_head.txt"
    path.write_text("\n".join(head) + "\n")
    pg = load_pose_graph(path)
    assert pg.format is GraphFormat.GTSAM and not pg.is3d
    graph, values = gtsam.readG2o(str(path), False)
    for k in values.keys():
        np.testing.assert_array_equal(pg.initial.atPose2(k).matrix(), values.atPose2(k).matrix())
    assert_same_factors(pg.graph, graph, perturbed(pg.initial, False, np.random.default_rng(1)))


def test_toro_edge2_information_order(tmp_path: Path) -> None:
    """TORO ``Ixx Ixy Iyy Itt Ixt Iyt``: each entry lands where the TORO format puts it."""
    path = tmp_path / "toro.graph"
    path.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 4 0.5 3 2 0.25 0.125\n")
    pg = load_pose_graph(path)
    assert pg.format is GraphFormat.TORO
    want = np.array([[4.0, 0.5, 0.25], [0.5, 3.0, 0.125], [0.25, 0.125, 2.0]])
    np.testing.assert_array_equal(pg.edges[0].information, want)
    graph, _ = gtsam.load2D(str(path), noiseFormat=gtsam.NoiseFormat.NoiseFormatTORO)
    assert_same_factors(pg.graph, graph, perturbed(pg.initial, False, np.random.default_rng(2)))
    # The same entries read in g2o order, on request, make the matrix g2o's.
    g2o = load_pose_graph(path, information_order="g2o")
    want_g2o = np.array([[4.0, 0.5, 3.0], [0.5, 2.0, 0.25], [3.0, 0.25, 0.125]])
    np.testing.assert_array_equal(g2o.edges[0].information, want_g2o)


def test_ambiguous_edge2_order_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "both.graph"
    path.write_text("EDGE2 0 1 1 0 0 5 0 2 4 0 1\n")  # positive definite in either order
    pg = load_pose_graph(path)
    assert pg.format is GraphFormat.GTSAM
    assert any("both g2o and TORO order" in n for n in pg.notes)


def test_3d_information_block_swap(shared_data: Path) -> None:
    """EDGE_SE3:QUAT information is (t, R) in the file and (R, t) in gtsam: the blocks trade places."""
    path = shared_data / PG / "gtsam/pose3example-offdiagonal.txt"
    line = next(ln for ln in path.read_text().splitlines() if ln.startswith("EDGE_SE3:QUAT"))
    entries = np.array(line.split()[10:], dtype=float)
    file_info = np.zeros((6, 6))
    file_info[np.triu_indices(6)] = entries
    file_info = file_info + np.triu(file_info, 1).T
    tt, tr, rr = file_info[:3, :3], file_info[:3, 3:], file_info[3:, 3:]
    want = np.block([[rr, tr.T], [tr, tt]])
    np.testing.assert_array_equal(load_pose_graph(path).edges[0].information, want)


def test_toro_3d_euler_angles_by_hand(shared_data: Path) -> None:
    """sphere_smallnoise.graph (gtsam's readG2o stops after one edge): VERTEX3/EDGE3 ``x y z roll pitch
    yaw`` is R = Rz(yaw) Ry(pitch) Rx(roll) (scipy's intrinsic ZYX), and every edge has unit noise."""
    path = shared_data / PG / "gtsam/sphere_smallnoise.graph"
    pg = load_pose_graph(path)
    lines = path.read_text().splitlines()
    rng = np.random.default_rng(7)
    for i in rng.choice(len(lines), 40, replace=False):
        tok = lines[i].split()
        if tok[0] == "VERTEX3":
            x, y, z, roll, pitch, yaw = map(float, tok[2:8])
            got = pg.initial.atPose3(int(tok[1]))
        else:
            x, y, z, roll, pitch, yaw = map(float, tok[3:9])
            edge = next(e for e in pg.edges if e.line == i + 1)
            assert (edge.key1, edge.key2) == (int(tok[1]), int(tok[2]))
            np.testing.assert_array_equal(edge.information, np.eye(6))
            assert isinstance(edge.measured, gtsam.Pose3)
            got = edge.measured
        want = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        np.testing.assert_allclose(got.rotation().matrix(), want, atol=1e-14)
        np.testing.assert_array_equal(got.translation(), [x, y, z])
    for i in range(0, pg.graph.size(), 997):
        factor: Any = pg.graph.at(i)  # a BetweenFactorPose3 (pybind11 downcasts; the stubs do not)
        np.testing.assert_array_equal(factor.noiseModel().R(), np.eye(6))


def test_indefinite_information_as_gtsam_or_error(tmp_path: Path) -> None:
    """cubicle.g2o has information matrices that are not positive definite: by default the edge keeps
    gtsam's noise model of it (same errors as readG2o, reported in notes); on request it is an error."""
    info = "1 2 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"  # [[1, 2], [2, 1]] block: indefinite
    text = (
        "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
        f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {info}\n"
    )
    path = tmp_path / "indefinite.g2o"
    path.write_text(text)
    pg = load_pose_graph(path)
    assert any("not positive definite" in n and "line 3" in n for n in pg.notes)
    graph, _ = gtsam.readG2o(str(path), True)
    assert_same_factors(pg.graph, graph, perturbed(pg.initial, True, np.random.default_rng(3)))
    with pytest.raises(
        PoseGraphError, match=r"indefinite\.g2o:3: information matrix is not positive definite"
    ):
        load_pose_graph(path, indefinite_information="error")


EDGE_SE2 = "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1"
V2 = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n"


@pytest.mark.parametrize(
    ("text", "line", "fragment"),
    [
        (V2 + "EDGE_SE2 0 1 1 0 0 1 0 0 1 0\n", 3, "EDGE_SE2 needs 11 fields, found 10"),
        (V2 + "EDGE_SE2 0 1 1 x 0 1 0 0 1 0 1\n", 3, "'x' is not a number"),
        (V2 + "EDGE_SE2 0 1 1 nan 0 1 0 0 1 0 1\n", 3, "non-finite"),
        (V2 + "EDGE_SE2 0 -1 1 0 0 1 0 0 1 0 1\n", 3, "vertex id '-1' is not a non-negative integer"),
        (V2 + "EDGE_SE2 1 1 1 0 0 1 0 0 1 0 1\n", 3, "edge from vertex 1 to itself"),
        (
            "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\n" + EDGE_SE2 + "\n",
            2,
            "vertex 0 defined again (first on line 1)",
        ),
        (V2 + "# comment\n\nBOGUS 1 2\n", 5, "unknown tag 'BOGUS'"),
        (V2 + "VERTEX_XY 5 1 2\n", 3, "landmarks are not part of a pose graph"),
        (V2 + "EDGE_SE3:QUAT 0 1 0 0 0 0 0 0 1" + " 1" * 21 + "\n", 3, "EDGE_SE3:QUAT mixed with VERTEX_SE2"),
        (V2 + EDGE_SE2 + "\nEDGE2 0 1 1 0 0 1 0 1 1 0 0\n", 4, "EDGE2 mixed with EDGE_SE2 (line 3)"),
        (V2 + "EDGE_SE2 0 1 1 0 0 1 0 0 0 0 1\n", 3, "not positive definite"),  # (with "error")
        (V2 + "VERTEX_SE2 2 5 5 0\n" + EDGE_SE2 + "\n", 3, "vertex 2 is in no edge"),
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\nEDGE3 0 1 1 0 0 0 0 0\n", 1, "zero quaternion"),
        (
            "EDGE3 0 1 1 0 0 0 0 0\nEDGE3 1 2 1 0 0 0 0 0" + " 1" * 21 + "\n",
            2,
            "EDGE3 with information (line 2)",
        ),
        ("EDGE2 0 1 1 0 0 1 0 0 0 0 0\n", 1, "zero diagonal entry in g2o order (line 1) and in TORO"),
        (V2, None, "no edges"),
        ("# nothing\n", None, "no vertices or edges"),
    ],
)
def test_malformed_files_name_the_line(tmp_path: Path, text: str, line: int | None, fragment: str) -> None:
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(PoseGraphError) as info:
        load_pose_graph(path, indefinite_information="error")
    assert info.value.line == line and info.value.path == path
    assert str(info.value).startswith(f"{path}:{line}: " if line else f"{path}: ")
    assert fragment in str(info.value)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(PoseGraphError, match="cannot read the file"):
        load_pose_graph(tmp_path / "missing.g2o")
    path = tmp_path / "binary.g2o"
    path.write_bytes(b"VERTEX_SE2 0 0 0 0\n\xff\xfe\x00garbage\n")
    with pytest.raises(PoseGraphError, match=r"binary\.g2o:2: not a text file"):
        load_pose_graph(path)
    with pytest.raises(PoseGraphError, match="information_order must be"):
        load_pose_graph(path, information_order="xyz")  # type: ignore[arg-type]


def assert_round_trip(pg: PoseGraph, values: gtsam.Values, path: Path) -> PoseGraph:
    """Write, read back with our reader and with gtsam's: same poses, same factors."""
    write_g2o(path, pg, values)
    back = load_pose_graph(path)
    assert back.format is GraphFormat.G2O and back.is3d is pg.is3d
    assert sorted(back.initial.keys()) == sorted(values.keys())
    for k in values.keys():
        np.testing.assert_allclose(pose(back.initial, k, pg.is3d), pose(values, k, pg.is3d), atol=1e-14)
    probe = perturbed(values, pg.is3d, np.random.default_rng(5))
    assert_same_factors(back.graph, pg.graph, probe, rtol=1e-9)
    for a, b in zip(back.edges, pg.edges, strict=True):
        np.testing.assert_allclose(a.information, b.information, rtol=1e-15)
    graph, gvalues = gtsam.readG2o(str(path), pg.is3d)  # gtsam reads what we write
    assert_same_factors(graph, pg.graph, probe, rtol=1e-9)
    assert gvalues.size() == values.size()
    return back


@pytest.mark.parametrize(
    "name",
    [
        "gtsam/pose2example.txt",
        "gtsam/pose3example-offdiagonal.txt",
        "gtsam/w100.graph",
        "se-sync/tinyGrid3D.g2o",
    ],
)
def test_round_trip_shared_files(shared_data: Path, tmp_path: Path, name: str) -> None:
    pg = load_pose_graph(shared_data / PG / name)
    shifted = perturbed(pg.initial, pg.is3d, np.random.default_rng(6), scale=0.1)  # "optimised" values
    assert_round_trip(pg, shifted, tmp_path / "out.g2o")


def test_round_trip_toro_3d_to_g2o(shared_data: Path, tmp_path: Path) -> None:
    """TORO EDGE3 (information as-is in (R, t)) written as EDGE_SE3:QUAT ((t, R)) reads back the same."""
    src = (shared_data / PG / "gtsam/sphere2500.txt").read_text().splitlines()[:200]
    path = tmp_path / "sphere_head.txt"
    path.write_text("\n".join(src) + "\n")
    pg = load_pose_graph(path)
    assert_round_trip(pg, pg.initial, tmp_path / "out.g2o")


def test_write_rejects_mismatched_values(shared_data: Path, tmp_path: Path) -> None:
    pg = load_pose_graph(shared_data / PG / "gtsam/pose2example.txt")
    partial = gtsam.Values()
    partial.insert(0, gtsam.Pose2())
    with pytest.raises(PoseGraphError, match="missing"):
        write_g2o(tmp_path / "o.g2o", pg, partial)
    wrong = gtsam.Values()
    for k in pg.initial.keys():
        wrong.insert(k, gtsam.Pose3())
    with pytest.raises(PoseGraphError, match="is not a Pose2"):
        write_g2o(tmp_path / "o.g2o", pg, wrong)


def nums(values: list[float] | np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


@st.composite
def random_graph_text(draw: st.DrawFn) -> tuple[str, bool, dict[int, np.ndarray], list[tuple]]:
    """A random g2o file with its own ground truth: poses (4x4 / 3x3), edges (keys, T, information)."""
    is3d = draw(st.booleans())
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    n = draw(st.integers(2, 8))
    keys = sorted(rng.choice(1000, n, replace=False).tolist())
    lines, truth, edges = [], {}, []
    for k in keys:
        if is3d:
            q = rng.standard_normal(4)
            q /= np.linalg.norm(q)
            t = rng.uniform(-10, 10, 3)
            lines.append(f"VERTEX_SE3:QUAT {k} " + nums([*t, *q]))
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat(q).as_matrix()  # scipy: (x, y, z, w)
            m[:3, 3] = t
        else:
            x, y, th = rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(-np.pi, np.pi)
            lines.append(f"VERTEX_SE2 {k} " + nums([x, y, th]))
            m = np.array([[np.cos(th), -np.sin(th), x], [np.sin(th), np.cos(th), y], [0, 0, 1]])
        truth[k] = m
    pairs = [(keys[i], keys[i + 1]) for i in range(n - 1)] + [(keys[0], keys[-1])]
    for a, b in pairs:
        d = 6 if is3d else 3
        root = rng.standard_normal((d, d))
        info = root @ root.T + 0.1 * np.eye(d)  # the file's order
        rel = np.linalg.inv(truth[a]) @ truth[b]
        if is3d:
            q = Rotation.from_matrix(rel[:3, :3]).as_quat()
            meas = [*rel[:3, 3], *q]
        else:
            meas = [rel[0, 2], rel[1, 2], float(np.arctan2(rel[1, 0], rel[0, 0]))]
        upper = info[np.triu_indices(d)]
        lines.append(f"{'EDGE_SE3:QUAT' if is3d else 'EDGE_SE2'} {a} {b} " + nums([*meas, *upper]))
        edges.append((a, b, rel, info))
    return "\n".join(lines) + "\n", is3d, truth, edges


@settings(max_examples=60, deadline=None)
@given(random_graph_text())
def test_random_graphs_read_and_round_trip(tmp_path_factory: pytest.TempPathFactory, case: tuple) -> None:
    text, is3d, truth, edges = case
    folder = tmp_path_factory.mktemp("rt")
    path = folder / "g.g2o"
    path.write_text(text)
    pg = load_pose_graph(path)
    for k, m in truth.items():
        np.testing.assert_allclose(pose(pg.initial, k, is3d), m, atol=1e-12)
    swap = np.array([3, 4, 5, 0, 1, 2])
    for e, (a, b, rel, info) in zip(pg.edges, edges, strict=True):
        assert (e.key1, e.key2) == (a, b)
        np.testing.assert_allclose(e.measured.matrix(), rel, atol=1e-12)
        np.testing.assert_array_equal(e.information, info[np.ix_(swap, swap)] if is3d else info)
    # Values at the truth: every edge is satisfied exactly, so the graph error is ~0.
    assert pg.graph.error(pg.initial) < 1e-12
    assert_round_trip(pg, pg.initial, folder / "out.g2o")
