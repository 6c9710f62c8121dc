"""`slam-service run --odometry --gps` on a simulated ground robot with a forward mono camera (exact
ground truth): odometry gives mono its metric scale, GPS puts the trajectory in the fixes' frame, and a
sequence without the samples asked for is a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from slam_service.demo import simulate_ground_robot
from slam_service.eval import evaluate
from slam_service.io.map_file import load_map
from slam_service.io.sequence import open_sequence
from slam_service.io.trajectory_io import read_trajectory
from slam_service.pipeline.run import run_sequence
from slam_service.pipeline.slam import PipelineError

pytestmark = pytest.mark.slow
SAMPLE = Path(__file__).resolve().parents[2] / "data" / "sample"


@pytest.fixture(scope="module")
def ground_mono(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_ground_robot(tmp_path_factory.mktemp("sim_ground") / "seq", 14.0, seed=5)


def _scored(out: Path, seq: Path, align: str) -> dict:
    with open_sequence(seq) as s:
        gt = s.ground_truth_cam0()
    assert gt is not None
    return evaluate(read_trajectory(out / "trajectory.tum", "tum"), gt, align=align, max_dt_s=0.003).to_dict()  # type: ignore[arg-type]


def test_odometry_gives_mono_its_metric_scale(ground_mono: Path, tmp_path: Path) -> None:
    report = run_sequence(ground_mono, "mono", tmp_path / "mo", odometry=True)
    odo = report["aiding"]["odometry"]
    assert odo["intervals_used"] == report["keyframes"] - 1 and odo["intervals_skipped"] == {}
    sim3 = _scored(tmp_path / "mo", ground_mono, "sim3")
    assert abs(sim3["scale"] - 1.0) < 0.02  # metric: a similarity fit finds no scale to correct
    assert _scored(tmp_path / "mo", ground_mono, "se3")["ate"]["rmse"] < 0.05
    # without odometry the scale is the frontend's first baseline, not metres
    visual = run_sequence(ground_mono, "mono", tmp_path / "m")
    assert abs(_scored(tmp_path / "m", ground_mono, "sim3")["scale"] - 1.0) > 0.1
    assert visual["keyframes"] > 10


def test_gps_puts_the_trajectory_in_the_fixes_frame(ground_mono: Path, tmp_path: Path) -> None:
    report = run_sequence(
        ground_mono, "mono", tmp_path / "mog", odometry=True, gps=True, map_out=tmp_path / "mog.slammap"
    )
    gps = report["aiding"]["gps"]
    assert gps["aligned"] and gps["fixes_used"] > 30 and gps["fixes_rejected"] <= 2
    # scored with no alignment at all: the simulator's world is the fixes' frame
    none = report["evaluation"]
    assert none["alignment"] == "none" and none["ate"]["rmse"] < 0.3
    # the frame is the fixes', not W (the first camera's): W's output is metres off
    w = _scored(tmp_path / "mog", ground_mono, "se3")
    assert w["ate"]["rmse"] < none["ate"]["rmse"]
    assert np.linalg.norm(w["translation"]) < 0.5
    saved = json.loads((tmp_path / "mog" / "report.json").read_text())
    assert saved["aiding"]["gps"]["T_e_w"] == gps["T_e_w"]
    # the map file keeps the map in W and W's place in the fixes' frame: its keyframes are keyframes.tum
    m = load_map(tmp_path / "mog.slammap")
    assert (m.sensor, m.odometry, m.gps) == ("mono", True, True)
    assert np.linalg.norm(m.T_out_w[:3, 3]) > 0.5  # the fixes' frame is not W
    kf = read_trajectory(tmp_path / "mog" / "keyframes.tum", "tum")
    assert np.array_equal(kf.t_ns, m.kf_t_ns) and np.allclose(kf.poses, m.keyframe_poses_c0(), atol=1e-6)


def test_a_sequence_without_the_samples_asked_for_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(PipelineError, match=r"--odometry needs wheel-odometry samples .*odometry\.csv"):
        run_sequence(SAMPLE, "rgbd", tmp_path / "o", odometry=True, max_frames=3)
    with pytest.raises(PipelineError, match="GPS with a mono camera needs odometry"):
        run_sequence(SAMPLE, "mono", tmp_path / "g", gps=True, max_frames=3)
    assert not (tmp_path / "o").exists()


def test_the_command_line_names_the_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from slam_service.cli import main

    code = main(["run", str(SAMPLE), "--sensor", "rgbd", "--odometry", "--out", str(tmp_path / "o")])
    assert code != 0
    assert "--odometry needs wheel-odometry samples" in capsys.readouterr().err


def test_the_stream_carries_odometry_and_gps_only_when_asked() -> None:
    from slam_service.geometry.camera import CameraModel
    from slam_service.io.sequence import Sequence
    from slam_service.messages import Frame, GpsSample, ImageRef, OdometrySample
    from slam_service.pipeline.run import sensor_stream

    frames = [Frame(t, i, ImageRef(f"{i}.png", lambda: b"")) for i, t in enumerate((100, 200))]
    seq = Sequence(
        "s",
        "tum",
        [CameraModel(10, 10, 5.0, 5.0, 5.0, 5.0)],
        [np.eye(4)],
        frames,
        odometry_t_ns=np.array([50, 100, 150, 250]),
        odometry_v=np.ones(4),
        odometry_omega=np.zeros(4),
        gps_t_ns=np.array([100, 180]),
        gps_p_w=np.zeros((2, 3)),
        gps_sigma=np.ones(2),
    )
    assert [type(x).__name__ for x in sensor_stream(seq, frames)] == ["Frame", "Frame"]
    kinds = [(type(x).__name__, x.t_ns) for x in sensor_stream(seq, frames, odometry=True, gps=True)]
    assert kinds == [
        ("OdometrySample", 50),
        ("OdometrySample", 100),
        ("GpsSample", 100),  # at equal times odometry, GPS, then the frame (Sequence.measurements)
        ("Frame", 100),
        ("OdometrySample", 150),
        ("GpsSample", 180),
        ("Frame", 200),
    ]
    assert all(
        isinstance(x, OdometrySample | GpsSample | Frame) for x in sensor_stream(seq, frames, True, True)
    )
