"""slam_service.io.sequence: open_sequence over a folder, .zip, .tar and .tar.gz of each layout (TUM
RGB-D, EuRoC/ASL, KITTI odometry), the time-ordered measurements() stream, and the errors of a bad path
or an unknown layout.

Oracles: the timestamps and bytes the tests write themselves; the merge order is checked against a
plain sort of (time, kind) pairs.
"""

from __future__ import annotations

import tarfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.io.archive import open_source
from slam_service.io.camera_yaml import CameraConfig, format_camera_yaml
from slam_service.io.kitti import KittiError
from slam_service.io.sequence import (
    Sequence,
    SequenceError,
    check_increasing,
    detect_format,
    open_sequence,
    sequence_name,
)
from slam_service.io.sequence_source import ArchiveError
from slam_service.messages import Frame, GroundTruthPose, ImuSample, Trajectory
from tests.support.cameras import EUROC_CAM0

T0 = 1_403_715_524_907_143_168  # EuRoC-like nanoseconds (not representable as a float)
CAM_DT = 50_000_000  # 20 Hz
IMU_DT = 5_000_000  # 200 Hz
N_FRAMES = 4
PINHOLE = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)


def _tum_seconds(ns: int) -> str:
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def _png(value: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((24, 32), value, np.uint8))
    assert ok
    return buf.tobytes()


# ------------------------------------------------------------------------- the three layouts
def _write_tum(root: Path) -> list[int]:
    """rgb + depth at the same stamps, ground truth at every frame; returns the frame times [ns]."""
    t = [T0 + k * CAM_DT for k in range(N_FRAMES)]
    for d in ("rgb", "depth"):
        (root / d).mkdir(parents=True)
        lines = [f"# {d}", "# timestamp filename"]
        for k, tk in enumerate(t):
            (root / d / f"{k}.png").write_bytes(f"{d}{k}".encode())
            lines.append(f"{_tum_seconds(tk)} {d}/{k}.png")
        (root / f"{d}.txt").write_text("\n".join(lines) + "\n")
    gt = [f"{_tum_seconds(tk)} {0.1 * k!r} 0 0 0 0 0 1" for k, tk in enumerate(t)]
    (root / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(gt) + "\n")
    config = CameraConfig(camera=PINHOLE, depth_scale=5000.0, depth_invalid=(0,))
    (root / "camera.yaml").write_text(format_camera_yaml(config))
    return t


def _sensor_yaml(cam: CameraModel, x: float) -> str:
    d = cam.distortion
    assert d is not None
    return (
        "sensor_type: camera\n"
        "T_BS:\n  cols: 4\n  rows: 4\n"
        f"  data: [1.0, 0.0, 0.0, {x!r}, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]\n"
        f"rate_hz: 20\nresolution: [{cam.width}, {cam.height}]\ncamera_model: pinhole\n"
        f"intrinsics: [{cam.fu!r}, {cam.fv!r}, {cam.cu!r}, {cam.cv!r}]\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: [{d.k1!r}, {d.k2!r}, {d.p1!r}, {d.p2!r}]\n"
    )


IMU_YAML = """sensor_type: imu
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
rate_hz: 200
gyroscope_noise_density: 1.6968e-04
gyroscope_random_walk: 1.9393e-05
accelerometer_noise_density: 2.0000e-3
accelerometer_random_walk: 3.0000e-3
"""


