"""Wheel odometry and GPS in a live session, end to end: uvicorn on a loopback port, the session manager's
worker processes, httpx. The oracle is ``slam-service run --sensor mono --odometry --gps``
(``pipeline.run.run_sequence``) on the same simulated ground robot (TUM layout, forward mono camera),
whose GPS alignment happens within the sequence, so that odometry and GPS change the estimate.

- a mono session whose setup asks for both (``aiding``) gives the offline run's trajectory byte for byte,
  and each batch's acknowledgement says its samples are used;
- the same setup without ``aiding`` stores the samples, says they are unused, and gives the visual run;
- an upload of the sequence's archive with ``odometry`` and ``gps`` fuses them: the offline run again;
- GPS with a mono camera and no odometry is refused at creation (a map without scale cannot be aligned).
"""

from __future__ import annotations

import tarfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from slam_service.client import SlamClient
from slam_service.demo import simulate_ground_robot
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import run_sequence
from slam_service.service.server import ThreadedServer
from slam_service.service.upload_input import session_setup
from tests.support.live_service import live_service, manager_of, upload_folder

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


@dataclass(frozen=True)
class Ground:
    folder: Path
    aided: Path  # the offline run with --odometry --gps
    visual: Path  # the offline mono run
    setup: dict[str, Any]
    odometry: list[dict[str, Any]]  # the samples as the API takes them
    gps: list[dict[str, Any]]
    frames: list[tuple[int, bytes]]


def seconds(t_ns: int) -> str:
    return f"{t_ns // 10**9}.{t_ns % 10**9:09d}"  # exact: the routes parse decimal seconds to ns


@pytest.fixture(scope="module")
def ground(tmp_path_factory: pytest.TempPathFactory) -> Ground:
    root = tmp_path_factory.mktemp("ground")
    folder = simulate_ground_robot(root / "seq", 14.0, seed=5)  # as tests/pipeline/test_run_aiding.py
    report = run_sequence(folder, "mono", root / "aided", odometry=True, gps=True)
    assert report["aiding"]["gps"]["aligned"] and report["aiding"]["odometry"]["intervals_used"] > 0
    run_sequence(folder, "mono", root / "visual")
    assert (root / "aided/trajectory.tum").read_text() != (root / "visual/trajectory.tum").read_text()
    with open_sequence(folder) as seq:
        setup = session_setup(seq, "mono")
        odo, gps = seq.odometry(), seq.gps()
        frames = [(f.t_ns, f.image.load()) for f in seq.frame_list]
    odometry = [{"t": float(seconds(s.t_ns)), "v": s.v, "omega": s.omega} for s in odo]
    fixes = [{"t": float(seconds(s.t_ns)), "p_w": list(map(float, s.p_w)), "sigma": s.sigma} for s in gps]
    return Ground(folder, root / "aided", root / "visual", setup, odometry, fixes, frames)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    with live_service(tmp_path_factory.mktemp("service") / "data") as s:
        yield s


def run_session(server: ThreadedServer, ground: Ground, setup: dict[str, Any], used: bool) -> str:
    """Post every odometry sample and GPS fix, then PUT the frames; the session's TUM trajectory."""
    m = manager_of(server)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        r = http.post("/v1/sessions", json=setup)
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        for stream, samples in (("odometry", ground.odometry), ("gps", ground.gps)):
            for i in range(0, len(samples), 500):
                r = http.post(f"/v1/sessions/{sid}/{stream}", json=samples[i : i + 500])
                assert r.status_code == 202, r.text
                assert r.json()["used"] is used, r.json()
        for k, (t, image) in enumerate(ground.frames):
            r = http.put(
                f"/v1/sessions/{sid}/frames/{k}",
                files={"image": ("f.png", image, "image/png")},
                data={"timestamp": seconds(t)},
            )
            assert r.status_code == 202, r.text
        status = m.wait_processed(sid, len(ground.frames) - 1, timeout=900)
        assert status.frames_failed == 0
        tum = http.get(f"/v1/sessions/{sid}/trajectory?format=tum").text
        # the live estimate is in the trajectory's frame (with GPS the fixes'): its last line's position
        pose = http.get(f"/v1/sessions/{sid}/pose").json()
        last = [float(x) for x in tum.splitlines()[-1].split()]
        assert np.allclose(np.asarray(pose["T_w_c"])[:3, 3], last[1:4], atol=1e-6)
        return tum


def test_a_live_session_with_odometry_and_gps_is_the_offline_run(
    ground: Ground, server: ThreadedServer
) -> None:
    setup = {**ground.setup, "aiding": {"odometry": True, "gps": True}}
    assert run_session(server, ground, setup, used=True) == (ground.aided / "trajectory.tum").read_text()


def test_without_aiding_the_samples_are_stored_unused(ground: Ground, server: ThreadedServer) -> None:
    assert (
        run_session(server, ground, ground.setup, used=False)
        == (ground.visual / "trajectory.tum").read_text()
    )


def test_gps_on_a_mono_camera_without_odometry_is_refused(ground: Ground, server: ThreadedServer) -> None:
    setup = {**ground.setup, "aiding": {"gps": True}}
    with httpx.Client(base_url=server.url, timeout=30.0) as http:
        r = http.post("/v1/sessions", json=setup)
    assert r.status_code == 422, r.text
    assert "aiding.odometry" in r.text


def test_an_upload_with_odometry_and_gps_is_the_offline_run(
    ground: Ground, server: ThreadedServer, tmp_path: Path
) -> None:
    sid = upload_folder(server, ground.folder, "mono", tmp_path, odometry=True, gps=True)
    with SlamClient(server.url, timeout=60.0) as client:
        assert client.get_session(sid).setup.aiding.model_dump() == {"odometry": True, "gps": True}
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        tum = http.get(f"/v1/sessions/{sid}/trajectory?format=tum").text
    assert tum == (ground.aided / "trajectory.tum").read_text()


def test_uploads_asking_for_what_the_archive_lacks_fail_clearly(
    server: ThreadedServer, tmp_path: Path
) -> None:
    sample = Path(__file__).resolve().parents[2] / "data" / "sample"  # RGB-D with IMU and GPS, no odometry
    archive = tmp_path / "sample.tar.gz"
    with tarfile.open(archive, "w:gz") as t:
        t.add(sample, "sample")
    with SlamClient(server.url, timeout=120.0) as client:
        op = client.upload(archive, "rgbd", odometry=True)
        done = client.wait_operation(op.id, poll_s=0.2, timeout_s=300)
    assert done.metadata.state == "failed" and done.error is not None
    assert done.error.message.startswith("odometry: the tum sequence has no odometry samples (odometry.csv")
    with httpx.Client(base_url=server.url, timeout=60.0) as http, archive.open("rb") as f:
        r = http.post(
            "/v1/uploads", files={"archive": ("a.tar.gz", f)}, data={"sensor": "rgbd", "gps": "yes"}
        )
    assert r.status_code == 422, r.text
    assert r.json()["errors"] == [{"loc": ["body", "gps"], "msg": "must be true or false, got 'yes'"}]
