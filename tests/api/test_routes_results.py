"""api.routes_results: pose, trajectory, map, ground truth and metrics (events: test_routes_events.py).

With TestClient over a fake session manager (tests.support.fake_results: canned estimates, trajectories,
landmarks and an EventLog): every format against an independent oracle (scipy's quaternions, a
hand-written PLY reader, pycolmap reading the COLMAP zip, closed-form alignments for the metrics) and every
error path. End to end: a real SessionManager with worker processes, 25 frames of
7-Scenes PUT over HTTP, compared with ``slam-service run`` (``pipeline.run.run_sequence``) on the same
frames and with ``slam_service.eval.evaluate``."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pycolmap
import pytest
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from api.routes_events import EventStreamOptions, configure_event_streams
from api.routes_results import GROUND_TRUTH_FILE, results_router
from api.schemas import (
    GroundTruthAck,
    MapResponse,
    MetricsResponse,
    Pose,
    TrajectoryResponse,
)
from api.service_app import build_service_app
from api.settings import Settings
from slam_service.eval import evaluate
from slam_service.geometry.camera import CameraModel
from slam_service.io.trajectory_io import (
    format_euroc,
    format_kitti,
    format_tum,
    parse_euroc_csv,
    parse_kitti,
    parse_tum,
)
from slam_service.messages import Trajectory
from slam_service.service.engine import (
    EngineError,
    Estimate,
    FinishResult,
    KeyframeMap,
    MapPoints,
    StageResults,
)
from slam_service.service.finish import request_finish
from slam_service.service.server import ThreadedServer
from slam_service.service.session_errors import CapacityError, SessionFailedError
from slam_service.service.stage_files import write_stages
from tests.support.fake_results import (
    FakeResults,
    FloatArray,
    Reader,
    create,
    events_of,
    make_app,
    problem,
    service,
)


@pytest.fixture
def fake() -> FakeResults:
    return FakeResults()


@pytest.fixture
def client(tmp_path: Path, fake: FakeResults) -> Iterator[TestClient]:
    with TestClient(make_app(tmp_path, fake, poll_s=0.005, check_s=0.02)) as c:
        yield c


# ------------------------------------------------------------------------------------------- pose
def test_pose_while_initializing_and_once_tracked(client: TestClient, fake: FakeResults) -> None:
    sid = create(client)
    r = client.get(f"/v1/sessions/{sid}/pose")
    assert r.status_code == 200, r.text
    assert r.json() == Pose(session_id=sid, tracking="initializing").model_dump(mode="json")
    T = fake.sessions[sid].trajectory.poses[5]
    fake.sessions[sid].estimate = Estimate(sid, "weak", "few PnP inliers", 5, 1_166_666_665, T, None, 6, 2)
    body = client.get(f"/v1/sessions/{sid}/pose").json()
    assert body["tracking"] == "weak" and body["reason"] == "few PnP inliers"
    assert (body["seq"], body["t_ns"], body["t"]) == (5, 1_166_666_665, 1.166666665)
    np.testing.assert_array_equal(body["T_w_c"], T)
    assert body["covariance"] is None  # the engine has no marginals yet
    C = np.diag([1e-4, 2e-4, 3e-4, 1e-2, 2e-2, 3e-2])
    fake.sessions[sid].estimate = Estimate(sid, "ok", "tracked", 5, 1_166_666_665, T, C, 6, 2)
    np.testing.assert_array_equal(client.get(f"/v1/sessions/{sid}/pose").json()["covariance"], C)


# ------------------------------------------------------------------------------------- trajectory
@pytest.mark.parametrize("keyframes", [False, True])
def test_trajectory_json_against_scipy(client: TestClient, fake: FakeResults, keyframes: bool) -> None:
    sid = create(client)
    r = client.get(f"/v1/sessions/{sid}/trajectory", params={"keyframes": keyframes})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    body = TrajectoryResponse.model_validate(r.json())
    traj = fake.sessions[sid].keyframes if keyframes else fake.sessions[sid].trajectory
    assert body.keyframes is keyframes and len(body.poses) == len(traj)
    assert [p.t_ns for p in body.poses] == traj.t_ns.tolist()
    assert [p.t for p in body.poses] == (traj.t_ns / 1e9).tolist()
    np.testing.assert_array_equal([p.position for p in body.poses], traj.poses[:, :3, 3])
    q = np.array([p.quaternion for p in body.poses])  # (w, x, y, z)
    ref = Rotation.from_matrix(traj.poses[:, :3, :3]).as_quat(scalar_first=True)
    ref *= np.sign(ref[:, :1])  # the same rotation with w >= 0
    np.testing.assert_allclose(q, ref, atol=1e-12)
    assert all(p.kf_id is None for p in body.poses)  # the engine gives no keyframe ids


@pytest.mark.parametrize("keyframes", [False, True])
def test_trajectory_covariance_column(client: TestClient, fake: FakeResults, keyframes: bool) -> None:
    """Each pose carries the covariance of the keyframe at its timestamp, null where there is none."""
    sid = create(client)
    assert "covariance" not in client.get(f"/v1/sessions/{sid}/trajectory").json()["poses"][0]
    r = client.get(f"/v1/sessions/{sid}/trajectory", params={"keyframes": keyframes, "covariance": True})
    assert r.status_code == 200, r.text
    body = TrajectoryResponse.model_validate(r.json())
    covs = fake.sessions[sid].covariances
    assert covs is not None
    expected = dict(zip(covs.t_ns.tolist(), covs.covariance, strict=True))
    with_cov = 0
    for p in body.poses:
        if p.t_ns in expected:
            np.testing.assert_array_equal(p.covariance, expected[p.t_ns])
            with_cov += 1
        else:
            assert p.covariance is None  # a frame that is no keyframe, or the keyframe without one
    assert with_cov == len(expected)
    assert sum(p.covariance is None for p in body.poses) == len(body.poses) - len(expected)


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
def test_covariance_needs_json(client: TestClient, fmt: str) -> None:
    sid = create(client)
    body = problem(client.get(f"/v1/sessions/{sid}/trajectory?format={fmt}&covariance=true"), 422)
    assert body["errors"][0]["loc"] == ["query", "covariance"]
    assert f"covariance=true needs format=json: {fmt} has no column" in body["detail"]


def test_trajectory_text_formats_are_the_offline_writers_bytes(client: TestClient, fake: FakeResults) -> None:
    sid = create(client)
    traj, kfs = fake.sessions[sid].trajectory, fake.sessions[sid].keyframes
    cases = [
        ("tum", False, "text/plain", "trajectory.tum", format_tum(traj)),
        ("tum", True, "text/plain", "keyframes.tum", format_tum(kfs)),
        ("kitti", False, "text/plain", "trajectory.kitti.txt", format_kitti(traj)),
        ("euroc", True, "text/csv", "keyframes.csv", format_euroc(kfs)),
    ]
    for fmt, kf, media, name, expected in cases:
        r = client.get(f"/v1/sessions/{sid}/trajectory", params={"format": fmt, "keyframes": kf})
        assert r.status_code == 200, r.text
        assert r.headers["content-type"].split(";")[0] == media
        assert r.headers["content-disposition"] == f'attachment; filename="{name}"'
        assert r.text == expected
    # and they read back (TUM: nine-decimal seconds exact, poses to the last bit of repr)
    tum = parse_tum(client.get(f"/v1/sessions/{sid}/trajectory?format=tum").text, "tum")
    np.testing.assert_array_equal(tum.t_ns, traj.t_ns)
    np.testing.assert_allclose(tum.poses, traj.poses, atol=1e-12)
    euroc = parse_euroc_csv(client.get(f"/v1/sessions/{sid}/trajectory?format=euroc").text, "csv")
    np.testing.assert_array_equal(euroc.t_ns, traj.t_ns)
    kitti = parse_kitti(client.get(f"/v1/sessions/{sid}/trajectory?format=kitti").text, "kitti")
    np.testing.assert_allclose(kitti.poses, traj.poses, atol=1e-12)


@pytest.mark.parametrize("keyframes", [False, True])
def test_each_format_has_its_own_operation_with_the_same_bytes(
    client: TestClient, fake: FakeResults, keyframes: bool
) -> None:
    sid = create(client, "rgbd")
    kf = "true" if keyframes else "false"
    for fmt in ("tum", "kitti", "euroc"):
        by_query = client.get(f"/v1/sessions/{sid}/trajectory?format={fmt}&keyframes={kf}")
        own = client.get(f"/v1/sessions/{sid}/trajectory/{fmt}?keyframes={kf}")
        assert own.status_code == 200 and own.content == by_query.content
        assert own.headers["content-type"] == by_query.headers["content-type"]
        assert own.headers["content-disposition"] == by_query.headers["content-disposition"]
    for fmt in ("ply", "colmap"):
        by_query = client.get(f"/v1/sessions/{sid}/map?format={fmt}")
        own = client.get(f"/v1/sessions/{sid}/map/{fmt}")
        assert own.status_code == 200 and own.content == by_query.content
        assert own.headers["content-type"] == by_query.headers["content-type"]


def test_a_trajectory_without_poses_yet(client: TestClient, fake: FakeResults) -> None:
    sid = create(client)
    empty = Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    fake.sessions[sid].trajectory = empty
    assert client.get(f"/v1/sessions/{sid}/trajectory").json()["poses"] == []
    assert (
        client.get(f"/v1/sessions/{sid}/trajectory?format=tum").text == "# timestamp tx ty tz qx qy qz qw\n"
    )
    assert client.get(f"/v1/sessions/{sid}/trajectory?format=kitti").text == ""
    assert client.get(f"/v1/sessions/{sid}/trajectory?format=euroc").text.startswith("#timestamp [ns]")


@pytest.mark.parametrize(
    "query, where",
    [
        ("format=ply", "format"),
        ("format=TUM", "format"),
        ("keyframes=perhaps", "keyframes"),
        ("frames=all", "frames"),
    ],
)
def test_bad_trajectory_queries_are_422(client: TestClient, query: str, where: str) -> None:
    sid = create(client)
    body = problem(client.get(f"/v1/sessions/{sid}/trajectory?{query}"), 422)
    assert body["errors"][0]["loc"] == ["query", where]


# -------------------------------------------------------------------------------------------- map
def inside_oracle(ids: NDArray[np.int64], p: FloatArray, lo: list[float], hi: list[float]) -> list[int]:
    """Ids of the points inside the closed box, increasing (a plain loop)."""
    return sorted(
        int(i) for i, x in zip(ids, p, strict=True) if all(lo[k] <= x[k] <= hi[k] for k in range(3))
    )


@pytest.mark.parametrize("kind", ["mono", "rgbd"])
def test_map_json_with_limit_and_bbox(client: TestClient, fake: FakeResults, kind: str) -> None:
    sid = create(client, kind)
    lm = fake.sessions[sid].landmarks
    by_id = {int(i): (p, c) for i, p, c in zip(lm.ids, lm.p_w, lm.colour, strict=True)}
    full = MapResponse.model_validate(client.get(f"/v1/sessions/{sid}/map").json())
    assert (full.total, full.truncated) == (200, False)
    assert [pt.id for pt in full.points] == sorted(by_id)
    for pt in full.points:
        np.testing.assert_array_equal(pt.xyz, by_id[pt.id][0])
        # RGB-D colours are sampled from BGR images: served as RGB; other sensors have none
        assert pt.rgb == (by_id[pt.id][1][::-1].tolist() if kind == "rgbd" else None)
    lo, hi = [-1.0, -2.0, -5.0], [3.0, 2.5, 0.5]
    bbox = ",".join(map(str, lo + hi))
    want = inside_oracle(lm.ids, lm.p_w, lo, hi)
    boxed = MapResponse.model_validate(client.get(f"/v1/sessions/{sid}/map", params={"bbox": bbox}).json())
    assert [pt.id for pt in boxed.points] == want and boxed.total == len(want) and not boxed.truncated
    part = client.get(f"/v1/sessions/{sid}/map", params={"bbox": bbox, "limit": 5}).json()
    part = MapResponse.model_validate(part)
    assert [pt.id for pt in part.points] == want[:5] and part.total == len(want) and part.truncated


@pytest.mark.parametrize(
    "params",
    [
        {"bbox": "0,0,0,1,1"},  # 5 numbers
        {"bbox": "0,0,0,1,1,x"},
        {"bbox": "0,0,0,1,1,nan"},
        {"bbox": "0,0,2,1,1,1"},  # zmin above zmax
        {"limit": "0"},
        {"limit": "many"},
        {"format": "obj"},
        {"format": "ply", "limit": "10"},  # limit and bbox are for json only
        {"format": "colmap", "bbox": "0,0,0,1,1,1"},
    ],
)
def test_bad_map_queries_are_422(client: TestClient, params: dict[str, str]) -> None:
    sid = create(client)
    body = problem(client.get(f"/v1/sessions/{sid}/map", params=params), 422)
    assert body["errors"] and body["errors"][0]["loc"][0] == "query"


def read_ply_by_hand(data: bytes) -> tuple[list[str], NDArray[Any]]:
    """Header lines and the vertex records of a binary little-endian PLY (Turk 1994), without io.ply."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    kinds = {"double": "<f8", "float": "<f4", "uchar": "u1"}
    props = [(line.split()[2], kinds[line.split()[1]]) for line in header if line.startswith("property")]
    count = int(next(line for line in header if line.startswith("element vertex")).split()[2])
    return header, np.frombuffer(data[end:], dtype=np.dtype(props), count=count)


