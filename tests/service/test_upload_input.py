"""service.upload_input: a sequence's session setup is what ``slam-service run`` gives the pipeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from api.schemas import SessionCreate
from slam_service.io.sequence import open_sequence
from slam_service.pipeline.run import sensor_setup
from slam_service.service.engine import SessionSetup
from slam_service.service.upload_input import session_setup
from slam_service.sim.sequence import SimulationConfig, simulate_sequence
from tests.support.upload_data import tum_folder


def test_the_setup_is_what_slam_service_run_gives_the_pipeline(tmp_path: Path) -> None:
    """The session's setup parses (SessionSetup, as the worker does) into run's SensorSetup; it is also a
    valid body of POST /v1/sessions."""
    folder = tum_folder(tmp_path / "seq", 2)
    cfg = SimulationConfig.model_validate(
        {"layout": "euroc", "sensor": "stereo", "duration_s": 0.15, "camera": {"width": 64, "height": 48}}
    )
    simulate_sequence(cfg, tmp_path / "sim")
    for path, sensor in (
        (folder, "rgbd"),
        (folder, "mono"),
        (tmp_path / "sim", "stereo"),
        (tmp_path / "sim", "mono"),
    ):
        with open_sequence(path) as seq:
            doc = session_setup(seq, sensor)  # type: ignore[arg-type]
            ours = SessionSetup.from_document(SessionCreate.model_validate(doc).model_dump(mode="json"))
            run = sensor_setup(seq, sensor)  # type: ignore[arg-type]
        assert ours.pipeline_mode == run.mode
        assert ours.cameras == run.cameras
        for a, b in zip(ours.T_b_c, run.T_b_c, strict=True):
            np.testing.assert_array_equal(a, b)
        if sensor == "rgbd":
            assert (ours.depth_scale, ours.depth_invalid) == (run.depth_scale, run.depth_invalid)
