"""slam_service.io.ply: byte-exact header and body (oracle: struct.pack by hand), round trips,
foreign files (big endian, extra properties, faces with list properties) and errors."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from slam_service.io.ply import PlyError, format_ply, parse_ply, read_ply, write_ply

POINTS = np.array([[0.0, 1.5, -2.25], [1e-3, 12345.678, 3.0]])
COLORS = np.array([[255, 0, 10], [1, 2, 3]], dtype=np.uint8)


def test_binary_header_and_body_are_byte_exact() -> None:
    data = format_ply(POINTS, COLORS, comment="slam-service map")
    header = (
        b"ply\n"
        b"format binary_little_endian 1.0\n"
        b"comment slam-service map\n"
        b"element vertex 2\n"
        b"property double x\n"
        b"property double y\n"
        b"property double z\n"
        b"property uchar red\n"
        b"property uchar green\n"
        b"property uchar blue\n"
        b"end_header\n"
    )
    body = b"".join(
        struct.pack("<dddBBB", *p, *c) for p, c in zip(POINTS.tolist(), COLORS.tolist(), strict=True)
    )
    assert data == header + body


def test_binary_float_without_colours_is_byte_exact() -> None:
    data = format_ply(POINTS, precision="float")
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\n" + b"".join(
        b"property float %s\n" % a for a in (b"x", b"y", b"z")
    )
    body = b"".join(struct.pack("<fff", *p) for p in POINTS.tolist())
    assert data == header + b"end_header\n" + body


def test_ascii_is_exact_text() -> None:
    text = format_ply(POINTS, COLORS, binary=False).decode()
    assert text == (
        "ply\nformat ascii 1.0\nelement vertex 2\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
        "0.0 1.5 -2.25 255 0 10\n0.001 12345.678 3.0 1 2 3\n"
    )


coords = hnp.arrays(
    np.float64,
    st.tuples(st.integers(0, 30), st.just(3)),
    elements=st.floats(-1e9, 1e9, allow_nan=False, allow_infinity=False),
)


@settings(max_examples=200, deadline=None)
@given(coords, st.booleans(), st.booleans(), st.sampled_from(["double", "float"]), st.integers(0, 2**32 - 1))
def test_round_trip(points: np.ndarray, binary: bool, with_colors: bool, precision: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    colors = rng.integers(0, 256, points.shape, dtype=np.uint8) if with_colors else None
    cloud = parse_ply(format_ply(points, colors, binary=binary, precision=precision), "x.ply")  # type: ignore[arg-type]
    expected = points if precision == "double" else points.astype(np.float32).astype(np.float64)
    assert cloud.points.shape == points.shape and np.array_equal(cloud.points, expected)
    if colors is None:
        assert cloud.colors is None
    else:
        assert cloud.colors is not None and np.array_equal(cloud.colors, colors)


def test_reads_big_endian_with_extra_properties_and_faces() -> None:
    header = (
        b"ply\r\nformat binary_big_endian 1.0\r\ncomment made by hand\r\nobj_info x\r\n"
        b"element vertex 3\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n"
        b"property float nx\r\nproperty uchar red\r\nproperty uchar green\r\nproperty uchar blue\r\n"
        b"property uchar alpha\r\n"
        b"element face 2\r\nproperty list uchar int vertex_indices\r\nproperty short flags\r\n"
        b"end_header\r\n"
    )
    verts = [
        (1.0, 2.0, 3.0, 0.5, 10, 20, 30, 255),
        (4.0, 5.0, 6.0, 0.5, 40, 50, 60, 255),
        (7, 8, 9, 0, 0, 0, 0, 0),
    ]
    body = b"".join(struct.pack(">ffffBBBB", *v) for v in verts)
    body += struct.pack(">B3ih", 3, 0, 1, 2, 7) + struct.pack(">B4ih", 4, 0, 1, 2, 0, 8)
    cloud = parse_ply(header + body, "hand.ply")
    assert np.array_equal(cloud.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert cloud.colors is not None and cloud.colors.tolist() == [[10, 20, 30], [40, 50, 60], [0, 0, 0]]


def test_faces_before_vertices_are_skipped() -> None:
    binary = (
        b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int vertex_indices\n"
        b"element vertex 1\nproperty double x\nproperty double y\nproperty double z\nend_header\n"
        + struct.pack("<B3i", 3, 0, 0, 0)
        + struct.pack("<ddd", 1.0, 2.0, 3.0)
    )
    assert parse_ply(binary, "f.ply").points.tolist() == [[1.0, 2.0, 3.0]]
    ascii_ = (
        b"ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\nproperty int k\n"
        b"element vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        b"3 0 1 2 5\n4 0 1 2 3 6\n1 2 3\n4.5 5 6\n"
    )
    cloud = parse_ply(ascii_, "f.ply")
    assert cloud.points.tolist() == [[1, 2, 3], [4.5, 5, 6]] and cloud.colors is None


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"plx\nformat ascii 1.0\n", r"x.ply:1: not a PLY file"),
        (b"ply\nformat ascii 1.0\nelement vertex 1\n", r"x.ply: no 'end_header' line"),
        (b"ply\nformat ascii 2.0\nend_header\n", r"x.ply:2: unsupported PLY version"),
        (b"ply\nformat utf8 1.0\nend_header\n", r"x.ply:2: unknown format line"),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n",
            r"x.ply:4: unknown property type",
        ),
        (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", r"x.ply:3: property before any element"),
        (
            b"ply\nformat ascii 1.0\nelement vertex two\nend_header\n",
            r"x.ply:3: expected 'element NAME COUNT'",
        ),
        (b"ply\nformat ascii 1.0\nvertices 3\nend_header\n", r"x.ply:3: unknown header keyword 'vertices'"),
        (b"ply\nelement vertex 0\nend_header\n", r"x.ply: no 'format' line"),
        (
            b"ply\nformat ascii 1.0\nelement face 0\nend_header\n",
            r"x.ply: the header has no 'element vertex'",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\nproperty float z\nend_header\n1 2\n",
            r"x.ply:3: element vertex has no property 'x'",
        ),
    ],
)
def test_header_errors(data: bytes, message: str) -> None:
    with pytest.raises(PlyError, match=message):
        parse_ply(data, "x.ply")


def test_body_errors_name_line_or_byte() -> None:
    head = b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    with pytest.raises(PlyError, match=r"x.ply:9: bad value for property 'y'"):
        parse_ply(head + b"1 2 3\n4 five 6\n7 8 9\n", "x.ply")
    with pytest.raises(PlyError, match=r"x.ply:10: expected 3 values, got 4"):
        parse_ply(head + b"1 2 3\n4 5 6\n7 8 9 10\n", "x.ply")
    with pytest.raises(PlyError, match=r"element 'vertex' needs 3 lines"):
        parse_ply(head + b"1 2 3\n", "x.ply")
    binary = format_ply(POINTS)
    with pytest.raises(PlyError, match=r"x.ply: byte \d+: element 'vertex' needs 48 bytes, 47 are left"):
        parse_ply(binary[:-1], "x.ply")
    colours = b"property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    bad = head.replace(b"end_header\n", colours).replace(b"vertex 3", b"vertex 1") + b"1 2 3 300 0 0\n"
    with pytest.raises(PlyError, match=r"x.ply:11: value 300 of property 'red' is out of range"):
        parse_ply(bad, "x.ply")
    wide = bad.replace(b"uchar red", b"ushort red")  # a wider type is read, but colours stay 8-bit
    with pytest.raises(PlyError, match=r"red/green/blue must be integers in \[0, 255\]"):
        parse_ply(wide, "x.ply")


def test_write_errors() -> None:
    with pytest.raises(PlyError, match=r"points must have shape \(N, 3\)"):
        format_ply(np.zeros((3, 2)))
    with pytest.raises(PlyError, match="points must be finite"):
        format_ply(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(PlyError, match="colors must be integers"):
        format_ply(POINTS, np.full((2, 3), 256))
    with pytest.raises(PlyError, match="colors must have shape"):
        format_ply(POINTS, COLORS[:1])


def test_write_and_read_file(tmp_path: Path) -> None:
    p = tmp_path / "map.ply"
    write_ply(p, POINTS, COLORS)
    cloud = read_ply(p)
    assert np.array_equal(cloud.points, POINTS) and cloud.colors is not None
    assert [q.name for q in tmp_path.iterdir()] == ["map.ply"]
    with pytest.raises(PlyError, match="cannot read"):
        read_ply(tmp_path / "missing.ply")


def test_open3d_reads_our_files_if_installed(tmp_path: Path) -> None:
    o3d = pytest.importorskip("open3d")
    for binary in (True, False):
        p = tmp_path / f"map_{binary}.ply"
        write_ply(p, POINTS, COLORS, binary=binary)
        pc = o3d.io.read_point_cloud(str(p))
        assert np.allclose(np.asarray(pc.points), POINTS)
        assert np.allclose(np.asarray(pc.colors), COLORS / 255.0)