@pytest.mark.parametrize("kind", ["mono", "rgbd"])
def test_map_ply(client: TestClient, fake: FakeResults, kind: str) -> None:
    sid = create(client, kind)
    lm = fake.sessions[sid].landmarks
    r = client.get(f"/v1/sessions/{sid}/map?format=ply")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    assert r.headers["content-disposition"] == 'attachment; filename="map.ply"'
    header, v = read_ply_by_hand(r.content)
    assert header[1] == "format binary_little_endian 1.0"
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], axis=1), lm.p_w)
    if kind == "rgbd":
        np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], axis=1), lm.colour[:, ::-1])
    else:
        assert v.dtype.names == ("x", "y", "z")


def unzip_model(data: bytes, into: Path) -> pycolmap.Reconstruction:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        names = z.namelist()
        assert {"cameras.txt", "images.txt", "points3D.txt"} <= set(names), names
        assert all("/" not in n for n in names)  # the model is at the zip's root
        z.extractall(into)
    return pycolmap.Reconstruction(str(into))


@pytest.mark.parametrize("kind", ["mono", "rgbd"])
def test_map_colmap_zip_reads_in_pycolmap(
    client: TestClient, fake: FakeResults, kind: str, tmp_path: Path
) -> None:
    sid = create(client, kind)
    s = fake.sessions[sid]
    r = client.get(f"/v1/sessions/{sid}/map?format=colmap")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    assert client.get(f"/v1/sessions/{sid}/map?format=colmap").content == r.content  # reproducible bytes
    rec = unzip_model(r.content, tmp_path / "model")
    (cam,) = rec.cameras.values()
    assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (64, 48)
    np.testing.assert_allclose(cam.params, [50.0, 52.0, 32.0, 24.0])  # COLMAP's pixel centres are +0.5
    images = [rec.images[i] for i in sorted(rec.images)]
    names = [f"kf_{k:06d}_{t}.png" for k, t in zip(s.kmap.kf_ids, s.kmap.kf_t_ns, strict=True)]
    assert [im.name for im in images] == names and names[1] == f"kf_000009_{s.keyframes.t_ns[1]}.png"
    for im, T_w_c in zip(images, s.keyframes.poses, strict=True):
        M = np.asarray(im.cam_from_world().matrix())  # T_c_w, 3x4
        np.testing.assert_allclose(M[:, :3], T_w_c[:3, :3].T, atol=1e-9)
        np.testing.assert_allclose(-M[:, :3].T @ M[:, 3], T_w_c[:3, 3], atol=1e-9)
    assert len(rec.points3D) == 200
    xyz = np.array([rec.points3D[j].xyz for j in sorted(rec.points3D)])
    np.testing.assert_allclose(xyz, s.landmarks.p_w, atol=1e-12)
    # Tracks: every observation is in its point's track, and pycolmap's own projection of the point
    # (COLMAP's pixel convention, +0.5) lands on the stored 2-D point.
    lengths = np.array([rec.points3D[j].track.length() for j in sorted(rec.points3D)])
    assert lengths.sum() == s.kmap.obs_point.size > 40
    np.testing.assert_array_equal(lengths, np.bincount(s.kmap.obs_point, minlength=200))
    errors = []
    for j in rec.points3D:
        for el in rec.points3D[j].track.elements:
            im = rec.images[el.image_id]
            xy = cam.img_from_cam(im.cam_from_world() * rec.points3D[j].xyz)
            errors.append(np.linalg.norm(xy - im.points2D[el.point2D_idx].xy))
    assert len(errors) == lengths.sum() and max(errors) < 1e-6
    first = rec.images[sorted(rec.images)[0]]  # the COLMAP pixel centre: our (u, v) + 0.5
    k0 = s.kmap.obs_image == 0
    got = np.array([p.xy for p in first.points2D])
    np.testing.assert_allclose(got, s.kmap.obs_uv[k0] + 0.5, atol=1e-9)
    if kind == "rgbd":
        rgb = np.array([rec.points3D[j].color for j in sorted(rec.points3D)])
        np.testing.assert_array_equal(rgb, s.landmarks.colour[:, ::-1])


