"""api.session_metrics: the live sessions' pipeline gauges in /metrics, one sample per session and family,
the tracking state as one 1 among its states, IMU initialised only for sessions that fuse it (the oracle:
the gauges put in, read back from the exposition by a plain parser). The values of a real worker are
checked end to end in test_inertial_sessions.py."""

from __future__ import annotations

from pathlib import Path
from typing import get_args

from fastapi.testclient import TestClient

from api.service_app import ServiceState, build_service_app
from api.settings import Settings
from slam_service.service.engine import EstimateState, PipelineGauges
from slam_service.service.store import SessionRecord

VIO = PipelineGauges("vio", 121, 120, 13, "ok", 13, 0.75, 0.05, True)
MONO = PipelineGauges("mono", 7, 0, 0, "initializing", 0, 0.0, None, None)


class GaugeHooks:
    def __init__(self, state: ServiceState) -> None:
        self.gauges = [VIO, MONO]

    def session_created(self, session: SessionRecord) -> None:
        pass

    def frame_committed(self, session_id: str, seq: int) -> None:
        pass

    def session_deleted(self, session_id: str) -> None:
        pass

    def close(self) -> None:
        pass

    def pipeline_gauges(self) -> list[PipelineGauges]:
        return self.gauges


def samples(text: str, name: str) -> dict[str, float]:
    """{label text: value} of the samples of ``name`` (the exposition's lines ``name{labels} value``)."""
    out = {}
    for line in text.splitlines():
        if line.startswith(name + "{"):
            labels, value = line[len(name) + 1 :].rsplit("} ", 1)
            out[labels] = float(value)
    return out


def test_the_live_sessions_pipeline_gauges_are_in_metrics(tmp_path: Path) -> None:
    app = build_service_app(Settings(data_dir=tmp_path / "data"), hooks_factory=GaugeHooks)
    with TestClient(app) as c:
        text = c.get("/metrics").text
    assert "# TYPE slam_session_frames_processed gauge" in text
    assert "# TYPE slam_session_backend_updates_total counter" in text
    assert samples(text, "slam_session_frames_processed") == {'session="mono"': 7, 'session="vio"': 121}
    assert samples(text, "slam_session_frames_tracked") == {'session="mono"': 0, 'session="vio"': 120}
    assert samples(text, "slam_session_keyframes") == {'session="mono"': 0, 'session="vio"': 13}
    states = samples(text, "slam_session_tracking_state")
    assert len(states) == 2 * len(get_args(EstimateState)) and sum(states.values()) == 2
    assert states['session="vio",state="ok"'] == 1 and states['session="mono",state="initializing"'] == 1
    assert samples(text, "slam_session_backend_update_seconds_last") == {'session="vio"': 0.05}
    assert samples(text, "slam_session_backend_updates_total") == {'session="mono"': 0, 'session="vio"': 13}
    assert samples(text, "slam_session_backend_update_seconds_total")['session="vio"'] == 0.75
    assert samples(text, "slam_session_imu_initialised") == {'session="vio"': 1}  # mono fuses no IMU


def test_hooks_without_gauges_add_no_session_families(tmp_path: Path) -> None:
    with TestClient(build_service_app(Settings(data_dir=tmp_path / "data"))) as c:
        assert "slam_session_" not in c.get("/metrics").text