def _write_euroc(root: Path) -> list[int]:
    """mav0/ with stereo cameras, IMU and ground truth at 200 Hz; returns the frame times [ns]."""
    mav = root / "mav0"
    t = [T0 + k * CAM_DT for k in range(N_FRAMES)]
    for i, cam in enumerate(("cam0", "cam1")):
        (mav / cam / "data").mkdir(parents=True)
        (mav / cam / "sensor.yaml").write_text(_sensor_yaml(EUROC_CAM0, -0.01 + 0.11 * i))
        rows = ["#timestamp [ns],filename"]
        for k, tk in enumerate(t):
            (mav / cam / "data" / f"{tk}.png").write_bytes(f"{cam}-{k}".encode())
            rows.append(f"{tk},{tk}.png")
        (mav / cam / "data.csv").write_text("\n".join(rows) + "\n")
    t_imu = [T0 + i * IMU_DT for i in range((N_FRAMES - 1) * 10 + 1)]
    (mav / "imu0").mkdir()
    (mav / "imu0" / "sensor.yaml").write_text(IMU_YAML)
    imu = [f"{ti},0.01,0.02,0.03,0.0,0.0,9.81" for ti in t_imu]
    (mav / "imu0" / "data.csv").write_text("#timestamp [ns],wx,wy,wz,ax,ay,az\n" + "\n".join(imu) + "\n")
    (mav / "state_groundtruth_estimate0").mkdir()
    gt = [f"{ti},{0.001 * i!r},0.0,0.0,1.0,0.0,0.0,0.0" for i, ti in enumerate(t_imu)]
    (mav / "state_groundtruth_estimate0" / "data.csv").write_text("#timestamp,p,q\n" + "\n".join(gt) + "\n")
    return t


def _write_kitti(root: Path) -> list[int]:
    """image_0/ and image_1/ PNGs, times.txt, calib.txt and poses.txt; returns the frame times [ns]."""
    times = [0.0, 0.103, 0.207, 0.31]
    for d in ("image_0", "image_1"):
        (root / d).mkdir(parents=True)
        for i in range(len(times)):
            (root / d / f"{i:06d}.png").write_bytes(_png(i))
    (root / "times.txt").write_text("".join(f"{v:.6e}\n" for v in times))
    p0 = [50.0, 0.0, 15.5, 0.0, 0.0, 50.0, 11.5, 0.0, 0.0, 0.0, 1.0, 0.0]
    p1 = [50.0, 0.0, 15.5, -27.0, 0.0, 50.0, 11.5, 0.0, 0.0, 0.0, 1.0, 0.0]
    (root / "calib.txt").write_text(
        "".join(f"{k}: " + " ".join(f"{v:.12e}" for v in m) + "\n" for k, m in (("P0", p0), ("P1", p1)))
    )
    (root / "poses.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * len(times))
    return [round(v * 1e9) for v in times]


WRITERS: dict[str, Callable[[Path], list[int]]] = {
    "tum": _write_tum,
    "euroc": _write_euroc,
    "kitti": _write_kitti,
}


def _zip(folder: Path, out: Path, top: str) -> Path:
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, top + p.relative_to(folder).as_posix())
    return out


def _tar(folder: Path, out: Path, top: str, mode: str) -> Path:
    with tarfile.open(out, mode) as tf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                tf.add(p, top + p.relative_to(folder).as_posix())
    return out


FORMS = ("folder", "zip", "zip-top", "tar-top", "tar.gz")


def _packed(folder: Path, form: str) -> tuple[Path, str]:
    """``folder`` as ``form``; returns the path and the sequence name open_sequence should give."""
    out = folder.parent
    if form == "folder":
        return folder, folder.name
    if form == "zip":
        return _zip(folder, out / "recording.zip", ""), "recording"
    if form == "zip-top":
        return _zip(folder, out / "archive.zip", "flight_7/"), "flight_7"
    if form == "tar-top":
        return _tar(folder, out / "archive.tar", "flight_7/", "w"), "flight_7"
    return _tar(folder, out / "recording.tar.gz", "", "w:gz"), "recording"


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("layout", sorted(WRITERS))
def test_every_layout_opens_from_a_folder_and_every_archive_kind(
    tmp_path: Path, layout: str, form: str
) -> None:
    folder = tmp_path / "seq_dir"
    folder.mkdir()
    t = WRITERS[layout](folder)
    path, name = _packed(folder, form)
    with open_sequence(path) as seq:
        assert isinstance(seq, Sequence)
        assert seq.format == layout and seq.name == name
        assert len(seq) == N_FRAMES and seq.frame_t_ns.tolist() == t
        assert [f.seq for f in seq.frames()] == list(range(N_FRAMES))
        first = next(seq.frames())
        expected = {"tum": b"rgb0", "euroc": b"cam0-0", "kitti": _png(0)}[layout]
        assert first.image.load() == expected
        assert seq.sensor_kind == {"tum": "rgbd", "euroc": "stereo-inertial", "kitti": "stereo"}[layout]
        assert seq.ground_truth is not None and len(seq.ground_truth) > 0
    # the same sequence read with the format named is the same
    with open_sequence(path, format=layout) as again:  # type: ignore[arg-type]
        assert again.frame_t_ns.tolist() == t