def test_a_camera_colmap_cannot_hold_is_409(client: TestClient) -> None:
    sid = create(client, "skewed")
    body = problem(client.get(f"/v1/sessions/{sid}/map?format=colmap"), 409)
    assert "skew" in body["detail"]
    assert client.get(f"/v1/sessions/{sid}/map?format=ply").status_code == 200


# --------------------------------------------------------------------------- ground truth, metrics
def transformed(traj: Trajectory, G: FloatArray, s: float = 1.0) -> Trajectory:
    """The trajectory seen in another world: p' = s R p + t, R' = R R_w_c (G = [R | t])."""
    T = traj.poses.copy()
    T[:, :3, :3] = G[:3, :3] @ T[:, :3, :3]
    T[:, :3, 3] = s * T[:, :3, 3] @ G[:3, :3].T + G[:3, 3]
    return Trajectory(traj.t_ns.copy(), T)


def rigid(rng: np.random.Generator) -> FloatArray:
    G = np.eye(4)
    G[:3, :3] = Rotation.random(rng=rng).as_matrix()
    G[:3, 3] = rng.normal(size=3)
    return G


def put_gt(
    c: TestClient, sid: str, body: bytes | str, content_type: str | None = "text/plain"
) -> httpx.Response:
    headers = {} if content_type is None else {"Content-Type": content_type}
    return c.put(f"/v1/sessions/{sid}/ground-truth", content=body, headers=headers)


