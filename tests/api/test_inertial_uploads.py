"""Uploads of the mono-inertial and RGB-D-inertial sensors fuse the archive's IMU: uvicorn on a loopback
port, the client, the operation's worker. The oracle is ``slam-service run --sensor SENSOR`` on the same
simulated quadrotor sequence, whose IMU is initialised within it (so that the IMU changes the estimate:
the visual run of the same data differs)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from slam_service.pipeline.run import run_sequence
from slam_service.service.server import ThreadedServer
from slam_service.sim.sequence import SimulationConfig, simulate_sequence
from tests.support.live_service import live_service, upload_folder

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

CASES = {
    "mono-inertial": {"layout": "euroc", "sensor": "mono"},
    "rgbd-inertial": {"layout": "tum", "sensor": "rgbd"},
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadedServer]:
    with live_service(tmp_path_factory.mktemp("service") / "data", max_live=1) as s:
        yield s


@pytest.mark.parametrize("sensor", sorted(CASES))
def test_an_upload_fuses_the_archives_imu(sensor: str, server: ThreadedServer, tmp_path: Path) -> None:
    folder = tmp_path / "seq"
    cfg = {**CASES[sensor], "vehicle": "quadrotor", "duration_s": 10.0, "seed": 3}
    simulate_sequence(
        SimulationConfig.model_validate({**cfg, "camera": {"width": 376, "height": 240}}), folder
    )
    report = run_sequence(folder, sensor, tmp_path / "run")  # type: ignore[arg-type]
    assert report["inertial"]["initialised"], report["inertial"]
    run_sequence(folder, CASES[sensor]["sensor"], tmp_path / "visual")  # type: ignore[arg-type]
    offline = (tmp_path / "run/trajectory.tum").read_text()
    assert (tmp_path / "visual/trajectory.tum").read_text() != offline

    sid = upload_folder(server, folder, sensor, tmp_path)
    with httpx.Client(base_url=server.url, timeout=120.0) as http:
        assert http.get(f"/v1/sessions/{sid}/trajectory?format=tum").text == offline
