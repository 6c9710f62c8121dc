"""Trajectory files (DESIGN.md "Conventions"): round trips, exact timestamps, quaternion order against
scipy, every shared file against evo's file_interface, and malformed files (errors name file + line)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from evo.tools import file_interface
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.io.trajectory_io import (
    EUROC_HEADER,
    TrajectoryFormatError,
    format_euroc,
    format_kitti,
    format_kitti_times,
    format_tum,
    parse_euroc_csv,
    parse_kitti,
    parse_kitti_times,
    parse_tum,
    read_trajectory,
    write_euroc,
    write_kitti,
    write_tum,
)
from slam_service.messages import Trajectory

SETTINGS = settings(max_examples=100, deadline=None)
REF = "reference_trajectories"


def _random_trajectory(seed: int, n: int, t0_ns: int = 1_403_715_524_907_143_168) -> Trajectory:
    rng = np.random.default_rng(seed)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = Rotation.random(n, random_state=np.random.default_rng(seed)).as_matrix()
    T[:, :3, 3] = rng.normal(scale=50.0, size=(n, 3))
    T[:, 3, 3] = 1.0
    steps = rng.integers(0, 50_000_000, size=n)  # includes equal stamps (step 0) now and then
    return Trajectory(t_ns=t0_ns + np.cumsum(steps), poses=T)


# ------------------------------------------------------------------------------------ round trips
@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40))
def test_tum_round_trip_is_exact_in_time_and_to_1e12_in_pose(seed: int, n: int) -> None:
    traj = _random_trajectory(seed, n)
    back = parse_tum(format_tum(traj), "mem.txt")
    np.testing.assert_array_equal(back.t_ns, traj.t_ns)
    np.testing.assert_allclose(back.poses, traj.poses, rtol=0, atol=1e-12 * 50)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40))
def test_kitti_and_euroc_round_trips(seed: int, n: int) -> None:
    traj = _random_trajectory(seed, n)
    k = parse_kitti(
        format_kitti(traj), "poses.txt", times_ns=parse_kitti_times(format_kitti_times(traj), "t")
    )
    np.testing.assert_array_equal(k.t_ns, traj.t_ns)
    np.testing.assert_array_equal(k.poses, traj.poses)  # shortest repr of each double: exact
    e = parse_euroc_csv(format_euroc(traj), "data.csv")
    np.testing.assert_array_equal(e.t_ns, traj.t_ns)
    np.testing.assert_allclose(e.poses, traj.poses, rtol=0, atol=1e-12 * 50)


def test_writers_are_atomic_and_auto_detected(tmp_path: Path) -> None:
    traj = _random_trajectory(7, 25)
    for name, write in (("a.txt", write_tum), ("b.txt", write_kitti), ("c.csv", write_euroc)):
        p = tmp_path / name
        p.write_text("old contents\n")
        write(p, traj)
        back = read_trajectory(p)
        assert len(back) == len(traj)
        np.testing.assert_allclose(back.positions, traj.positions, atol=1e-12)
    write_kitti(tmp_path / "k.txt", traj, times_path=tmp_path / "times.txt")
    k = read_trajectory(tmp_path / "k.txt", "kitti", times_path=tmp_path / "times.txt")
    np.testing.assert_array_equal(k.t_ns, traj.t_ns)
    # A failed write (invalid pose) leaves the old file and no temporary file behind.
    bad = Trajectory(t_ns=traj.t_ns, poses=traj.poses.copy())
    bad.poses[3, :3, :3] *= 1.1
    with pytest.raises(TrajectoryFormatError, match="pose 3"):
        write_tum(tmp_path / "a.txt", bad)
    assert sorted(os.listdir(tmp_path)) == ["a.txt", "b.txt", "c.csv", "k.txt", "times.txt"]
    assert (tmp_path / "c.csv").read_text().splitlines()[0] == EUROC_HEADER


def _yaw_sweep(n: int, last_deg: float) -> Trajectory:
    """Rotations about z from 0 to ``last_deg``: past 180 deg, q = (cos(a/2), 0, 0, sin(a/2)) has w < 0."""
    a = np.radians(np.linspace(0.0, last_deg, n))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
    T[:, :3, 3] = np.stack([a, -a, 0.5 * a], axis=1)
    return Trajectory(t_ns=1_000_000_000 + 5_000_000 * np.arange(n), poses=T)


def test_tum_options_comment_fixed_decimals_and_continuous_sign() -> None:
    traj = _yaw_sweep(37, 350.0)
    a = np.radians(np.linspace(0.0, 350.0, 37))
    text = format_tum(traj, comment="first\nsecond", decimals=6, continuous_sign=True)
    lines = text.splitlines()
    assert lines[:3] == ["# first", "# second", "# timestamp tx ty tz qx qy qz qw"]
    rows = [line.split() for line in lines[3:]]
    assert all(len(tok.split(".")[1]) == 6 for r in rows for tok in r[1:])
    q_xyzw = np.array([[float(v) for v in r[4:]] for r in rows])
    # the continuous quaternion of a yaw sweep is (0, 0, sin(a/2), cos(a/2)): w goes negative
    np.testing.assert_allclose(q_xyzw, np.stack([0 * a, 0 * a, np.sin(a / 2), np.cos(a / 2)], 1), atol=6e-7)
    assert q_xyzw[-1, 3] < 0.0
    # by default every w >= 0; both read back to the same poses
    default = parse_tum(format_tum(traj), "d.txt")
    assert all(float(line.split()[7]) >= 0.0 for line in format_tum(traj).splitlines()[1:])
    np.testing.assert_allclose(parse_tum(text, "c.txt").poses, default.poses, atol=2e-6)


def test_euroc_extra_columns_header_and_continuous_sign() -> None:
    traj = _yaw_sweep(20, 300.0)
    extra = np.arange(40.0).reshape(20, 2) / 3.0
    header = "#timestamp [ns],p_x,p_y,p_z,q_w,q_x,q_y,q_z,v_x,v_y"
    text = format_euroc(traj, extra=extra, header=header, continuous_sign=True)
    lines = text.splitlines()
    assert lines[0] == header
    cols = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    assert cols.shape == (20, 10)
    np.testing.assert_array_equal(cols[:, 8:], extra)  # shortest repr: exact
    np.testing.assert_array_equal(cols[:, 0], traj.t_ns)
    w = cols[:, 4]
    assert w[0] > 0.0 and w[-1] < 0.0  # continuous: w follows cos(a/2) past 180 deg
    assert np.all(np.einsum("ij,ij->i", cols[1:, 4:8], cols[:-1, 4:8]) > 0.0)
    back = parse_euroc_csv(text, "gt.csv")  # the reader ignores the extra columns
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-12)
    with pytest.raises(TrajectoryFormatError, match=r"extra columns must be \(20, k\)"):
        format_euroc(traj, extra=extra[:5])


def test_writers_pass_their_options(tmp_path: Path) -> None:
    traj = _yaw_sweep(5, 40.0)
    write_tum(tmp_path / "a.txt", traj, comment="c", decimals=3, continuous_sign=True)
    assert (tmp_path / "a.txt").read_text() == format_tum(traj, comment="c", decimals=3, continuous_sign=True)
    extra = np.ones((5, 1))
    write_euroc(tmp_path / "b.csv", traj, extra=extra, header="#h")
    assert (tmp_path / "b.csv").read_text() == format_euroc(traj, extra=extra, header="#h")


# ----------------------------------------------------------------------------- exact timestamps
@pytest.mark.parametrize(
    ("token", "ns"),
    [
        ("1403715524.907143168", 1403715524907143168),
        ("1.403715278862139940e+09", 1403715278862139940),
        ("1305031102.160407", 1305031102160407000),
        ("0.0000000005", 0),  # half-even: 0.5 ns -> 0
        ("0.0000000015", 2),  # 1.5 ns -> 2
        ("-1.25", -1250000000),
        ("7", 7000000000),
    ],
)
def test_tum_seconds_to_ns_without_float(token: str, ns: int) -> None:
    traj = parse_tum(f"{token} 0 0 0 0 0 0 1\n", "t.txt")
    assert int(traj.t_ns[0]) == ns
    assert (
        format_tum(traj).splitlines()[1].split()[0]
        == f"{'-' if ns < 0 else ''}{abs(ns) // 10**9}.{abs(ns) % 10**9:09d}"
    )


def test_quaternion_order_against_scipy() -> None:
    q_xyzw = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_quat().tolist()  # scipy is scalar-last, like TUM
    R = Rotation.from_quat(q_xyzw).as_matrix()
    tum = parse_tum("1.0 1 2 3 " + " ".join(map(repr, q_xyzw)) + "\n", "q.txt")
    np.testing.assert_allclose(tum.poses[0, :3, :3], R, atol=1e-15)
    q_wxyz = [q_xyzw[3], *q_xyzw[:3]]
    euroc = parse_euroc_csv("#h\n1000,1,2,3," + ",".join(map(repr, q_wxyz)) + ",9,9,9\n", "d.csv")
    np.testing.assert_allclose(euroc.poses[0, :3, :3], R, atol=1e-15)
    np.testing.assert_array_equal(euroc.positions[0], [1, 2, 3])
    assert int(euroc.t_ns[0]) == 1000


def test_comments_blank_lines_bom_crlf_and_equal_stamps() -> None:
    text = "\ufeff# header\r\n\r\n1.0 0 0 0 0 0 0 1\r\n  # indented comment\r\n1.0 1 0 0 0 0 0 1\r\n2.0 2 0 0 0 0 0 1\r\n"
    traj = parse_tum(text, "c.txt")
    np.testing.assert_array_equal(traj.t_ns, [10**9, 10**9, 2 * 10**9])
    k = parse_kitti("1 0 0 5 0 1 0 6 0 0 1 7\n\n1 0 0 0 0 1 0 0 0 0 1 0\n", "k.txt")
    np.testing.assert_array_equal(k.t_ns, [0, 1])  # no times: the pose index
    np.testing.assert_array_equal(k.positions[0], [5, 6, 7])
    t = parse_kitti(
        "1 0 0 5 0 1 0 6 0 0 1 7\n1 0 0 0 0 1 0 0 0 0 1 0\n", "k.txt", times_s=np.array([0.0, 0.103735900])
    )
    np.testing.assert_array_equal(t.t_ns, [0, 103735900])


# -------------------------------------------------------------------------- malformed -> file:line
Q = "0 0 0 1"
IDENT = "1 0 0 0 0 1 0 0 0 0 1 0"


@pytest.mark.parametrize(
    ("parser", "text", "line", "what"),
    [
        ("tum", f"# c\n1.0 1 2 3 {Q}\n2.0 1 2 {Q}\n", 3, "expected 8 fields"),
        ("tum", f"1.0 1 2 3 {Q}\n2.0 1 x 3 {Q}\n", 2, "field 3 ('x') is not a number"),
        ("tum", f"1.0 1 2 3 {Q}\n2.0 1 nan 3 {Q}\n", 2, "not finite"),
        ("tum", f"1.0 1 2 3 {Q}\n2.0 inf 2 3 {Q}\n", 2, "not finite"),
        ("tum", f"1.0 1 2 3 {Q}\nabc 1 2 3 {Q}\n", 2, "timestamp 'abc' is not a number"),
        ("tum", f"1.0 1 2 3 {Q}\nnan 1 2 3 {Q}\n", 2, "not finite"),
        ("tum", f"2.0 1 2 3 {Q}\n\n1.5 1 2 3 {Q}\n", 3, "earlier than the previous"),
        ("tum", f"1.0 1 2 3 {Q}\n2.0 1 2 3 0 0 0 1.1\n", 2, "quaternion norm 1.1"),
        ("tum", f"1.0 1 2 3 {Q}\n2.0 1 2 3 0 0 0 0\n", 2, "quaternion norm 0"),
        ("kitti", f"{IDENT}\n1 0 0 0 0 1 0 0 0 0 1\n", 2, "expected 12 fields"),
        ("kitti", f"{IDENT}\n1 0 0 0 0 1.01 0 0 0 0 1 0\n", 2, "not orthonormal"),
        ("kitti", f"{IDENT}\n{IDENT}\n-1 0 0 0 0 1 0 0 0 0 1 0\n", 3, "not orthonormal"),  # reflection
        ("kitti", f"{IDENT}\n1 0 0 0 0 1 0 0 0 0 1 ?\n", 2, "field 12 ('?') is not a number"),
        ("euroc", "#h\n1,0,0,0,1,0,0\n", 2, "expected at least 8 fields"),
        ("euroc", "#h\n1,0,0,0,1,0,0,0\n2,0,0,0,1,0,0\n", 3, "expected 8 fields"),
        ("euroc", "#h\n1,0,0,0,1,0,0,0,5\n2,0,0,0,1,0,0,0\n", 3, "expected 9 fields"),
        ("euroc", "#h\n1,0,0,0,1,0,0,0\n2.5,0,0,0,1,0,0,0\n", 3, "not an integer number of nanoseconds"),
        ("euroc", "#h\n5,0,0,0,1,0,0,0\n4,0,0,0,1,0,0,0\n", 3, "earlier than the previous"),
        ("euroc", "#h\n1,0,0,0,1,0,0,0\n2,0,0,0,0.5,0,0,0\n", 3, "quaternion norm 0.5"),
        ("times", "0.0\n0.1\nx\n", 3, "timestamp 'x' is not a number"),
        ("times", "0.0\n0.1 0.2\n", 2, "expected 1 fields"),
        ("times", "0.0\n0.2\n0.1\n", 3, "earlier than the previous"),
    ],
)
def test_malformed_files_name_file_and_line(parser: str, text: str, line: int, what: str) -> None:
    name = f"dir/bad_{parser}.txt"
    parse = {"tum": parse_tum, "kitti": parse_kitti, "euroc": parse_euroc_csv, "times": parse_kitti_times}[
        parser
    ]
    with pytest.raises(TrajectoryFormatError) as exc:
        parse(text, name)
    msg = str(exc.value)
    assert msg.startswith(f"{name}:{line}: "), msg
    assert what in msg, msg


def test_other_bad_inputs(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryFormatError, match=r"^e\.txt: no poses"):
        parse_tum("# only a comment\n\n", "e.txt")
    with pytest.raises(TrajectoryFormatError, match="2 poses but 3 times"):
        parse_kitti(f"{IDENT}\n{IDENT}\n", "k.txt", times_ns=np.array([0, 1, 2]))
    p = tmp_path / "seven.txt"
    p.write_text("# x\n1 2 3 4 5 6 7\n")
    with pytest.raises(TrajectoryFormatError, match=rf"^{p}:2: cannot detect the format: 7 fields"):
        read_trajectory(p)
    t = tmp_path / "t.txt"
    t.write_text(f"1.0 1 2 3 {Q}\n")
    with pytest.raises(TrajectoryFormatError, match="only applies to KITTI"):
        read_trajectory(t, times_path=t)
    b = tmp_path / "bin.txt"
    b.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(TrajectoryFormatError, match="not a UTF-8 text file"):
        read_trajectory(b)


# -------------------------------------------------------------------- shared files vs evo's reader
TUM_FILES = [
    "fr2_desk_ORB.txt",
    "fr2_desk_ORB_kf_mono.txt",
    "fr2_desk_groundtruth.txt",
    "freiburg1_xyz-ORB_kf_mono.txt",
    "freiburg1_xyz-groundtruth.txt",
    "freiburg1_xyz-rgbdslam.txt",
    "freiburg1_xyz-rgbdslam_drift.txt",
    "freiburg1_xyz-rgbdslam_drift_short.txt",
    "V101_gt.txt",
    "V101_openvins.txt",
    "V102.txt",
    "georeferenced.tum",
]


@pytest.mark.parametrize("name", TUM_FILES)
def test_tum_files_agree_with_evo(shared_data: Path, name: str) -> None:
    path = shared_data / REF / name
    ours = read_trajectory(path)
    evo = file_interface.read_tum_trajectory_file(str(path))
    # evo's float(str) of a decimal stamp is the double nearest our exact ns / 1e9.
    np.testing.assert_array_equal([n / 10**9 for n in ours.t_ns.tolist()], evo.timestamps)
    np.testing.assert_allclose(
        ours.poses, np.array(evo.poses_se3), rtol=0, atol=1e-12 * max(1.0, np.abs(evo.positions_xyz).max())
    )


@pytest.mark.parametrize("name", ["KITTI_00_gt.txt", "KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"])
def test_kitti_files_agree_with_evo(shared_data: Path, name: str) -> None:
    path = shared_data / REF / name
    ours = read_trajectory(path)
    evo = file_interface.read_kitti_poses_file(str(path))
    np.testing.assert_array_equal(ours.poses, np.array(evo.poses_se3))
    np.testing.assert_array_equal(ours.t_ns, np.arange(len(ours)))
    timed = read_trajectory(path, times_path=shared_data / REF / "KITTI_00_gt_times.txt")
    np.testing.assert_allclose(timed.t_s, np.loadtxt(shared_data / REF / "KITTI_00_gt_times.txt"), atol=1e-12)


def test_euroc_csv_agrees_with_evo(shared_data: Path) -> None:
    path = shared_data / REF / "V102_groundtruth.csv"
    ours = read_trajectory(path)
    assert int(ours.t_ns[0]) == 1403715524907143168  # exact, unlike float ns
    evo = file_interface.read_euroc_csv_trajectory(str(path))
    np.testing.assert_allclose(ours.t_s, evo.timestamps, rtol=1e-15)
    np.testing.assert_allclose(ours.poses, np.array(evo.poses_se3), rtol=0, atol=1e-12 * 5)
