"""service.results: every result form against an independent oracle: scipy's quaternions and rotations, a
brute-force filter of the map, numpy reading the binary PLY, pycolmap reading the COLMAP zip, Decimal
arithmetic for the seconds, closed-form alignments for the metrics; and every error naming what is wrong.
The HTTP side (statuses, media types) is tested in tests/api/test_routes_results.py."""

from __future__ import annotations

import decimal
import io
import zipfile
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel
from slam_service.io.trajectory_io import format_euroc, format_kitti, format_tum, parse_tum
from slam_service.messages import Trajectory
from slam_service.service import results as R
from slam_service.service.engine import KeyframeMap, MapPoints

FloatArray = NDArray[np.float64]


def trajectory(n: int, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, rng=rng).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(scale=0.1, size=(n, 3)), axis=0)
    t_ns = 1_403_715_273_262_142_976 + np.arange(n, dtype=np.int64) * 33_333_333
    return Trajectory(t_ns, T)


def landmarks(n: int, seed: int = 1) -> MapPoints:
    rng = np.random.default_rng(seed)
    ids = rng.permutation(np.arange(100, 100 + n)).astype(np.int64)
    p_w = rng.uniform(-2.0, 2.0, (n, 3)) + np.array([0.0, 0.0, 4.0])
    return MapPoints(ids, p_w, rng.integers(0, 256, (n, 3), dtype=np.uint8))


# ---------------------------------------------------------------------------------------- trajectory
def test_seconds_is_the_nearest_float_to_the_exact_decimal() -> None:
    for ns in (0, 1, 999_999_999, 1_403_715_273_262_142_976, 2**63 - 1):
        assert R.seconds(ns) == float(decimal.Decimal(ns) / decimal.Decimal(10**9))


def test_the_trajectory_document_against_scipy() -> None:
    traj = trajectory(20)
    doc = R.trajectory_document("s1", traj, keyframes=True)
    assert (doc["session_id"], doc["keyframes"], len(doc["poses"])) == ("s1", True, 20)
    for pose, ns, T in zip(doc["poses"], traj.t_ns.tolist(), traj.poses, strict=True):
        assert pose["t_ns"] == ns and pose["kf_id"] is None
        assert pose["t"] == float(decimal.Decimal(ns) / decimal.Decimal(10**9))
        assert pose["position"] == T[:3, 3].tolist()
        w, x, y, z = pose["quaternion"]
        np.testing.assert_allclose(Rotation.from_quat([x, y, z, w]).as_matrix(), T[:3, :3], atol=1e-12)
    assert R.trajectory_document("s1", Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4))), False) == {
        "session_id": "s1",
        "keyframes": False,
        "poses": [],
    }


def test_trajectory_text_is_the_io_writers_and_a_header_when_empty() -> None:
    traj = trajectory(5)
    assert R.trajectory_text(traj, "tum", "x") == format_tum(traj, "x")
    assert R.trajectory_text(traj, "kitti", "x") == format_kitti(traj, "x")
    assert R.trajectory_text(traj, "euroc", "x") == format_euroc(traj, "x")
    empty = Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    assert R.trajectory_text(empty, "tum", "x") == "# timestamp tx ty tz qx qy qz qw\n"
    assert R.trajectory_text(empty, "kitti", "x") == ""
    assert R.trajectory_text(empty, "euroc", "x").startswith("#timestamp [ns],")


# ----------------------------------------------------------------------------------------------- map
@pytest.mark.parametrize("sensor", ["rgbd", "stereo"])
def test_the_map_document_against_a_brute_force_filter(sensor: str) -> None:
    points = landmarks(300)
    box = ((-1.0, -1.5, 3.0), (1.0, 0.5, 5.5))
    doc = R.map_document("s1", points, sensor, box, limit=25)
    inside = sorted(
        (int(i), p, c)
        for i, p, c in zip(points.ids, points.p_w, points.colour, strict=True)
        if all(lo <= v <= hi for v, lo, hi in zip(p, box[0], box[1], strict=True))
    )
    assert doc["total"] == len(inside) > 25 and doc["truncated"] is True
    assert [pt["id"] for pt in doc["points"]] == [i for i, _, _ in inside[:25]]
    for pt, (_, p, c) in zip(doc["points"], inside, strict=False):
        assert pt["xyz"] == p.tolist()
        assert pt["rgb"] == (c[::-1].tolist() if sensor == "rgbd" else None)  # BGR -> RGB
    everything = R.map_document("s1", points, sensor, None, limit=1000)
    assert everything["total"] == 300 and not everything["truncated"]