def test_ground_truth_is_stored_durably_and_replaced(client: TestClient, fake: FakeResults) -> None:
    sid = create(client, "rgbd")
    gt = transformed(fake.sessions[sid].trajectory, rigid(np.random.default_rng(1)))
    text = format_tum(gt)
    r = put_gt(client, sid, text)
    assert r.status_code == 201, r.text
    ack = GroundTruthAck.model_validate(r.json())
    assert (ack.session_id, ack.poses, ack.t_first, ack.t_last) == (
        sid,
        40,
        gt.t_ns[0] / 1e9,
        gt.t_ns[-1] / 1e9,
    )
    stored = service(client).frames.data_dir.exports_dir(sid) / GROUND_TRUTH_FILE
    assert stored.read_text() == text
    shorter = "# a comment line\n" + "".join(text.splitlines(keepends=True)[1:11])
    r = put_gt(client, sid, shorter.encode(), None)  # no Content-Type (curl -T) is accepted
    assert r.status_code == 200 and r.json()["poses"] == 10
    assert stored.read_text() == shorter
    assert put_gt(client, sid, text, "application/octet-stream").status_code == 200


def test_metrics_against_closed_form_alignments(client: TestClient, fake: FakeResults) -> None:
    rng = np.random.default_rng(2)
    for kind, scale, align in [("rgbd", 1.0, "se3"), ("mono", 2.5, "sim3")]:
        sid = create(client, kind)
        est = fake.sessions[sid].trajectory
        G = rigid(rng)
        gt = transformed(est, G, scale)
        assert put_gt(client, sid, format_tum(gt)).status_code == 201
        r = client.get(f"/v1/sessions/{sid}/metrics")
        assert r.status_code == 200, r.text
        m = MetricsResponse.model_validate(r.json())
        # the estimate is the ground truth in another frame: the alignment recovers G (and the scale)
        assert m.alignment == align and m.association == "time"
        assert (m.matched, m.reference_poses, m.estimate_poses) == (40, 40, 40)
        np.testing.assert_allclose(m.rotation, G[:3, :3], atol=1e-9)
        np.testing.assert_allclose(m.translation, G[:3, 3], atol=1e-9)
        assert m.scale == pytest.approx(scale, rel=1e-9)
        assert m.ate.rmse < 1e-9 and m.ate.max < 1e-9 and m.rpe.trans.rmse < 1e-9 and m.rpe.pairs == 39
        # and it is eval.evaluate on the same data (the report `slam-service run` writes)
        oracle = evaluate(est, parse_tum(format_tum(gt), "gt"), align=align, max_dt_s=0.01).to_dict()
        oracle.pop("plot")
        assert r.json() == json.loads(json.dumps({**oracle, "session_id": sid}))


def test_metrics_queries(client: TestClient, fake: FakeResults) -> None:
    sid = create(client, "rgbd")
    est = fake.sessions[sid].trajectory
    noisy = Trajectory(est.t_ns, est.poses.copy())
    noisy.poses[:, :3, 3] += np.random.default_rng(3).normal(scale=0.01, size=(40, 3))
    assert put_gt(client, sid, format_tum(noisy)).status_code == 201
    gt = parse_tum(format_tum(noisy), "gt")
    for params, align, delta, unit in [
        ({"align": "none"}, "none", 1, "f"),
        ({"align": "sim3", "rpe_delta": "3"}, "sim3", 3, "f"),
        ({"rpe_delta": "0.2", "rpe_unit": "m"}, "se3", 0.2, "m"),
    ]:
        r = client.get(f"/v1/sessions/{sid}/metrics", params=params)
        assert r.status_code == 200, r.text
        report = evaluate(
            est,
            gt,
            align=align,  # type: ignore[arg-type]
            max_dt_s=0.01,
            rpe_delta=delta,
            rpe_unit=unit,  # type: ignore[arg-type]
        )
        oracle = report.to_dict()
        oracle.pop("plot")
        assert r.json() == json.loads(json.dumps({**oracle, "session_id": sid}))


def test_metrics_without_ground_truth_is_409(client: TestClient) -> None:
    sid = create(client)
    body = problem(client.get(f"/v1/sessions/{sid}/metrics"), 409)
    assert body["type"].endswith("/no-ground-truth") and "PUT a TUM file" in body["detail"]


