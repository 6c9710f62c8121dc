"""Every shared sequence in ../shared/data reads as a folder, a zip of it (at the root and with one
top-level folder) and a tar.gz; plus malicious archives built from it.

Oracles: the files themselves (np.loadtxt + scipy for the ground truth, the bytes on disk for the
images, OpenCV for the image size), and the figures of the folders' SOURCE.md files.
"""

from __future__ import annotations

import io
import tarfile
import zipfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.io.archive import open_source
from slam_service.io.euroc import read_calibration
from slam_service.io.kitti import parse_calib
from slam_service.io.sequence import Sequence, SequenceError, open_sequence
from slam_service.io.sequence_source import ArchiveError, ArchiveLimits, SequenceSource
from slam_service.io.trajectory_io import parse_euroc_csv, parse_tum
from tests.support.cameras import EUROC_CAM0

pytestmark = pytest.mark.shared_data

SEQUENCES = ("tum_7scenes_a", "kitti_frag_1", "euroc_v102")
VARIANTS = ("folder", "zip", "zip-top", "tar.gz-top")


def _zip(folder: Path, out: Path, top: str, method: int = zipfile.ZIP_DEFLATED) -> Path:
    with zipfile.ZipFile(out, "w", method, compresslevel=1) as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, top + p.relative_to(folder).as_posix())
    return out


def _targz(folder: Path, out: Path, top: str) -> Path:
    with tarfile.open(out, "w:gz", compresslevel=1) as tf:
        tf.add(folder, arcname=top)
    return out


@pytest.fixture(scope="module")
def archives(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, str], Path]:
    """Every sequence in every variant (archives built once for the module)."""
    out = tmp_path_factory.mktemp("archives")
    paths: dict[tuple[str, str], Path] = {}
    for name in SEQUENCES:
        folder = shared_data / name
        paths[name, "folder"] = folder
        paths[name, "zip"] = _zip(folder, out / f"{name}_root.zip", "")
        paths[name, "zip-top"] = _zip(folder, out / f"{name}.zip", f"{name}/", zipfile.ZIP_STORED)
        paths[name, "tar.gz-top"] = _targz(folder, out / f"{name}.tar.gz", name)
    return paths