def test_the_ply_reads_back_with_numpy() -> None:
    points = landmarks(50)
    data = R.map_ply(points, "rgbd")
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii")
    assert "format binary_little_endian 1.0" in header and "element vertex 50" in header
    names = [line.split()[-1] for line in header.splitlines() if line.startswith("property")]
    types = [line.split()[1] for line in header.splitlines() if line.startswith("property")]
    np_type = {"float": "<f4", "double": "<f8", "uchar": "u1"}
    rows = np.frombuffer(
        data[end:], dtype=np.dtype([(n, np_type[t]) for n, t in zip(names, types, strict=True)])
    )
    assert rows.shape == (50,)
    xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)
    np.testing.assert_allclose(xyz, points.p_w, rtol=1e-6)
    rgb = np.stack([rows["red"], rows["green"], rows["blue"]], axis=1)
    np.testing.assert_array_equal(rgb, points.colour[:, ::-1])
    assert b"red" not in R.map_ply(points, "mono")  # colours for RGB-D only


def keyframe_map(camera: CameraModel, n_kf: int = 4) -> KeyframeMap:
    """Keyframes looking down +z that observe every landmark at its pinhole projection (K alone: no
    distortion), an oracle independent of geometry.camera."""
    points = landmarks(40)
    T = np.tile(np.eye(4), (n_kf, 1, 1))
    T[:, 0, 3] = np.linspace(-0.3, 0.3, n_kf)
    obs_image, obs_point, obs_uv = [], [], []
    for k in range(n_kf):
        p_c = points.p_w - T[k, :3, 3]
        uv = p_c[:, :2] / p_c[:, 2:] * [camera.fu, camera.fv] + [camera.cu, camera.cv]
        obs_image.append(np.full(len(uv), k))
        obs_point.append(np.arange(len(uv)))
        obs_uv.append(uv)
    return KeyframeMap(
        camera,
        np.arange(n_kf, dtype=np.int64) * 3,
        1_000_000_000 + np.arange(n_kf, dtype=np.int64) * 100_000_000,
        T,
        points,
        np.concatenate(obs_image).astype(np.int64),
        np.concatenate(obs_point).astype(np.int64),
        np.concatenate(obs_uv),
    )


def test_the_colmap_zip_reads_in_pycolmap_and_is_deterministic(tmp_path: Path) -> None:
    kmap = keyframe_map(CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5))
    data = R.colmap_zip("s1", "rgbd", kmap)
    assert data == R.colmap_zip("s1", "rgbd", kmap)  # fixed member times: the same bytes
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        assert {"cameras.txt", "images.txt", "points3D.txt"} <= set(z.namelist())
        z.extractall(tmp_path)
    rec = pycolmap.Reconstruction(str(tmp_path))
    assert rec.num_images() == 4 and rec.num_points3D() == 40
    assert sorted(im.name for im in rec.images.values()) == [
        f"kf_{3 * k:06d}_{1_000_000_000 + k * 100_000_000}.png" for k in range(4)
    ]
    assert all(p.track.length() == 4 for p in rec.points3D.values())
    colours = sorted(tuple(int(c) for c in p.color) for p in rec.points3D.values())
    assert colours == sorted(tuple(int(c) for c in rgb) for rgb in kmap.points.colour[:, ::-1])


def test_a_camera_with_skew_has_no_colmap_form() -> None:
    kmap = keyframe_map(CameraModel(640, 480, 500.0, 500.0, 319.5, 239.5, skew=2.0))
    with pytest.raises(R.NotRepresentable, match="session 's1': no COLMAP model"):
        R.colmap_zip("s1", "mono", kmap)


# -------------------------------------------------------------------------------------- ground truth
def test_ground_truth_text_errors_name_the_line() -> None:
    with pytest.raises(R.GroundTruthError, match=r"ground-truth:2: byte 0xff") as info:
        R.parse_ground_truth(b"0 0 0 0 0 0 0 1\n\xff\n")
    assert info.value.line == 2 and info.value.pose is None
    with pytest.raises(R.GroundTruthError, match="ground-truth:3") as info:
        R.parse_ground_truth(b"# c\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n")
    assert info.value.line == 3
    with pytest.raises(R.GroundTruthError, match="no poses") as info:
        R.parse_ground_truth(b"# nothing\n")
    assert info.value.line is None


def test_ground_truth_from_numbers_against_scipy_and_through_its_stored_tum() -> None:
    traj = trajectory(10, seed=3)
    q_xyzw = Rotation.from_matrix(traj.poses[:, :3, :3]).as_quat()
    q_wxyz = q_xyzw[:, [3, 0, 1, 2]] * 1.0004  # off unit norm within the TUM tolerance: normalised
    gt = R.ground_truth_from_poses(traj.t_ns.tolist(), traj.poses[:, :3, 3].tolist(), q_wxyz.tolist())
    np.testing.assert_array_equal(gt.t_ns, traj.t_ns)
    np.testing.assert_allclose(gt.poses, traj.poses, atol=1e-12)
    stored = parse_tum(R.ground_truth_tum(gt).decode(), "stored")
    np.testing.assert_array_equal(stored.t_ns, gt.t_ns)
    np.testing.assert_allclose(stored.poses, gt.poses, atol=1e-12)