def test_metrics_that_cannot_be_evaluated_are_409(client: TestClient, fake: FakeResults) -> None:
    sid = create(client, "rgbd")
    est = fake.sessions[sid].trajectory
    later = Trajectory(est.t_ns + 10**12, est.poses)  # no pose within 0.01 s of the estimate's
    assert put_gt(client, sid, format_tum(later)).status_code == 201
    body = problem(client.get(f"/v1/sessions/{sid}/metrics"), 409)
    assert body["type"].endswith("/nothing-to-evaluate")
    fake.sessions[sid].trajectory = Trajectory(np.zeros(0, np.int64), np.zeros((0, 4, 4)))
    assert "no tracked pose yet" in problem(client.get(f"/v1/sessions/{sid}/metrics"), 409)["detail"]


@pytest.mark.parametrize(
    "params, where",
    [
        ({"align": "affine"}, "align"),
        ({"rpe_delta": "0"}, "rpe_delta"),
        ({"rpe_delta": "1.5"}, "rpe_delta"),  # frames are whole
        ({"rpe_unit": "s"}, "rpe_unit"),
        ({"delta": "1"}, "delta"),
    ],
)
def test_bad_metrics_queries_are_422(client: TestClient, params: dict[str, str], where: str) -> None:
    sid = create(client)
    assert put_gt(client, sid, "1.0 0 0 0 0 0 0 1\n").status_code == 201
    body = problem(client.get(f"/v1/sessions/{sid}/metrics", params=params), 422)
    assert body["errors"][0]["loc"] == ["query", where]


GOOD = "# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    "body, line, words",
    [
        (GOOD + "1.1 0 0 0 0 0 1\n", 3, "expected 8 fields"),
        (GOOD + "1.1 0 0 zero 0 0 0 1\n", 3, "is not a number"),
        (GOOD + "1.1 0 0 0 0 0 0 1\n0.9 0 0 0 0 0 0 1\n", 4, "earlier than the previous one"),
        (GOOD + "1.1 0 0 0 0 0 0 2\n", 3, "quaternion"),
        (GOOD + "1.1 0 0 inf 0 0 0 1\n", 3, "not finite"),
        (GOOD.encode() + b"1.1 0 0 0 0 0 0 1\xff\n", 3, "not UTF-8"),
    ],
)
def test_malformed_ground_truth_is_422_naming_the_line(
    client: TestClient, body: str | bytes, line: int, words: str
) -> None:
    sid = create(client)
    p = problem(put_gt(client, sid, body), 422)
    assert p["detail"].startswith(f"ground-truth:{line}: ") and words in p["detail"], p["detail"]
    assert p["errors"] == [{"loc": ["body", f"line {line}"], "msg": p["detail"]}]
    assert not (service(client).frames.data_dir.exports_dir(sid) / GROUND_TRUTH_FILE).exists()


def test_an_empty_ground_truth_is_422_and_other_media_415(client: TestClient) -> None:
    sid = create(client)
    p = problem(put_gt(client, sid, "# nothing but a comment\n\n"), 422)
    assert "no poses" in p["detail"] and p["errors"][0]["loc"] == ["body"]
    problem(put_gt(client, sid, GOOD, "application/json"), 422)  # TUM text is not JSON
    problem(put_gt(client, sid, GOOD, "application/xml"), 415)
    problem(client.put(f"/v1/sessions/{sid}/ground-truth", data={"a": "b"}), 415)  # a form


def gt_json(traj: Trajectory) -> dict[str, Any]:
    """The JSON form of a ground truth, quaternions by scipy (an oracle independent of the service)."""
    q_xyzw = Rotation.from_matrix(traj.poses[:, :3, :3]).as_quat()
    return {
        "poses": [
            {"t": int(ns) / 1e9, "position": T[:3, 3].tolist(), "quaternion": [q[3], q[0], q[1], q[2]]}
            for ns, T, q in zip(traj.t_ns.tolist(), traj.poses, q_xyzw.tolist(), strict=True)
        ]
    }


def test_the_tum_operation_takes_tum_text_only(client: TestClient, fake: FakeResults) -> None:
    sid = create(client, "rgbd")
    gt = transformed(fake.sessions[sid].trajectory, rigid(np.random.default_rng(6)))
    r = client.put(f"/v1/sessions/{sid}/ground-truth/tum", content=format_tum(gt))  # no Content-Type
    assert r.status_code == 201 and r.json()["poses"] == 40
    ok = client.put(
        f"/v1/sessions/{sid}/ground-truth/tum", content=format_tum(gt), headers={"Content-Type": "text/plain"}
    )
    assert ok.status_code == 200
    problem(client.put(f"/v1/sessions/{sid}/ground-truth/tum", json=gt_json(gt)), 415)
    bad = client.put(f"/v1/sessions/{sid}/ground-truth/tum", content="0 0 0 0 0 0 0 1\n1 0 0\n")
    p = problem(bad, 422)
    assert p["errors"][0]["loc"] == ["body", "line 2"]


