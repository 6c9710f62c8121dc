"""A client generated from the checked-in api/openapi.json drives a real service: openapi-python-client
(offline, with api/openapi-client.yaml) writes a package into a temporary directory, the test imports it and
runs the bundled sample (data/sample, RGB-D) through uvicorn and a worker process: a session, its frames
and IMU CSV, the trajectory in every format, the map in every format, the ground truth as JSON and as TUM
text, and the metrics.

The oracles are independent of the generated code: ``io.trajectory_io``'s readers for the text formats,
pycolmap for the COLMAP zip, numpy for the PLY header, ``slam_service.eval.evaluate`` for the metrics of
the JSON trajectory. The test fails when the schema regresses: an operation id, a body or a media type
the generator cannot use (every generator warning fails it)."""

from __future__ import annotations

import importlib
import io
import os
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import numpy as np
import pycolmap
import pytest
import yaml
from scipy.spatial.transform import Rotation

from api.routers import SERVICE_ROUTERS
from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.eval import evaluate
from slam_service.io.trajectory_io import parse_euroc_csv, parse_kitti, parse_tum
from slam_service.messages import Trajectory
from slam_service.service.server import ThreadedServer
from slam_service.service.session_errors import CapacityError
from slam_service.service.sessions import SessionManager

REPO = Path(__file__).resolve().parents[2]
SCHEMA = REPO / "api" / "openapi.json"
CONFIG = REPO / "api" / "openapi-client.yaml"
SAMPLE = REPO / "data" / "sample"
PACKAGE = "slam_service_client"
#: Operations the test uses, by tag module: a renamed or skipped operation fails here, not deep inside.
OPERATIONS = {
    "sessions": ("create_session", "get_session", "list_sessions", "delete_session", "finish_session"),
    "frames": ("put_frame",),
    "samples": ("post_imu", "post_imu_csv", "post_odometry", "post_gps"),
    "results": (
        "get_pose",
        "get_trajectory",
        "get_trajectory_tum",
        "get_trajectory_kitti",
        "get_trajectory_euroc",
        "get_map",
        "get_map_ply",
        "get_map_colmap",
        "put_ground_truth",
        "put_ground_truth_tum",
        "get_metrics",
        "get_events",
    ),
    "uploads": ("create_upload", "get_operation", "cancel_operation"),
    "maps": ("list_maps", "get_saved_map", "download_map"),
    "health": ("healthz", "readyz", "prometheus_metrics"),
}


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """The generated package, imported from a temporary directory (removed from sys.modules after)."""
    out = tmp_path_factory.mktemp("generated") / "client"
    tool = Path(sys.executable).with_name("openapi-python-client")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    done = subprocess.run(
        [str(tool), "generate", "--path", str(SCHEMA), "--config", str(CONFIG), "--output-path", str(out)],
        capture_output=True,
        text=True,
        env=env,  # its post hooks run the venv's ruff; nothing is fetched
        timeout=300,
    )
    log = done.stdout + done.stderr
    assert done.returncode == 0, log
    assert "warning" not in log.lower(), f"the generator skipped part of the schema:\n{log}"
    sys.path.insert(0, str(out))
    try:
        yield importlib.import_module(PACKAGE)
    finally:
        sys.path.remove(str(out))
        for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[name]


def op(pkg: ModuleType, tag: str, name: str) -> Any:
    return importlib.import_module(f"{pkg.__name__}.api.{tag}.{name}")


def model(pkg: ModuleType, name: str) -> Any:
    return getattr(importlib.import_module(f"{pkg.__name__}.models"), name)


