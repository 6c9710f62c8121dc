"""The offline pipeline end to end on simulated sequences with exact ground truth (pipeline/run.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from slam_service.io.ply import read_ply
from slam_service.io.sequence import open_sequence
from slam_service.io.trajectory_io import read_trajectory
from slam_service.pipeline.run import run_sequence
from slam_service.sim.sequence import SimulationConfig, simulate_sequence

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rgbd_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_rgbd") / "seq"
    cfg = SimulationConfig.model_validate(
        {
            "layout": "tum",
            "sensor": "rgbd",
            "duration_s": 2.0,
            "seed": 3,
            "camera": {"width": 320, "height": 240},
        }
    )
    simulate_sequence(cfg, out)
    return out


@pytest.fixture(scope="module")
def stereo_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim_stereo") / "seq"
    cfg = SimulationConfig.model_validate(
        {
            "layout": "euroc",
            "sensor": "stereo",
            "duration_s": 2.0,
            "seed": 4,
            "camera": {"width": 376, "height": 240},
        }
    )
    simulate_sequence(cfg, out)
    return out


def _check_outputs(out: Path, seq_path: Path, report: dict) -> None:
    traj = read_trajectory(out / "trajectory.tum", "tum")
    with open_sequence(seq_path) as seq:
        frame_t = seq.frame_t_ns
    # one line per tracked frame, timestamps exactly those of the input
    assert len(traj) == report["frames_tracked"]
    assert set(traj.t_ns.tolist()) <= set(frame_t.tolist())
    kfs = read_trajectory(out / "keyframes.tum", "tum")
    assert len(kfs) == report["keyframes"]
    cloud = read_ply(out / "map.ply")
    assert len(cloud.points) == report["landmarks"] > 100
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    assert rec.num_reg_images() == report["keyframes"]
    assert rec.num_points3D() > 100
    assert (out / "config.yaml").is_file()
    saved = json.loads((out / "report.json").read_text())
    for key in (
        "frames_in",
        "frames_tracked",
        "losses",
        "segments",
        "keyframes",
        "landmarks",
        "stage_ms",
        "fps",
    ):
        assert key in saved
    for stage in ("decode", "detect", "track", "backend"):
        assert {"median", "p95"} <= set(saved["stage_ms"][stage])


def test_rgbd_simulated_sequence_is_tracked_accurately(rgbd_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    report = run_sequence(rgbd_sequence, "rgbd", out)
    assert report["frames_tracked"] == report["frames_in"] == 41
    assert report["evaluation"]["ate"]["rmse"] < 0.02
    _check_outputs(out, rgbd_sequence, report)
    assert (out / "trajectory.png").is_file()


def test_stereo_simulated_sequence_is_tracked_accurately(stereo_sequence: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    report = run_sequence(stereo_sequence, "stereo", out, final_ba=True)
    assert report["frames_tracked"] == report["frames_in"] == 41
    assert report["evaluation"]["ate"]["rmse"] < 0.02
    assert report["final_ba"]["cost_after"] <= report["final_ba"]["cost_before"]
    _check_outputs(out, stereo_sequence, report)
    # the window's covariance: the latest keyframe's, relative to the first (still in the window)
    cov = report["pose_covariance"]
    kf_t = [
        round(float(line.split()[0]) * 1e9) for line in (out / "keyframes.tum").read_text().split("\n")[1:-1]
    ]
    assert cov["keyframes"] == len(kf_t) and cov["reference_t_ns"] == kf_t[0]
    assert cov["latest"]["t_ns"] == kf_t[-1] and min(cov["latest"]["sigma"]) > 0.0
    assert 1e-4 < cov["latest"]["position_sigma_m"] < 0.1


def test_run_is_deterministic(rgbd_sequence: Path, tmp_path: Path) -> None:
    a = run_sequence(rgbd_sequence, "rgbd", tmp_path / "a", max_frames=15)
    b = run_sequence(rgbd_sequence, "rgbd", tmp_path / "b", max_frames=15)
    assert a["frames_tracked"] == b["frames_tracked"]
    ta = (tmp_path / "a" / "trajectory.tum").read_bytes()
    tb = (tmp_path / "b" / "trajectory.tum").read_bytes()
    assert ta == tb
    assert np.isfinite(a["evaluation"]["ate"]["rmse"])


def test_observing_in_a_process_gives_the_same_run_as_in_a_thread(
    stereo_sequence: Path, tmp_path: Path
) -> None:
    thread = run_sequence(stereo_sequence, "stereo", tmp_path / "thread", observe="thread")
    process = run_sequence(stereo_sequence, "stereo", tmp_path / "process", observe="process")
    assert (tmp_path / "thread" / "trajectory.tum").read_bytes() == (
        tmp_path / "process" / "trajectory.tum"
    ).read_bytes()
    assert thread["keyframes"] == process["keyframes"] and thread["landmarks"] == process["landmarks"]
    # the observer's stage timings come back with its observations
    for stage in ("decode", "detect", "stereo"):
        assert (
            process["stage_ms"][stage]["count"] == thread["stage_ms"][stage]["count"] == thread["frames_in"]
        )


def test_a_corrupt_image_observed_in_a_process_raises_the_same_clear_error(
    stereo_sequence: Path, tmp_path: Path
) -> None:
    import shutil

    from slam_service.pipeline.slam import PipelineError

    seq = tmp_path / "seq"
    shutil.copytree(stereo_sequence, seq)
    bad = sorted((seq / "mav0" / "cam1" / "data").iterdir())[5]
    bad.write_bytes(b"not a png")
    messages = []
    for mode in ("thread", "process"):
        with pytest.raises(PipelineError) as err:
            run_sequence(seq, "stereo", tmp_path / mode, observe=mode)  # type: ignore[arg-type]
        messages.append(str(err.value))
    assert messages[0] == messages[1] and bad.name in messages[0]


def test_a_dead_observer_process_fails_the_pending_frames_clearly(stereo_sequence: Path) -> None:
    from slam_service.pipeline.observe import ObserverError, ObserverProcess
    from slam_service.pipeline.run import sensor_setup
    from slam_service.pipeline.slam import SlamPipeline

    with open_sequence(stereo_sequence) as seq:
        pipeline = SlamPipeline(sensor_setup(seq, "stereo"))
        with ObserverProcess(pipeline.setup, pipeline.config) as observer:
            obs, timings = observer.submit(seq.frame_list[0]).result(timeout=60)
            assert len(obs.features) > 100 and timings["detect"]
            observer._proc.kill()
            observer._proc.wait()
            with pytest.raises(ObserverError, match="observer process"):
                observer.submit(seq.frame_list[1]).result(timeout=60)


def test_the_stream_puts_the_imu_samples_between_the_frames_in_time_order() -> None:
    from slam_service.geometry.camera import CameraModel
    from slam_service.io.sequence import Sequence
    from slam_service.messages import Frame, ImageRef, ImuSample
    from slam_service.pipeline.run import sensor_stream

    frames = [Frame(t, i, ImageRef(f"{i}.png", lambda: b"")) for i, t in enumerate((100, 200, 300))]
    imu_t = [50, 100, 150, 160, 200, 250, 300, 350]
    seq = Sequence(
        "s",
        "euroc",
        [CameraModel(10, 10, 5.0, 5.0, 5.0, 5.0)],
        [np.eye(4)],
        frames,
        imu_t_ns=np.array(imu_t),
        imu_gyro=np.zeros((8, 3)),
        imu_accel=np.arange(24.0).reshape(8, 3),
    )
    stream = sensor_stream(seq, frames[:2])  # as --max-frames 2: no sample after the last frame
    kinds = [(type(x).__name__, x.t_ns) for x in stream]
    assert kinds == [
        ("ImuSample", 50),
        ("ImuSample", 100),  # a sample at a frame's time is known when the frame is processed
        ("Frame", 100),
        ("ImuSample", 150),
        ("ImuSample", 160),
        ("ImuSample", 200),
        ("Frame", 200),
    ]
    imu = [x for x in stream if isinstance(x, ImuSample)]
    np.testing.assert_array_equal(imu[3].accel, [9.0, 10.0, 11.0])
    assert sensor_stream(seq, []) == []


def test_a_run_routes_the_sequence_imu(stereo_sequence: Path, tmp_path: Path) -> None:
    with open_sequence(stereo_sequence) as seq:
        end = seq.frame_list[19].t_ns
        want = int(np.count_nonzero(seq.imu_t_ns <= end))
    assert want > 20 * 5  # the simulated IMU runs faster than the cameras
    report = run_sequence(stereo_sequence, "stereo", tmp_path / "out", max_frames=20)
    assert report["samples_in"] == want and report["frames_in"] == 20


def test_reader_warnings_reach_the_report_and_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A gap cut into the bundled sample's imu.csv (lines 100-139: 0.2 s at 200 Hz) is a reader warning
    naming the file and the line after the gap; the run goes on, report.json lists the warning and
    ``slam-service run`` prints it on stderr."""
    from slam_service.cli import main

    seq = tmp_path / "sample"
    shutil.copytree(Path(__file__).resolve().parents[2] / "data" / "sample", seq)
    lines = (seq / "imu.csv").read_text().splitlines(keepends=True)
    (seq / "imu.csv").write_text("".join(lines[:99] + lines[139:]))
    out = tmp_path / "out"
    assert main(["run", str(seq), "--sensor", "rgbd", "--max-frames", "8", "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    gaps = [w for w in report["warnings"] if "imu.csv" in w]
    assert len(gaps) == 1 and ":100:" in gaps[0], report["warnings"]
    assert f"warning: {gaps[0]}" in capsys.readouterr().err