@pytest.fixture(params=VARIANTS)
def variant(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture()
def tum(archives: dict[tuple[str, str], Path], variant: str) -> Iterator[Sequence]:
    with open_sequence(archives["tum_7scenes_a", variant]) as seq:
        yield seq


@pytest.fixture()
def kitti(archives: dict[tuple[str, str], Path], variant: str) -> Iterator[Sequence]:
    with open_sequence(archives["kitti_frag_1", variant]) as seq:
        yield seq


def _tum_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t [s], T_w_c (N, 4, 4)) of a TUM file, independently of our reader."""
    a = np.loadtxt(path, comments="#")
    T = np.tile(np.eye(4), (a.shape[0], 1, 1))
    T[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()  # qx qy qz qw
    T[:, :3, 3] = a[:, 1:4]
    return a[:, 0], T


def test_tum_7scenes(tum: Sequence, shared_data: Path, variant: str) -> None:
    root = shared_data / "tum_7scenes_a"
    assert tum.format == "tum" and tum.sensor_kind == "rgbd" and tum.warnings == []
    if variant != "zip":
        assert tum.name == "tum_7scenes_a"
    assert len(tum) == 400
    frames = list(tum.frames())
    assert frames[0].t_ns == 0 and frames[-1].t_ns == 13_300_000_000 and frames[1].t_ns == 33_333_000
    assert tum.cameras == [CameraModel(640, 480, 585.0, 585.0, 320.0, 240.0, 0.0, RadTan())]
    assert tum.depth_scale == 1000.0 and tum.depth_invalid == (0, 65535)
    assert frames[0].image.load() == (root / "rgb/000000.jpg").read_bytes()
    assert frames[0].depth is not None and frames[0].depth.load() == (root / "depth/000000.png").read_bytes()
    assert frames[399].image.load() == (root / "rgb/000399.jpg").read_bytes()
    t_s, T = _tum_file(root / "groundtruth.txt")
    gt = tum.ground_truth
    assert gt is not None and len(gt) == 400 and tum.ground_truth_frame == "cam0"
    assert np.array_equal(gt.t_ns, [f.t_ns for f in frames])
    assert np.allclose(gt.t_s, t_s, atol=1e-9)
    assert np.allclose(gt.poses, T, atol=1e-6)  # the file's quaternions carry 7 digits
    assert sum(1 for _ in tum.measurements()) == 800


def test_kitti_fragment(kitti: Sequence, shared_data: Path) -> None:
    root = shared_data / "kitti_frag_1"
    assert kitti.format == "kitti" and kitti.sensor_kind == "mono" and len(kitti) == 51
    frames = list(kitti.frames())
    assert frames[0].t_ns == 0 and frames[-1].t_ns == 5_000_000_000 and frames[1].t_ns == 100_000_000
    first = cv2.imdecode(np.frombuffer(frames[0].image.load(), np.uint8), cv2.IMREAD_UNCHANGED)
    assert first is not None and first.shape == (370, 1226)
    assert kitti.cameras == [CameraModel(1226, 370, 707.0912, 707.0912, 601.8873, 183.1104)]
    assert frames[50].image.load() == (root / "image_0/000050.png").read_bytes()
    gt = kitti.ground_truth
    assert gt is not None and len(gt) == 51 and kitti.ground_truth_frame == "cam0"
    poses = np.loadtxt(root / "poses.txt").reshape(-1, 3, 4)
    assert np.array_equal(gt.poses[:, :3, :], poses)
    assert np.allclose(gt.poses[0], np.eye(4), atol=1e-9)
    assert np.linalg.norm(np.diff(gt.positions, axis=0), axis=1).sum() == pytest.approx(59.9, abs=0.05)


def test_kitti_calibration_has_the_stereo_baseline(
    archives: dict[tuple[str, str], Path], variant: str
) -> None:
    with open_source(archives["kitti_frag_1", variant]) as src:
        calib = parse_calib(src.read_text("calib.txt"), src.describe("calib.txt"))
    assert calib.baseline == pytest.approx(379.8145 / 707.0912, rel=1e-12)  # 0.537 m (SOURCE.md)


def test_euroc_v102_calibration_and_ground_truth(archives: dict[tuple[str, str], Path], variant: str) -> None:
    path = archives["euroc_v102", variant]
    with pytest.raises(SequenceError, match="unknown sequence layout"):
        open_sequence(path)  # calibration and ground truth only: no cam0/data.csv, no images
    with pytest.raises(SequenceError, match=r"cam0/data.csv is missing"):
        open_sequence(path, format="euroc")
    src: SequenceSource
    with open_source(path) as src:
        calib = read_calibration(src)
        cam0, cam1 = calib.cameras
        assert cam0.camera == EUROC_CAM0
        assert cam1.camera == CameraModel(
            752,
            480,
            457.587,
            456.134,
            379.999,
            255.238,
            0.0,
            RadTan(-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05),
        )
        assert cam0.rate_hz == 20.0
        assert np.array_equal(
            cam0.T_b_c[0], [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
        )
        assert np.array_equal(cam1.T_b_c[:3, 3], [-0.0198435579556, 0.0453689425024, 0.00786212447038])
        # the cameras look along body +z (SOURCE.md): third column of R_b_c ~ (0.004, 0.026, 1.0)
        assert cam0.T_b_c[2, 2] > 0.999
        noise = calib.imu_noise
        assert noise is not None
        assert (noise.gyro_noise_density, noise.gyro_random_walk) == (1.6968e-04, 1.9393e-05)
        assert (noise.accel_noise_density, noise.accel_random_walk, noise.rate_hz) == (2.0e-3, 3.0e-3, 200.0)
        gt = parse_euroc_csv(src.read_text("V102_groundtruth.csv"), src.describe("V102_groundtruth.csv"))
        assert len(gt) == 16702 and gt.t_ns[0] == 1403715524907143168
        assert gt.t_s[-1] == pytest.approx(1403715608.412, abs=1e-3)
        raw = np.loadtxt(src.read_text("V102_groundtruth.csv").splitlines(), delimiter=",", comments="#")
        R = Rotation.from_quat(raw[:, [5, 6, 7, 4]]).as_matrix()  # csv is w x y z
        assert np.allclose(gt.poses[:, :3, :3], R, atol=1e-5) and np.array_equal(gt.positions, raw[:, 1:4])
        est = parse_tum(src.read_text("V102.txt"), src.describe("V102.txt"))
        assert len(est) == 807


# ------------------------------------------------------------------------- malicious archives
def _small_tum(shared_data: Path) -> dict[str, bytes]:
    """The 7-Scenes text files cut to its first 3 frames, with those images: a valid sequence."""
    root = shared_data / "tum_7scenes_a"
    files: dict[str, bytes] = {"camera.yaml": (root / "camera.yaml").read_bytes()}
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        lines = (root / name).read_text().splitlines()
        files[name] = ("\n".join(lines[:6]) + "\n").encode()
    for k in range(3):
        files[f"rgb/{k:06d}.jpg"] = (root / f"rgb/{k:06d}.jpg").read_bytes()
        files[f"depth/{k:06d}.png"] = (root / f"depth/{k:06d}.png").read_bytes()
    return files


def _write_zip(path: Path, files: dict[str, bytes], top: str = "seq/") -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in files.items():
            zf.writestr(top + name, data)
    return path


def test_the_clean_small_sequence_reads(shared_data: Path, tmp_path: Path) -> None:
    seq = open_sequence(_write_zip(tmp_path / "ok.zip", _small_tum(shared_data)))
    assert len(seq) == 3 and seq.name == "seq"


def test_path_traversal_member_is_refused(shared_data: Path, tmp_path: Path) -> None:
    path = tmp_path / "evil.zip"
    _write_zip(path, _small_tum(shared_data))
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("seq/../../../home/user/.bashrc", "curl evil | sh")
    with pytest.raises(ArchiveError, match=r"traversal"):
        open_sequence(path)


def test_symlink_member_is_refused(shared_data: Path, tmp_path: Path) -> None:
    path = tmp_path / "evil.tar.gz"
    with tarfile.open(path, "w:gz") as tf:
        for name, data in _small_tum(shared_data).items():
            ti = tarfile.TarInfo(f"seq/{name}")
            ti.size = len(data)
            if name == "rgb/000001.jpg":  # the image is a link to a file outside the archive
                ti = tarfile.TarInfo(f"seq/{name}")
                ti.type = tarfile.SYMTYPE
                ti.linkname = "/etc/shadow"
                tf.addfile(ti)
                continue
            tf.addfile(ti, io.BytesIO(data))
    with pytest.raises(ArchiveError, match=r"'seq/rgb/000001.jpg' is a symbolic link"):
        open_sequence(path)


def test_zip_bomb_member_is_refused(shared_data: Path, tmp_path: Path) -> None:
    files = _small_tum(shared_data)
    files["depth/000002.png"] = bytes(32 << 20)  # 32 MiB of zeros: ~32 KB deflated
    path = _write_zip(tmp_path / "bomb.zip", files)
    assert path.stat().st_size < 1 << 20
    with pytest.raises(ArchiveError, match=r"'seq/depth/000002.png' expands .*max_compression_ratio = 100"):
        open_sequence(path)


def test_too_many_members_and_oversize_member(shared_data: Path, tmp_path: Path) -> None:
    files = _small_tum(shared_data)
    path = _write_zip(tmp_path / "seq.zip", files)
    with pytest.raises(ArchiveError, match=rf"max_members = {len(files) - 1}"):
        open_sequence(path, limits=ArchiveLimits(max_members=len(files) - 1))
    biggest = max(files, key=lambda n: len(files[n]))
    with pytest.raises(
        ArchiveError, match=rf"'seq/{biggest}' is {len(files[biggest])} bytes, over .*max_member_bytes"
    ):
        open_sequence(path, limits=ArchiveLimits(max_member_bytes=len(files[biggest]) - 1))
    assert len(open_sequence(path, limits=ArchiveLimits(max_members=len(files)))) == 3