@pytest.mark.parametrize(
    ("t", "q", "pose", "needle"),
    [
        ([0, 2, 1], [[1, 0, 0, 0]] * 3, 2, "earlier than the previous one"),
        ([0, 1, 1], [[1, 0, 0, 0], [1.1, 0, 0, 0], [1, 0, 0, 0]], 1, "quaternion norm 1.1 is not 1"),
    ],
)
def test_ground_truth_from_numbers_errors_name_the_pose(
    t: list[int], q: list[list[float]], pose: int, needle: str
) -> None:
    with pytest.raises(R.GroundTruthError, match=needle) as info:
        R.ground_truth_from_poses(t, [[0.0, 0.0, 0.0]] * 3, q)
    assert info.value.pose == pose and str(info.value).startswith(f"poses[{pose}]: ")


def test_the_ground_truth_file_of_a_session(tmp_path: Path) -> None:
    assert R.read_ground_truth(tmp_path) is None
    traj = trajectory(3)
    R.ground_truth_path(tmp_path).write_bytes(R.ground_truth_tum(traj))
    got = R.read_ground_truth(tmp_path)
    assert got is not None and got.t_ns.tolist() == traj.t_ns.tolist()
    assert R.ground_truth_path(tmp_path) == tmp_path / "ground_truth.tum"


# ---------------------------------------------------------------------------------------------- metrics
def test_auto_alignment_is_sim3_for_monocular_sensors_only() -> None:
    assert [R.alignment(s, "auto") for s in ("mono", "mono-inertial", "stereo", "rgbd")] == [
        "sim3",
        "sim3",
        "se3",
        "se3",
    ]
    assert R.alignment("mono", "none") == "none"


def test_metrics_recover_a_closed_form_similarity() -> None:
    est = trajectory(60, seed=4)
    R_g = Rotation.from_rotvec([0.2, -0.4, 1.0]).as_matrix()
    t_g, s = np.array([1.0, -2.0, 0.5]), 2.5
    gt_poses = est.poses.copy()
    gt_poses[:, :3, :3] = R_g @ est.poses[:, :3, :3]
    gt_poses[:, :3, 3] = s * est.poses[:, :3, 3] @ R_g.T + t_g
    doc = R.metrics_document("s1", est, Trajectory(est.t_ns, gt_poses), "sim3", 1.0, "f")
    assert doc["session_id"] == "s1" and "plot" not in doc
    assert doc["ate"]["rmse"] < 1e-9 and doc["matched"] == 60 and doc["alignment"] == "sim3"
    np.testing.assert_allclose(doc["scale"], s, rtol=1e-9)
    np.testing.assert_allclose(doc["rotation"], R_g, atol=1e-9)


def test_metrics_without_a_pose_or_an_association_are_nothing_to_evaluate() -> None:
    gt = trajectory(10)
    empty = Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    with pytest.raises(R.NothingToEvaluate, match="has no tracked pose yet"):
        R.metrics_document("s1", empty, gt, "se3", 1.0, "f")
    later = Trajectory(gt.t_ns + 10**12, gt.poses)  # 1000 s later: nothing within MAX_DT_S
    with pytest.raises(R.NothingToEvaluate, match="cannot be evaluated against the ground truth"):
        R.metrics_document("s1", later, gt, "se3", 1.0, "f")


def test_metrics_pair_poses_by_time_even_at_t_zero_with_repeated_ground_truth_stamps() -> None:
    """A ground truth with repeated stamps and a trajectory starting at t = 0: eval's index matching of
    KITTI poses (t_ns == 0, 1, 2...) must not apply, and the message says what the two hold."""
    gt = trajectory(6, seed=2)
    gt = Trajectory(np.repeat(np.arange(3, dtype=np.int64) * 100_000_000, 2), gt.poses)  # 0 0 .1 .1 .2 .2
    first = Trajectory(np.zeros(1, np.int64), gt.poses[:1])  # one tracked pose, at t = 0
    with pytest.raises(R.NothingToEvaluate) as info:
        R.metrics_document("s1", first, gt, "se3", 1.0, "f")
    msg = str(info.value)
    assert "KITTI" not in msg and "pose indices" not in msg
    assert "Umeyama alignment needs at least 3 points, got 1" in msg
    assert "trajectory: 1 pose, 0.000000000..0.000000000 s" in msg
    assert (
        "ground truth: 6 poses, 0.000000000..0.200000000 s, 3 of them repeating the previous timestamp" in msg
    )
    # Paired by time, repeated stamps evaluate (each estimate pose takes one of its stamp's poses).
    est = Trajectory(np.arange(3, dtype=np.int64) * 100_000_000, gt.poses[1::2])
    doc = R.metrics_document("s1", est, gt, "se3", 1.0, "f")
    assert doc["matched"] == 3 and np.isfinite(doc["ate"]["rmse"])
