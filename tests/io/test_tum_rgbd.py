"""slam_service.io.tum_rgbd: association (oracle: TUM's associate.py, transcribed), reader, errors."""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from slam_service.io.sequence import SequenceError, open_sequence
from slam_service.io.tum_rgbd import TumError, associate
from slam_service.messages import Frame, GroundTruthPose

CAMERA = """model: pinhole
width: 640
height: 480
fu: 525.0
fv: 525.0
cu: 319.5
cv: 239.5
distortion: {model: none}
depth_scale: 5000.0
depth_invalid: [0]
"""


def associate_py(
    first: list[int], second: list[int], offset: int, max_difference: int
) -> list[tuple[int, int]]:
    """TUM RGB-D benchmark tools, associate.py ``associate()``, transcribed (dict keys -> lists)."""
    first_keys = list(first)
    second_keys = list(second)
    potential_matches = [
        (abs(a - (b + offset)), a, b)
        for a in first_keys
        for b in second_keys
        if abs(a - (b + offset)) < max_difference
    ]
    potential_matches.sort()
    matches = []
    for _diff, a, b in potential_matches:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches


stamps = st.lists(st.integers(0, 2_000), min_size=0, max_size=40, unique=True).map(sorted)


@settings(max_examples=200, deadline=None)
@given(stamps, stamps, st.integers(1, 300))
def test_association_matches_associate_py(a: list[int], b: list[int], max_dt: int) -> None:
    ii, jj = associate(np.array(a, np.int64), np.array(b, np.int64), max_dt)
    ours = [(a[i], b[j]) for i, j in zip(ii.tolist(), jj.tolist(), strict=True)]
    assert ours == associate_py(a, b, 0, max_dt)


def test_association_greedy_example_and_unsorted_second() -> None:
    # 10 is closest to 12 (2) but 12 is closer to 13 (1): greedy by |dt| gives 13-12 and then 10-9
    a = np.array([10, 13], np.int64)
    b = np.array([12, 9], np.int64)  # unsorted on purpose
    ii, jj = associate(a, b, 5)
    assert ii.tolist() == [0, 1] and jj.tolist() == [1, 0]
    ii, jj = associate(a, b, 1)  # strict: |dt| < max_dt, so dt = 1 is not a match
    assert ii.size == 0


def _tum(
    root: Path, rgb: list[str], depth: list[str] | None, gt: list[str] | None, camera: bool = True
) -> Path:
    root.mkdir(parents=True)
    (root / "rgb").mkdir()
    (root / "depth").mkdir()
    lines = ["# color images", "# timestamp filename"]
    for k, t in enumerate(rgb):
        (root / f"rgb/{k}.png").write_bytes(b"rgb%d" % k)
        lines.append(f"{t} rgb/{k}.png")
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    if depth is not None:
        lines = ["# depth maps"]
        for k, t in enumerate(depth):
            (root / f"depth/{k}.png").write_bytes(b"depth%d" % k)
            lines.append(f"{t} depth/{k}.png")
        (root / "depth.txt").write_text("\n".join(lines) + "\n")
    if gt is not None:
        (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt) + "\n")
    if camera:
        (root / "camera.yaml").write_text(CAMERA)
    return root