def test_a_json_ground_truth_gives_the_metrics_of_its_tum_text(client: TestClient, fake: FakeResults) -> None:
    sid = create(client, "rgbd")
    gt = transformed(fake.sessions[sid].trajectory, rigid(np.random.default_rng(5)))
    assert put_gt(client, sid, format_tum(gt)).status_code == 201
    from_tum = client.get(f"/v1/sessions/{sid}/metrics").json()
    r = client.put(f"/v1/sessions/{sid}/ground-truth", json=gt_json(gt))
    assert r.status_code == 200, r.text  # replaces the TUM one
    ack = GroundTruthAck.model_validate(r.json())
    assert (ack.poses, ack.t_first, ack.t_last) == (40, gt.t_ns[0] / 1e9, gt.t_ns[-1] / 1e9)
    stored = parse_tum(
        (service(client).frames.data_dir.exports_dir(sid) / GROUND_TRUTH_FILE).read_text(), "gt"
    )
    np.testing.assert_array_equal(stored.t_ns, gt.t_ns)
    np.testing.assert_allclose(stored.poses, gt.poses, atol=1e-12)
    from_json = client.get(f"/v1/sessions/{sid}/metrics").json()
    assert from_json.keys() == from_tum.keys()
    np.testing.assert_allclose(from_json["ate"]["rmse"], from_tum["ate"]["rmse"], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(from_json["rotation"], from_tum["rotation"], atol=1e-9)


@pytest.mark.parametrize(
    ("edit", "loc", "needle"),
    [
        (lambda d: d["poses"][2].update(t=0.0), ["body", "poses", 2], "must not decrease"),
        (
            lambda d: d["poses"][1].update(quaternion=[2.0, 0, 0, 0]),
            ["body", "poses", 1],
            "quaternion norm 2",
        ),
        (lambda d: d["poses"][0].update(extra=1), ["body", "poses", 0, "extra"], "Extra inputs"),
        (lambda d: d["poses"][0].update(position=[0, 0]), ["body", "poses", 0, "position"], "at least 3"),
        (lambda d: d.update(poses=[]), ["body", "poses"], "at least 1"),
    ],
)
def test_json_ground_truth_errors_name_the_pose(
    client: TestClient, fake: FakeResults, edit: Any, loc: list[Any], needle: str
) -> None:
    sid = create(client, "rgbd")
    doc = gt_json(fake.sessions[sid].trajectory)
    edit(doc)
    p = problem(client.put(f"/v1/sessions/{sid}/ground-truth", json=doc), 422)
    assert p["errors"][0]["loc"] == loc and needle in p["errors"][0]["msg"], p
    assert not (service(client).frames.data_dir.exports_dir(sid) / GROUND_TRUTH_FILE).exists()


# --------------------------------------------------------------------------- every route, 404 / 503
def routes(sid: str) -> list[tuple[str, str, dict[str, Any]]]:
    return [
        ("GET", f"/v1/sessions/{sid}/pose", {}),
        ("GET", f"/v1/sessions/{sid}/trajectory?format=tum", {}),
        ("GET", f"/v1/sessions/{sid}/map?format=colmap", {}),
        *(("GET", f"/v1/sessions/{sid}/trajectory/{f}", {}) for f in ("tum", "kitti", "euroc")),
        *(("GET", f"/v1/sessions/{sid}/map/{f}", {}) for f in ("ply", "colmap")),
        ("GET", f"/v1/sessions/{sid}/events", {}),
        ("GET", f"/v1/sessions/{sid}/metrics", {}),
        (
            "PUT",
            f"/v1/sessions/{sid}/ground-truth",
            {"content": GOOD, "headers": {"Content-Type": "text/plain"}},
        ),
        ("PUT", f"/v1/sessions/{sid}/ground-truth/tum", {"content": GOOD}),
    ]


def test_unknown_sessions_are_404_everywhere(client: TestClient) -> None:
    for method, url, kw in routes("no-such-session"):
        assert "not found" in problem(client.request(method, url, **kw), 404)["detail"]
    for method, url, kw in routes("bad%20id"):
        problem(client.request(method, url, **kw), 422)  # not an id at all


def test_another_keys_session_is_404_everywhere(client: TestClient, fake: FakeResults) -> None:
    ring = service(client).keyring
    alice, bob = ring.create("alice"), ring.create("bob")
    a, b = {"X-API-Key": alice.plaintext}, {"X-API-Key": bob.plaintext}
    sid = create(client, "rgbd", b)
    assert put_gt(client, sid, GOOD).status_code == 401  # no key any more
    for method, url, kw in routes(sid):
        headers = {**kw.get("headers", {}), **a}
        problem(client.request(method, url, **{**kw, "headers": headers}), 404)
    assert not (service(client).frames.data_dir.exports_dir(sid) / GROUND_TRUTH_FILE).exists()
    assert fake.opened == []  # alice's requests never reached the engine
    assert client.get(f"/v1/sessions/{sid}/pose", headers=b).status_code == 200


def test_without_a_session_engine_results_are_503(tmp_path: Path) -> None:
    with TestClient(make_app(tmp_path, None)) as c:
        sid = create(c)
        for method, url, kw in routes(sid)[:4]:
            assert "no session engine" in problem(c.request(method, url, **kw), 503)["detail"]
        assert put_gt(c, sid, GOOD).status_code == 201  # the ground truth needs no engine
    c2 = TestClient(make_app(tmp_path, FakeResults()))  # not started: no lifespan
    problem(c2.get(f"/v1/sessions/{sid}/pose"), 503)


def test_a_session_being_restored_is_503_with_retry_after(client: TestClient, fake: FakeResults) -> None:
    sid = create(client, "rgbd")
    assert put_gt(client, sid, format_tum(fake.sessions[sid].trajectory)).status_code == 201
    fake.sessions[sid].restoring = True
    for path in ("trajectory", "map?format=ply", "metrics"):
        r = client.get(f"/v1/sessions/{sid}/{path}")
        assert "being restored" in problem(r, 503)["detail"] and r.headers["retry-after"] == "2"
    assert client.get(f"/v1/sessions/{sid}/pose").status_code == 200  # the snapshot's estimate
    fake.sessions[sid].restoring = False
    assert client.get(f"/v1/sessions/{sid}/trajectory").status_code == 200


@pytest.mark.parametrize(
    "error, status, words",
    [
        (CapacityError("session x cannot open: 2 live sessions (the cap)"), 503, "the cap"),
        (SessionFailedError("session x: its worker died 4 times"), 409, "died 4 times"),
        (EngineError("worker 77 did not answer within 60 s"), 503, "its engine did not answer"),
    ],
)
def test_the_managers_errors_become_problems(
    client: TestClient, fake: FakeResults, error: Exception, status: int, words: str
) -> None:
    sid = create(client)
    fake.error = error
    for method, url, kw in routes(sid)[:4]:
        assert words in problem(client.request(method, url, **kw), status)["detail"]


def test_importing_the_routes_loads_no_gtsam_opencv_pycolmap_or_matplotlib() -> None:
    """DESIGN.md, "Process model": matplotlib loads on the first metrics request; the COLMAP writer
    (io.colmap_model through io.colmap_files) never loads pycolmap, whose glog handler would take SIGTERM
    from uvicorn; neither the API nor they ever load gtsam or OpenCV."""
    code = (
        "import sys\n"
        "import api.routes_results, api.export_openapi\n"
        "heavy = ('gtsam', 'cv2', 'pycolmap', 'matplotlib')\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
        "import slam_service.io.colmap_model, slam_service.eval\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    repo = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "['matplotlib']"]


def test_a_ground_truth_over_the_body_limit_is_413(tmp_path: Path, fake: FakeResults) -> None:
    app = build_service_app(
        Settings(data_dir=tmp_path / "data", max_body_bytes=1024),
        routers=(results_router,),
        hooks_factory=lambda _state: fake,
    )
    with TestClient(app) as c:
        sid = create(c)
        body = GOOD + "".join(f"{2 + i}.0 0 0 0 0 0 0 1\n" for i in range(100))
        problem(put_gt(c, sid, body), 413)
        assert put_gt(c, sid, GOOD).status_code == 201


# ------------------------------------------------------------------------------------- end to end
SEVEN_SCENES = {
    "sensor": "rgbd",
    "cameras": [
        {
            "model": "pinhole",
            "width": 640,
            "height": 480,
            "intrinsics": {"fu": 585.0, "fv": 585.0, "cu": 320.0, "cv": 240.0},
            "distortion": {"model": "radtan", "coefficients": [0.0, 0.0, 0.0, 0.0, 0.0]},
        }
    ],
    "depth": {"scale": 1000.0, "invalid": [0, 65535]},
}


def listed(path: Path, n: int) -> list[tuple[str, str]]:
    rows = [
        line.split() for line in path.read_text().splitlines() if line.strip() and not line.startswith("#")
    ]
    return [(t, name) for t, name in rows[:n]]


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_end_to_end_workers_uvicorn_and_a_real_sequence(tmp_path: Path, shared_data: Path) -> None:
    """25 frames of 7-Scenes over HTTP into a worker; the results equal `slam-service run`'s."""
    from slam_service.pipeline.run import run_sequence
    from slam_service.service.sessions import SessionManager

    n = 25
    seq = shared_data / "tum_7scenes_a"
    app = build_service_app(
        Settings(data_dir=tmp_path / "data"),
        routers=(results_router,),
        hooks_factory=lambda state: SessionManager(state.frames, max_live=1),
    )
    configure_event_streams(app, EventStreamOptions(poll_s=0.01, keepalive_s=0.5, check_s=0.1))
    with ThreadedServer(app) as srv, httpx.Client(base_url=srv.url, timeout=120) as c:
        manager = app.state.service.hooks
        assert isinstance(manager, SessionManager)
        sid = c.post("/v1/sessions", json=SEVEN_SCENES).json()["id"]
        live = Reader(f"{srv.url}/v1/sessions/{sid}/events")
        live.start()
        for i, ((t, rgb), (_, depth)) in enumerate(
            zip(listed(seq / "rgb.txt", n), listed(seq / "depth.txt", n), strict=True)
        ):
            files = {
                "image": ("rgb", (seq / rgb).read_bytes()),
                "depth": ("depth", (seq / depth).read_bytes()),
            }
            assert (
                c.put(f"/v1/sessions/{sid}/frames/{i}", files=files, data={"timestamp": t}).status_code == 202
            )
        status = manager.wait_processed(sid, n - 1, timeout=120)
        assert (status.frames_processed, status.frames_failed) == (n, 0)

        # the same frames offline, as `slam-service run` does
        report = run_sequence(seq, "rgbd", tmp_path / "run", max_frames=n)
        run = tmp_path / "run"
        tum = c.get(f"/v1/sessions/{sid}/trajectory?format=tum")
        assert tum.headers["content-type"].startswith("text/plain")
        assert tum.text == (run / "trajectory.tum").read_text()
        assert (
            c.get(f"/v1/sessions/{sid}/trajectory?format=tum&keyframes=true").text
            == (run / "keyframes.tum").read_text()
        )
        traj = TrajectoryResponse.model_validate(c.get(f"/v1/sessions/{sid}/trajectory").json())
        assert len(traj.poses) == report["frames_tracked"]
        pose = Pose.model_validate(c.get(f"/v1/sessions/{sid}/pose").json())
        assert pose.seq == n - 1 and pose.tracking in ("ok", "weak")
        assert pose.covariance is not None  # validated by the schema (symmetric, PSD: api.schemas)

        # the map: json, ply and colmap agree with the engine's landmarks and the offline map
        lm = manager.landmarks(sid)
        order = np.argsort(lm.ids)
        m = MapResponse.model_validate(c.get(f"/v1/sessions/{sid}/map").json())
        assert m.total == report["landmarks"] == len(lm.ids) > 0
        np.testing.assert_array_equal([p.xyz for p in m.points], lm.p_w[order])
        assert [p.rgb for p in m.points] == lm.colour[order][:, ::-1].tolist()
        _, v = read_ply_by_hand(c.get(f"/v1/sessions/{sid}/map?format=ply").content)
        _, offline = read_ply_by_hand((run / "map.ply").read_bytes())
        for axis in "xyz":
            np.testing.assert_array_equal(v[axis], offline[axis])
        rec = unzip_model(c.get(f"/v1/sessions/{sid}/map?format=colmap").content, tmp_path / "model")
        kfs = parse_tum((run / "keyframes.tum").read_text(), "keyframes")
        assert len(rec.images) == len(kfs) and len(rec.points3D) == len(lm.ids)
        for k, T_w_c in enumerate(kfs.poses):
            M = np.asarray(rec.images[k + 1].cam_from_world().matrix())
            np.testing.assert_allclose(-M[:, :3].T @ M[:, 3], T_w_c[:3, 3], atol=1e-6)

        # events: every frame's pose, in id order; a resume gives exactly the later ones
        last = status.last_event_id
        live.wait_for(lambda ms: bool(events_of(ms)) and events_of(ms)[-1]["id"] == last)
        got = events_of(live.messages)
        ids = [e["id"] for e in got]
        assert ids == sorted(set(ids))
        poses = [e for e in got if e["type"] == "pose"]
        assert [e["seq"] for e in poses] == list(range(n))
        assert pose.T_w_c is not None
        np.testing.assert_allclose(poses[-1]["T_w_c"], pose.T_w_c)
        assert sum(e["type"] == "keyframe" for e in got) == len(kfs)
        middle = ids[len(ids) // 2]
        resumed = Reader(f"{srv.url}/v1/sessions/{sid}/events", {"Last-Event-ID": str(middle)})
        resumed.start()
        resumed.wait_for(lambda ms: bool(events_of(ms)) and events_of(ms)[-1]["id"] == last)
        assert events_of(resumed.messages) == [e for e in got if e["id"] > middle]

        # ground truth and metrics: what evaluate (and the offline report) say on the same data
        gt_text = (seq / "groundtruth.txt").read_bytes()
        r = c.put(f"/v1/sessions/{sid}/ground-truth", content=gt_text, headers={"Content-Type": "text/plain"})
        assert r.status_code == 201 and r.json()["poses"] == len(parse_tum(gt_text.decode(), "gt"))
        metrics = c.get(f"/v1/sessions/{sid}/metrics").json()
        MetricsResponse.model_validate(metrics)
        oracle = evaluate(manager.trajectory(sid), parse_tum(gt_text.decode(), "gt"), align="se3").to_dict()
        offline_eval = report["evaluation"]
        for d in (oracle, offline_eval):
            d.pop("plot")
            assert metrics == json.loads(json.dumps({**d, "session_id": sid}))
        assert metrics["ate"]["rmse"] < 0.1

        # deleting the session ends the open streams with a session event
        assert c.delete(f"/v1/sessions/{sid}").status_code == 204
        for reader in (live, resumed):
            reader.join(30)
            assert reader.ended == "clean"
            assert events_of(reader.messages)[-1] == {
                "id": last + 1, "type": "session", "state": "closed", "detail": "the session was deleted",
            }  # fmt: skip


# ------------------------------------------------------------------------------------------- stages
def _stage(traj: Trajectory) -> StageResults:
    n0 = np.zeros(0, np.int64)
    points = MapPoints(
        np.arange(2, dtype=np.int64), np.array([[0.0, 0.0, 1.0], [1.0, 2.0, 3.0]]), np.zeros((2, 3), np.uint8)
    )
    kmap = KeyframeMap(
        CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5),
        n0,
        n0,
        np.zeros((0, 4, 4)),
        points,
        n0,
        n0,
        np.zeros((0, 2)),
    )
    return StageResults(traj, Trajectory(traj.t_ns[:1], traj.poses[:1]), kmap)


def test_stages_while_and_after_a_finish(client: TestClient, fake: FakeResults) -> None:
    """A finish operation with no runner stays pending (the service's own is tested in test_routes_finish.py):
    the online results are a 503 meanwhile (the worker is busy adjusting), the final a 409 naming the
    operation; once the stages are stored, they are served from the files, final by default."""
    sid = create(client, "rgbd")
    state = service(client)
    op, _ = request_finish(state.store, sid, owner=None)
    for path in ("trajectory", "trajectory?stage=online", "map/ply", "metrics"):
        r = client.get(f"/v1/sessions/{sid}/{path}")
        if path == "metrics":
            assert problem(r, 409)["type"].endswith("/no-ground-truth")  # no ground truth: checked first
            continue
        assert "being finished" in problem(r, 503)["detail"] and r.headers["retry-after"] == "2", path
    r = client.get(f"/v1/sessions/{sid}/trajectory", params={"stage": "final"})
    assert op.id in problem(r, 409)["detail"] and r.json()["type"].endswith("/not-finished")
    online = fake.sessions[sid].trajectory
    final = Trajectory(online.t_ns, online.poses.copy())
    final.poses[:, :3, 3] += 0.25
    write_stages(
        state.frames.data_dir.exports_dir(sid),
        FinishResult(_stage(online), _stage(final), len(online), 1, None, "one keyframe"),
    )
    state.store.finish_operation(op.id, "succeeded", response={"session_id": sid})
    fake.sessions[sid].trajectory = Trajectory(online.t_ns[:0], online.poses[:0])  # the engine is not asked
    tum = client.get(f"/v1/sessions/{sid}/trajectory/tum")
    assert tum.text == format_tum(final, f"trajectory of {sid}")
    assert client.get(f"/v1/sessions/{sid}/trajectory/tum?stage=online").text == format_tum(
        online, f"trajectory of {sid}"
    )
    kfs = client.get(f"/v1/sessions/{sid}/trajectory", params={"keyframes": "true", "stage": "online"}).json()
    assert [p["t_ns"] for p in kfs["poses"]] == online.t_ns[:1].tolist()
    doc = client.get(f"/v1/sessions/{sid}/map").json()
    assert doc["total"] == 2 and doc["points"][1]["xyz"] == [1.0, 2.0, 3.0]
    r = client.get(f"/v1/sessions/{sid}/trajectory", params={"covariance": "true"})
    assert "stage=online" in problem(r, 422)["detail"]