def test_every_operation_has_its_short_name(generated: ModuleType) -> None:
    api_dir = Path(generated.__file__).parent / "api"
    found = {
        d.name: sorted(p.stem for p in d.glob("*.py") if p.stem != "__init__") for d in api_dir.iterdir()
    }
    found = {k: v for k, v in found.items() if v}
    assert {k: sorted(v) for k, v in OPERATIONS.items()} == found


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    def manager(state: ServiceState) -> SessionManager:
        m = SessionManager(state.frames, max_live=1)
        m.start()
        return m

    app = build_service_app(
        Settings(data_dir=tmp_path_factory.mktemp("service") / "data"),
        routers=SERVICE_ROUTERS,
        hooks_factory=manager,
        status_for={CapacityError: 503},
    )
    with ThreadedServer(app) as s:
        yield s


def sample_setup() -> dict[str, Any]:
    """The session setup of data/sample from its camera.yaml."""
    cam = yaml.safe_load((SAMPLE / "camera.yaml").read_text())
    d = cam["distortion"]
    return {
        "sensor": "rgbd",
        "name": "generated client",
        "cameras": [
            {
                "model": "pinhole",
                "width": cam["width"],
                "height": cam["height"],
                "intrinsics": {k: cam[k] for k in ("fu", "fv", "cu", "cv", "skew")},
                "distortion": {
                    "model": "radtan",
                    "coefficients": [d[k] for k in ("k1", "k2", "p1", "p2", "k3")],
                },
            }
        ],
        "depth": {"scale": cam["depth_scale"], "invalid": cam["depth_invalid"]},
    }


def listed(name: str) -> list[tuple[str, str]]:
    rows = [
        line.split() for line in (SAMPLE / name).read_text().splitlines() if line and not line.startswith("#")
    ]
    return [(t, f) for t, f in rows]


def text_of(file: Any) -> str:
    data: bytes = file.payload.read()
    return data.decode("utf-8")