def test_reads_a_sequence_with_association_and_ground_truth(tmp_path: Path) -> None:
    rgb = ["1305031102.175304", "1305031102.211214", "1305031102.243211", "1305031102.275326"]
    # greedy by |dt|: rgb 3 - depth 2 (12.4 ms) beats rgb 2 - depth 2 (19.7 ms), so rgb 2 has no partner
    depth = ["1305031102.160407", "1305031102.226738", "1305031102.262886"]
    q = [float(v) for v in Rotation.from_rotvec([0.1, -0.2, 0.3]).as_quat()]  # x, y, z, w
    gt = [
        f"1305031102.1758 1.0 2.0 3.0 {q[0]!r} {q[1]!r} {q[2]!r} {q[3]!r}",
        "1305031102.2158 1.1 2 3 0 0 0 1",
    ]
    root = _tum(tmp_path / "fr1_xyz", rgb, depth, gt)
    seq = open_sequence(root)
    assert seq.format == "tum" and seq.name == "fr1_xyz" and seq.sensor_kind == "rgbd"
    assert len(seq) == 3
    frames = list(seq.frames())
    # exact decimal -> ns (no float on the way)
    assert [f.t_ns for f in frames] == [1305031102175304000, 1305031102211214000, 1305031102275326000]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.image.load() for f in frames] == [b"rgb0", b"rgb1", b"rgb3"]
    assert [f.depth.load() for f in frames if f.depth is not None] == [b"depth0", b"depth1", b"depth2"]
    assert seq.warnings == ["1 of 4 rgb images have no depth image within 0.02 s and were left out"]
    assert seq.depth_scale == 5000.0 and seq.depth_invalid == (0,)
    assert seq.cameras[0].fu == 525.0 and seq.cameras[0].cu == 319.5
    assert np.array_equal(seq.T_b_c[0], np.eye(4)) and seq.ground_truth_frame == "cam0"
    assert seq.ground_truth is not None and len(seq.ground_truth) == 2
    assert np.allclose(seq.ground_truth.poses[0][:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    assert np.array_equal(seq.ground_truth.poses[0][:3, 3], [1.0, 2.0, 3.0])
    stream = list(seq.measurements())
    assert [type(m).__name__ for m in stream] == [
        "Frame",
        "GroundTruthPose",
        "Frame",
        "GroundTruthPose",
        "Frame",
    ]
    assert [m.t_ns for m in stream] == sorted(m.t_ns for m in stream)
    gts = [m for m in stream if isinstance(m, GroundTruthPose)]
    assert all(g.frame == "cam0" for g in gts)
    assert all(isinstance(m, Frame) for m in stream[::2])


def test_mono_without_depth_and_ties_order_ground_truth_before_frame(tmp_path: Path) -> None:
    root = _tum(tmp_path / "s", ["1.0", "2.0"], None, ["2.0 0 0 0 0 0 0 1"])
    seq = open_sequence(root)
    assert seq.sensor_kind == "mono" and seq.depth_scale is None and len(seq) == 2
    assert [f.depth for f in seq.frames()] == [None, None]
    assert [type(m).__name__ for m in seq.measurements()] == ["Frame", "GroundTruthPose", "Frame"]


def test_missing_calibration_and_camera_argument(tmp_path: Path) -> None:
    root = _tum(tmp_path / "s", ["1.0"], ["1.0"], None, camera=False)
    with pytest.raises(TumError, match=r"no calibration: .* pass --camera or add camera.yaml"):
        open_sequence(root)
    cam = tmp_path / "my_camera.yaml"
    cam.write_text(CAMERA.replace("fu: 525.0", "fu: 600.0"))
    seq = open_sequence(root, camera=cam)
    assert seq.cameras[0].fu == 600.0
    (root / "camera.yaml").write_text(CAMERA)
    assert open_sequence(root, camera=cam).cameras[0].fu == 600.0  # the argument wins
    cam.write_text(CAMERA.replace("fu: 525.0", "fu: -1.0"))
    with pytest.raises(SequenceError, match=r"my_camera.yaml:4: field 'fu'"):
        open_sequence(root, camera=cam)


def test_depth_needs_a_depth_scale(tmp_path: Path) -> None:
    root = _tum(tmp_path / "s", ["1.0"], ["1.0"], None)
    (root / "camera.yaml").write_text(CAMERA.replace("depth_scale: 5000.0\n", ""))
    with pytest.raises(TumError, match="depth_scale"):
        open_sequence(root)


@pytest.mark.parametrize(
    ("file", "content", "message"),
    [
        (
            "rgb.txt",
            "# c\n1.0 rgb/0.png\n2.0 rgb/1.png extra\n",
            r"rgb.txt:3: expected 'timestamp filename', got 3",
        ),
        ("rgb.txt", "1.0 rgb/0.png\nabc rgb/1.png\n", r"rgb.txt:2: timestamp 'abc' is not a number"),
        (
            "rgb.txt",
            "2.0 rgb/0.png\n1.0 rgb/1.png\n",
            r"rgb.txt:2: timestamp .* is not after the previous one",
        ),
        ("rgb.txt", "1.0 rgb/0.png\n2.0 rgb/7.png\n", r"rgb.txt:2: image 'rgb/7.png' is not in the sequence"),
        ("rgb.txt", "# only comments\n", r"rgb.txt: no images listed"),
        ("depth.txt", "1.0 depth/0.png\n\n1.5 depth/9.png\n", r"depth.txt:3: image 'depth/9.png'"),
        ("groundtruth.txt", "# h\n1.0 0 0 0 0 0 0\n", r"groundtruth.txt:2"),
        ("groundtruth.txt", "1.0 0 0 0 0 0 0 2\n", r"groundtruth.txt:1"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path: Path, file: str, content: str, message: str) -> None:
    root = _tum(tmp_path / "s", ["1.0", "2.0"], ["1.0", "2.0"], ["1.0 0 0 0 0 0 0 1"])
    (root / file).write_text(content)
    with pytest.raises(SequenceError, match=message):
        open_sequence(root)


def test_errors_name_the_archive_member(tmp_path: Path) -> None:
    root = _tum(tmp_path / "s", ["1.0", "2.0"], None, None)
    (root / "rgb.txt").write_text("1.0 rgb/0.png\n2.0\n")
    z = tmp_path / "s.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                zf.write(p, "s/" + p.relative_to(root).as_posix())
    with pytest.raises(TumError, match=rf"{z}/s/rgb.txt:2: expected 'timestamp filename'"):
        open_sequence(z)


def test_no_depth_partner_at_all_is_an_error(tmp_path: Path) -> None:
    root = _tum(tmp_path / "s", ["1.0", "2.0"], ["5.0"], None)
    with pytest.raises(TumError, match=r"no rgb image has a depth image within 0\.02 s"):
        open_sequence(root)
