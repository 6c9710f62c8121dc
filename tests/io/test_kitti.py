"""slam_service.io.kitti: calib.txt, stereo geometry, image list, poses and errors.

Oracles: KITTI's own projection x = P_i X (homogeneous, X in the rectified cam0 frame) against our
cameras + T_b_c; OpenCV's decoder for the PNG size.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_service.io.kitti import KittiError, parse_calib, png_size
from slam_service.io.sequence import SequenceError, open_sequence

P0 = [707.0912, 0.0, 601.8873, 0.0, 0.0, 707.0912, 183.1104, 0.0, 0.0, 0.0, 1.0, 0.0]
P1 = [707.0912, 0.0, 601.8873, -379.8145, 0.0, 707.0912, 183.1104, 0.0, 0.0, 0.0, 1.0, 0.0]
# KITTI's P2 (colour camera) has a principal point offset in its 4th column as well
P2 = [707.0912, 0.0, 601.8873, 46.88783, 0.0, 707.0912, 183.1104, 0.1178601, 0.0, 0.0, 1.0, 0.006203918]


def _calib(*rows: tuple[str, list[float]]) -> str:
    return "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in m) + "\n" for k, m in rows)


def _png(width: int, height: int, value: int = 0) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((height, width), value, np.uint8))
    assert ok
    return buf.tobytes()


def _decode(data: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img is not None
    return img


def _kitti(
    root: Path, n: int = 3, right: bool = True, poses: bool = True, size: tuple[int, int] = (64, 24)
) -> Path:
    (root / "image_0").mkdir(parents=True)
    for i in range(n):
        (root / "image_0" / f"{i:06d}.png").write_bytes(_png(*size, value=i))
        if right:
            (root / "image_1").mkdir(exist_ok=True)
            (root / "image_1" / f"{i:06d}.png").write_bytes(_png(*size, value=100 + i))
    (root / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(n)))
    (root / "calib.txt").write_text(_calib(("P0", P0), ("P1", P1), ("P2", P2)))
    if poses:
        rows = []
        for i in range(n):
            T = np.eye(4)[:3]
            T[2, 3] = 1.2 * i
            rows.append(" ".join(f"{v:.6e}" for v in T.reshape(-1)))
        (root / "poses.txt").write_text("\n".join(rows) + "\n")
    return root


def test_calib_gives_K_and_the_stereo_baseline() -> None:
    c = parse_calib(_calib(("P0", P0), ("P1", P1), ("P2", P2)), "calib.txt")
    assert np.array_equal(c.K0, np.array(P0).reshape(3, 4)[:, :3])
    assert c.baseline == pytest.approx(-P1[3] / P1[0], rel=1e-15)  # b = -P1[0,3] / P1[0,0], 0.537 m
    assert c.T_c0_c1 is not None and np.allclose(c.T_c0_c1[:3, 3], [0.537150, 0.0, 0.0], atol=1e-6)
    assert set(c.matrices) == {"P0", "P1", "P2"}


def test_projection_agrees_with_kitti_P_matrices(tmp_path: Path) -> None:
    seq = open_sequence(_kitti(tmp_path / "04"))
    assert seq.format == "kitti" and seq.sensor_kind == "stereo" and seq.name == "04"
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-5, 5, 50), rng.uniform(-2, 2, 50), rng.uniform(4, 40, 50)])
    Xh = np.column_stack([X, np.ones(50)])
    for i, P in enumerate((P0, P1)):
        x = Xh @ np.array(P).reshape(3, 4).T
        uv_kitti = x[:, :2] / x[:, 2:]
        T_c_b = np.linalg.inv(seq.T_b_c[i])
        uv, _ = seq.cameras[i].project(X @ T_c_b[:3, :3].T + T_c_b[:3, 3])
        assert np.allclose(uv, uv_kitti, atol=1e-9)


def test_reads_frames_sizes_times_and_poses(tmp_path: Path) -> None:
    seq = open_sequence(_kitti(tmp_path / "seq", n=4, size=(90, 30)))
    assert len(seq) == 4
    frames = list(seq.frames())
    assert [f.t_ns for f in frames] == [0, 100_000_000, 200_000_000, 300_000_000]
    img = _decode(frames[2].image.load())
    assert img.shape == (30, 90) and int(img[0, 0]) == 2
    assert frames[2].right is not None
    right = _decode(frames[2].right.load())
    assert int(right[0, 0]) == 102
    assert (seq.cameras[0].width, seq.cameras[0].height) == (90, 30) and seq.cameras[0].distortion is None
    gt = seq.ground_truth
    assert gt is not None and seq.ground_truth_frame == "cam0"
    assert gt.t_ns.tolist() == [f.t_ns for f in frames]
    assert gt.poses[3, 2, 3] == pytest.approx(3.6)


def test_mono_without_image_1_and_without_poses(tmp_path: Path) -> None:
    seq = open_sequence(_kitti(tmp_path / "s", right=False, poses=False))
    assert seq.sensor_kind == "mono" and len(seq.cameras) == 1 and seq.ground_truth is None
    assert all(f.right is None for f in seq.frames())


def test_png_size_matches_opencv() -> None:
    for w, h in ((1, 1), (1226, 370), (7, 300)):
        data = _png(w, h)
        decoded = _decode(data)
        assert png_size(data, "x.png") == (decoded.shape[1], decoded.shape[0]) == (w, h)
    _, jpg = cv2.imencode(".jpg", np.zeros((4, 4), np.uint8))
    with pytest.raises(KittiError, match=r"x\.jpg: not a PNG"):
        png_size(jpg.tobytes(), "x.jpg")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (_calib(("P1", P1)), r"calib.txt: no P0 line"),
        (_calib(("P0", P0)) + "P1: 1 2 3\n", r"calib.txt:2: P1 has 3 numbers, expected 12"),
        (_calib(("P0", P0)) + "P1 1 2 3\n", r"calib.txt:2: expected 'NAME: 12 numbers'"),
        (_calib(("P0", P0), ("P0", P0)), r"calib.txt:2: P0 appears twice \(first on line 1\)"),
        ("P0: " + " ".join(["x"] * 12) + "\n", r"calib.txt:1: P0 has a field that is not a number"),
        (_calib(("P0", [1.0, 0, 0, 0, 0.5, 1, 0, 0, 0, 0, 1, 0])), r"calib.txt:1: P0 is not a rectified"),
        (
            _calib(("P0", [-1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0])),
            r"calib.txt:1: P0 has a non-positive focal",
        ),
    ],
)
def test_calib_errors(text: str, message: str) -> None:
    with pytest.raises(KittiError, match=message):
        parse_calib(text, "calib.txt")


def test_image_list_and_times_must_agree(tmp_path: Path) -> None:
    root = _kitti(tmp_path / "s", n=3)
    (root / "image_0" / "000001.png").unlink()
    with pytest.raises(KittiError, match=r"image_0/000001.png: missing \(times.txt lists 3 frames\)"):
        open_sequence(root)
    (root / "image_0" / "000001.png").write_bytes(_png(64, 24))
    (root / "image_0" / "000003.png").write_bytes(_png(64, 24))
    with pytest.raises(KittiError, match=r"image_0/000003.png: not one of the 3 frames"):
        open_sequence(root)
    (root / "image_0" / "000003.png").unlink()
    (root / "calib.txt").write_text(_calib(("P0", P0)))
    with pytest.raises(KittiError, match=r"image_1/ exists but calib.txt has no P1"):
        open_sequence(root)


@pytest.mark.parametrize(
    ("file", "content", "message"),
    [
        ("times.txt", "0.0\n0.1\nabc\n", r"times.txt:3"),
        ("times.txt", "0.0\n0.1\n0.1\n", r"times.txt: time of frame 2 is not after the previous one"),
        ("poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", r"poses.txt:2"),
        ("poses.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n", r"poses.txt: 1 poses but 3 times"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path: Path, file: str, content: str, message: str) -> None:
    root = _kitti(tmp_path / "s", n=3)
    (root / file).write_text(content)
    with pytest.raises(SequenceError, match=message):
        open_sequence(root)