def positions(doc: Any) -> tuple[list[int], np.ndarray]:
    return [p.t_ns for p in doc.poses], np.array([p.position for p in doc.poses])


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_generated_client_runs_the_sample(
    generated: ModuleType, server: ThreadedServer, tmp_path: Path
) -> None:
    from slam_service_client.types import File  # type: ignore[import-not-found]

    client = generated.Client(
        base_url=server.url, raise_on_unexpected_status=True, timeout=httpx.Timeout(120.0)
    )
    SessionCreate, PutFrameBody, GroundTruth = (
        model(generated, n) for n in ("SessionCreate", "PutFrameBody", "GroundTruth")
    )
    session = op(generated, "sessions", "create_session").sync(
        client=client, body=SessionCreate.from_dict(sample_setup())
    )
    sid = session.id
    assert session.state == "open" and session.setup.sensor == "rgbd"

    frames = list(zip(listed("rgb.txt"), listed("depth.txt"), strict=True))
    put_frame = op(generated, "frames", "put_frame")
    for seq, ((t, rgb), (_, depth)) in enumerate(frames):
        body = PutFrameBody(
            image=File(
                payload=io.BytesIO((SAMPLE / rgb).read_bytes()), file_name="rgb.jpg", mime_type="image/jpeg"
            ),
            depth=File(
                payload=io.BytesIO((SAMPLE / depth).read_bytes()), file_name="d.png", mime_type="image/png"
            ),
            timestamp=t,
        )
        ack = put_frame.sync(sid, seq, client=client, body=body)
        assert ack.seq == seq and not ack.duplicate
    imu = op(generated, "samples", "post_imu_csv").sync(
        sid, client=client, body=File(payload=io.BytesIO((SAMPLE / "imu.csv").read_bytes()))
    )
    assert imu.appended == sum(
        1 for line in (SAMPLE / "imu.csv").read_text().splitlines() if line[:1].isdigit()
    )

    get_pose = op(generated, "results", "get_pose")
    deadline = time.monotonic() + 300
    while (pose := get_pose.sync(sid, client=client)).seq != len(frames) - 1:
        assert time.monotonic() < deadline, f"the worker stopped at {pose.seq}"
        time.sleep(0.2)
    assert pose.tracking in ("ok", "weak")

    # the trajectory: JSON, and the three text formats read back by io.trajectory_io
    doc = op(generated, "results", "get_trajectory").sync(sid, client=client)
    t_ns, p = positions(doc)
    assert len(t_ns) >= len(frames) - 2 and doc.keyframes is False
    tum = parse_tum(text_of(op(generated, "results", "get_trajectory_tum").sync(sid, client=client)), "tum")
    euroc = parse_euroc_csv(
        text_of(op(generated, "results", "get_trajectory_euroc").sync(sid, client=client)), "e"
    )
    kitti_text = text_of(op(generated, "results", "get_trajectory_kitti").sync(sid, client=client))
    kitti = parse_kitti(kitti_text, "kitti", times_ns=np.asarray(t_ns, dtype=np.int64))
    for traj in (tum, euroc, kitti):
        assert traj.t_ns.tolist() == t_ns
        np.testing.assert_array_equal(traj.poses[:, :3, 3], p)
    kf = op(generated, "results", "get_trajectory_tum").sync(sid, client=client, keyframes=True)
    n_keyframes = len(parse_tum(text_of(kf), "kf"))
    assert 2 <= n_keyframes < len(t_ns)

    # the map: JSON, PLY (its header), COLMAP (pycolmap reads the zip)
    landmarks = op(generated, "results", "get_map").sync(sid, client=client)
    assert landmarks.total > 50 and not landmarks.truncated and landmarks.points[0].rgb is not None
    ply = op(generated, "results", "get_map_ply").sync(sid, client=client).payload.read()
    assert ply.startswith(b"ply\n") and f"element vertex {landmarks.total}\n".encode() in ply
    colmap = op(generated, "results", "get_map_colmap").sync(sid, client=client).payload.read()
    with zipfile.ZipFile(io.BytesIO(colmap)) as z:
        z.extractall(tmp_path / "colmap")
    rec = pycolmap.Reconstruction(str(tmp_path / "colmap"))
    assert rec.num_points3D() == landmarks.total and rec.num_images() == n_keyframes

    # the ground truth as JSON, then the metrics against slam_service.eval on the JSON trajectory
    gt = parse_tum((SAMPLE / "groundtruth.txt").read_text(), "groundtruth.txt")
    tum_text = (SAMPLE / "groundtruth.txt").read_text()
    put_gt = op(generated, "results", "put_ground_truth")
    q = Rotation.from_matrix(gt.poses[:, :3, :3]).as_quat()  # x y z w
    body = GroundTruth.from_dict(
        {
            "poses": [
                {
                    "t": int(ns) / 1e9,
                    "position": T[:3, 3].tolist(),
                    "quaternion": [qq[3], qq[0], qq[1], qq[2]],
                }
                for ns, T, qq in zip(gt.t_ns.tolist(), gt.poses, q.tolist(), strict=True)
            ]
        }
    )
    ack = put_gt.sync(sid, client=client, body=body)
    assert ack.poses == len(gt) and ack.session_id == sid
    metrics = op(generated, "results", "get_metrics").sync(sid, client=client)
    est = Trajectory(np.asarray(t_ns, dtype=np.int64), tum.poses)
    ref = evaluate(est, gt, align="se3", max_dt_s=0.01).to_dict()
    assert metrics.matched == ref["matched"] > 0 and metrics.alignment == "se3"
    np.testing.assert_allclose(metrics.ate.rmse, ref["ate"]["rmse"], rtol=1e-6, atol=1e-9)
    assert metrics.ate.rmse < 0.1  # the simulated sample tracks to centimetres
    # the same ground truth as TUM text replaces it, with the same metrics
    put_tum = op(generated, "results", "put_ground_truth_tum")
    again = put_tum.sync(sid, client=client, body=File(payload=io.BytesIO(tum_text.encode())))
    assert again.poses == len(gt)
    m2 = op(generated, "results", "get_metrics").sync(sid, client=client)
    np.testing.assert_allclose(m2.ate.rmse, metrics.ate.rmse, rtol=1e-6)

    op(generated, "sessions", "delete_session").sync(sid, client=client)