def test_closing_the_sequence_closes_its_archive(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    folder.mkdir()
    _write_tum(folder)
    with open_sequence(_zip(folder, tmp_path / "s.zip", "")) as seq:
        frame = next(seq.frames())
        assert frame.image.load() == b"rgb0"
    with pytest.raises((ArchiveError, ValueError)):
        frame.image.load()


# ----------------------------------------------------------------------------- the stream
_RANK = {ImuSample: 0, GroundTruthPose: 1, Frame: 2}


def test_measurements_are_one_time_ordered_stream_imu_then_ground_truth_then_frame(tmp_path: Path) -> None:
    t_frames = _write_euroc(tmp_path / "e")
    with open_sequence(tmp_path / "e") as seq:
        stream = list(seq.measurements())
        n_imu = len(seq.imu())
        assert len(stream) == N_FRAMES + 2 * n_imu  # IMU and ground truth at every IMU stamp
        # oracle: every message of the three lists, sorted by (time, IMU < ground truth < frame)
        everything = [*seq.frames(), *seq.imu(), *seq.ground_truth_poses()]
        expected = sorted(everything, key=lambda m: (m.t_ns, _RANK[type(m)]))
        assert [(m.t_ns, type(m)) for m in stream] == [(m.t_ns, type(m)) for m in expected]
        at_frame = [type(m) for m in stream if m.t_ns == t_frames[1]]
        assert at_frame == [ImuSample, GroundTruthPose, Frame]
        assert all(g.frame == "body" for g in stream if isinstance(g, GroundTruthPose))


def test_measurements_without_imu_are_frames_and_ground_truth(tmp_path: Path) -> None:
    _write_tum(tmp_path / "t")
    with open_sequence(tmp_path / "t") as seq:
        kinds = [type(m) for m in seq.measurements()]
    assert kinds == [GroundTruthPose, Frame] * N_FRAMES  # equal stamps: the ground truth first


# ----------------------------------------------------------------------------- errors
def test_a_missing_path_or_a_file_that_is_no_archive_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ArchiveError, match=r"nowhere: no such file or folder"):
        open_sequence(tmp_path / "nowhere")
    (tmp_path / "notes.txt").write_text("not a sequence\n")
    with pytest.raises(ArchiveError, match=r"notes.txt: not a folder, .zip, .tar or .tar.gz"):
        open_sequence(tmp_path / "notes.txt")


def test_an_unknown_layout_lists_what_it_found(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(SequenceError, match=r"unknown sequence layout: expected rgb.txt .* found nothing"):
        open_sequence(tmp_path / "empty")
    other = tmp_path / "photos"
    (other / "holiday").mkdir(parents=True)
    (other / "holiday" / "a.jpg").write_bytes(b"x")
    (other / "list.txt").write_text("a\n")
    with pytest.raises(SequenceError, match=r"found holiday/, list.txt$"):
        open_sequence(other)


def test_an_ambiguous_layout_asks_for_the_format(tmp_path: Path) -> None:
    both = tmp_path / "both"
    _write_euroc(both)
    _write_tum(both)
    with pytest.raises(SequenceError, match=r"ambiguous layout \(looks like tum and euroc\): pass format="):
        open_sequence(both)
    with open_sequence(both, format="tum") as seq:
        assert seq.format == "tum"


def test_the_wrong_or_an_unknown_format_and_a_missing_camera_file(tmp_path: Path) -> None:
    _write_tum(tmp_path / "t")
    with pytest.raises(KittiError):  # a SequenceError naming what KITTI needs
        open_sequence(tmp_path / "t", format="kitti")
    with pytest.raises(SequenceError, match=r"unknown format 'vicon'"):
        open_sequence(tmp_path / "t", format="vicon")  # type: ignore[arg-type]
    with pytest.raises(SequenceError, match=r"missing.yaml: no such file"):
        open_sequence(tmp_path / "t", camera=tmp_path / "missing.yaml")


# ----------------------------------------------------------------------------- helpers
def test_detect_format_and_sequence_name(tmp_path: Path) -> None:
    for layout, writer in WRITERS.items():
        folder = tmp_path / f"{layout}_run"
        folder.mkdir()
        writer(folder)
        with open_source(folder) as src:
            assert detect_format(src) == layout
            assert sequence_name(src) == f"{layout}_run"
    mav_only = _zip(tmp_path / "euroc_run", tmp_path / "V1_02.zip", "")
    with open_source(mav_only) as src:
        assert src.prefix in ("", "mav0/")
        assert sequence_name(src) == "V1_02"  # mav0/ belongs to the layout, not to the name


def test_sequence_checks_its_arrays_and_names_its_sensor() -> None:
    eye = np.eye(4)
    with pytest.raises(SequenceError, match=r"1 cameras but 2 T_b_c"):
        Sequence("s", "tum", [PINHOLE], [eye, eye], [])
    with pytest.raises(SequenceError, match="IMU arrays have different lengths"):
        Sequence("s", "euroc", [PINHOLE], [eye], [], imu_t_ns=[1, 2], imu_gyro=np.zeros((1, 3)))
    assert Sequence("s", "kitti", [PINHOLE], [eye], []).sensor_kind == "mono"
    assert Sequence("s", "kitti", [PINHOLE] * 2, [eye] * 2, []).sensor_kind == "stereo"
    imu = {"imu_t_ns": [1], "imu_gyro": np.zeros((1, 3)), "imu_accel": np.zeros((1, 3))}
    assert Sequence("s", "euroc", [PINHOLE], [eye], [], **imu).sensor_kind == "mono-inertial"  # type: ignore[arg-type]


def test_check_increasing_names_the_line() -> None:
    check_increasing([1, 2, 3], [4, 5, 6], "f.txt")
    with pytest.raises(
        SequenceError, match=r"f.txt:6: timestamp 2 ns is not after the previous one \(2 ns, line 5\)"
    ):
        check_increasing([1, 2, 2], [4, 5, 6], "f.txt")


def test_ground_truth_cam0_composes_the_body_extrinsic() -> None:
    """T_w_c0 = T_w_b T_b_c0 for a body ground truth (closed form: a pure translation pair), the ground
    truth itself when it is already cam0's, None without one."""
    T_b_c0 = np.eye(4)
    T_b_c0[:3, 3] = [0.1, -0.2, 0.3]
    T_w_b = np.stack([np.eye(4), np.eye(4)])
    T_w_b[1, :3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90 deg about z
    T_w_b[1, :3, 3] = [1.0, 2.0, 3.0]
    gt = Trajectory(np.array([T0, T0 + CAM_DT], np.int64), T_w_b)

    def seq(frame: str, ground_truth: Trajectory | None) -> Sequence:
        return Sequence(
            "s", "euroc", [PINHOLE], [T_b_c0], [], ground_truth=ground_truth, ground_truth_frame=frame
        )

    body = seq("body", gt).ground_truth_cam0()
    assert body is not None
    np.testing.assert_array_equal(body.t_ns, gt.t_ns)
    np.testing.assert_allclose(body.poses[0, :3, 3], [0.1, -0.2, 0.3])
    np.testing.assert_allclose(body.poses[1, :3, 3], [1.0 + 0.2, 2.0 + 0.1, 3.3])
    assert seq("cam0", gt).ground_truth_cam0() is gt
    assert seq("body", None).ground_truth_cam0() is None
