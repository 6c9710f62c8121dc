"""`slam-service run`: the whole pipeline over a sequence on disk, and everything it writes.

DIR/trajectory.tum   every tracked frame, T_w_c of the left camera, the input's timestamps
DIR/keyframes.tum    the keyframes
DIR/map.ply          the landmarks (coloured when the images have colour)
DIR/colmap/          keyframes + landmarks + observations as a COLMAP model
DIR/config.yaml      the resolved configuration
DIR/report.json      counts, per-stage timings, speed, memory, the readers' warnings, and ATE / RPE when there
                     is ground truth;
                     inertial sensors: when the IMU was initialised, its gravity and biases (mono: and
                     the map's scale, with each refinement), and the frames only the IMU placed
                     (frames_inertial);
                     --odometry / --gps: the odometry intervals used, the GPS fixes used and rejected,
                     the alignment of the map to the fixes' frame (the outputs are then in that frame);
                     the window's keyframe pose covariance (``backend/covariance.py``)
DIR/trajectory.png   the evaluation plot (with ground truth)
MAP (``map_out``)    the whole map as a map file (``io/map_file.py``), after the final bundle adjustment

The pipeline gets the frames and the sequence's IMU samples (and odometry, GPS when asked) in one
time-ordered stream (``sensor_stream``).
Frames are observed (decoded, features, depth) ahead of tracking, in a second process for long runs or a
thread (``pipeline/observe.py``); the output does not depend on it.
"""

from __future__ import annotations

import json
import os
import resource
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import yaml

from slam_service.backend.covariance import covariance_summary
from slam_service.config import PipelineConfig
from slam_service.eval import evaluate
from slam_service.io.colmap_model import keyframe_model, write_colmap_model
from slam_service.io.map_file import load_map, save_map
from slam_service.io.ply import write_ply
from slam_service.io.sequence import Sequence, open_sequence
from slam_service.io.trajectory_io import write_tum
from slam_service.messages import Frame, TimedSample
from slam_service.pipeline.map_export import saved_map
from slam_service.pipeline.map_import import take_map
from slam_service.pipeline.observe import ObserveMode, observed
from slam_service.pipeline.slam import (
    PipelineError,
    SensorMode,
    SensorSetup,
    SlamPipeline,
)
from slam_service.pipeline.threads import single_threaded_libraries, tune_malloc

Progress = Callable[[int, int, float], None]  # frames done, frames total, frames per second
RunSensor = Literal["mono", "stereo", "rgbd", "mono-inertial", "stereo-inertial", "rgbd-inertial"]


def sensor_setup(seq: Sequence, sensor: RunSensor) -> SensorSetup:
    """Check that the sequence has what the sensor needs and describe its cameras (an inertial sensor: its
    visual rig's cameras; the IMU goes to the backend)."""
    if sensor.endswith("-inertial"):
        if len(seq.imu_t_ns) == 0:
            raise PipelineError(f"{seq.name}: --sensor {sensor} needs IMU samples; the sequence has none")
    mode = cast(SensorMode, sensor.removesuffix("-inertial"))
    if mode == "stereo" and len(seq.cameras) < 2:
        raise PipelineError(
            f"{seq.name}: --sensor stereo needs two cameras; the sequence has {len(seq.cameras)}"
        )
    if mode == "rgbd":
        if not seq.frame_list or seq.frame_list[0].depth is None:
            raise PipelineError(f"{seq.name}: --sensor rgbd needs depth images; the sequence has none")
        if seq.depth_scale is None:
            raise PipelineError(f"{seq.name}: --sensor rgbd needs depth_scale in camera.yaml")
    n = 2 if mode == "stereo" else 1
    return SensorSetup(
        mode=mode,
        cameras=tuple(seq.cameras[:n]),
        T_b_c=tuple(np.asarray(T) for T in seq.T_b_c[:n]),
        depth_scale=float(seq.depth_scale or 1000.0),
        depth_invalid=tuple(float(x) for x in seq.depth_invalid) or (0.0,),
    )


def sensor_stream(
    seq: Sequence, frames: list[Frame], odometry: bool = False, gps: bool = False
) -> list[Frame | TimedSample]:
    """The frames and the sequence's IMU samples (and odometry, GPS samples when asked) up to the last
    frame, in time order; a sample at a frame's time comes before the frame (it is known when the frame is
    processed, as ``Sequence.measurements``)."""
    if not frames:
        return []
    end = frames[-1].t_ns
    samples: list[TimedSample] = [*seq.imu()]
    if odometry:
        samples += seq.odometry()
    if gps:
        samples += seq.gps()
    # stable: at equal times IMU, odometry, GPS (``Sequence.measurements``' order)
    samples.sort(key=lambda x: x.t_ns)
    items: list[Frame | TimedSample] = [s for s in samples if s.t_ns <= end]
    items += frames
    # stable: within one kind, the input order (both are in time order already)
    return sorted(items, key=lambda x: (x.t_ns, isinstance(x, Frame)))


def check_aiding(seq: Sequence, odometry: bool, gps: bool) -> None:
    """A clear error when ``--odometry`` or ``--gps`` asks for samples the sequence does not have."""
    if odometry and len(seq.odometry_t_ns) == 0:
        raise PipelineError(
            f"{seq.name}: --odometry needs wheel-odometry samples (odometry.csv beside rgb.txt, or "
            "mav0/odometry0/data.csv); the sequence has none"
        )
    if gps and len(seq.gps_t_ns) == 0:
        raise PipelineError(
            f"{seq.name}: --gps needs GPS fixes (gps.csv beside rgb.txt, or mav0/gps0/data.csv); the sequence "
            "has none"
        )


def odometry_config(config: PipelineConfig, seq: Sequence) -> PipelineConfig:
    """The configuration with the sequence's odometry noise (simulation.json) for the sigmas the user left
    at their defaults."""
    noise, odo = seq.odometry_noise, config.backend.odometry
    if noise is None:
        return config
    update = {f: getattr(noise, f) for f in ("sigma_v", "sigma_omega") if f not in odo.model_fields_set}
    backend = config.backend.model_copy(update={"odometry": odo.model_copy(update=update)})
    return config.model_copy(update={"backend": backend})


def imu_config(config: PipelineConfig, seq: Sequence) -> PipelineConfig:
    """The configuration with the sequence's IMU noise (imu0/sensor.yaml) for the fields the user left
    at their defaults."""
    noise = seq.imu_noise
    if noise is None:
        return config
    fields = ("gyro_noise_density", "gyro_random_walk", "accel_noise_density", "accel_random_walk")
    return config.with_imu_noise({f: getattr(noise, f) for f in fields})


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median": 0.0, "p95": 0.0, "mean": 0.0, "count": 0}
    a = np.asarray(values)
    return {
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "mean": float(a.mean()),
        "count": len(a),
    }


def peak_memory_mb() -> float:
    """Peak resident set size [MB] of this process plus its largest finished child (the observer process,
    ``observe.py``): an upper bound of the run's peak, as the two run at once (ru_maxrss is in KiB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return (own + children) / 1024.0


def write_outputs(pipeline: SlamPipeline, seq: Sequence, out: Path, config: PipelineConfig) -> dict[str, Any]:
    """Write trajectory, keyframes, map, COLMAP model and config; returns the file list."""
    out.mkdir(parents=True, exist_ok=True)
    traj = pipeline.trajectory()
    kfs = pipeline.keyframe_trajectory()
    write_tum(out / "trajectory.tum", traj)
    write_tum(out / "keyframes.tum", kfs)
    ids, p_w, colour = pipeline.landmarks()
    rgb = colour[:, ::-1] if pipeline.setup.mode == "rgbd" else None  # the pipeline samples BGR images
    write_ply(out / "map.ply", p_w, rgb)
    # COLMAP: the keyframes in the camera the observations are measured in (rectified / pinhole left)
    m = pipeline.tracker.map
    kf_list = sorted(m.keyframes.values(), key=lambda k: k.kf_id)
    index_of_point = {int(i): j for j, i in enumerate(ids.tolist())}
    obs_img, obs_pt, obs_uv = [], [], []
    for img_index, k in enumerate(kf_list):
        for lm, uv in zip(k.landmark_ids.tolist(), k.uv, strict=True):
            j = index_of_point.get(lm)
            if j is not None:
                obs_img.append(img_index)
                obs_pt.append(j)
                obs_uv.append(uv)
    model = keyframe_model(
        [pipeline.camera],
        np.stack([pipeline.output_pose(k.T_w_c) for k in kf_list]) if kf_list else np.zeros((0, 4, 4)),
        p_w,
        image_names=[f"kf_{k.kf_id:06d}_{k.t_ns}.png" for k in kf_list],
        colors=rgb,
        obs_image=np.asarray(obs_img, np.int64),
        obs_point=np.asarray(obs_pt, np.int64),
        obs_uv=np.asarray(obs_uv, np.float64).reshape(-1, 2),
    )
    (out / "colmap").mkdir(exist_ok=True)
    write_colmap_model(out / "colmap", model)
    (out / "config.yaml").write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
    return {"trajectory": len(traj), "keyframes": len(kfs), "landmarks": len(ids)}


def run_sequence(
    path: str | os.PathLike[str],
    sensor: RunSensor,
    out: str | os.PathLike[str],
    *,
    format: Literal["auto", "tum", "euroc", "kitti"] = "auto",
    camera: str | os.PathLike[str] | None = None,
    config: PipelineConfig | None = None,
    final_ba: bool = False,
    progress: Progress | None = None,
    max_frames: int | None = None,
    observe: ObserveMode = "auto",
    odometry: bool = False,
    gps: bool = False,
    map_out: str | os.PathLike[str] | None = None,
    map_in: str | os.PathLike[str] | None = None,
    localize_only: bool = False,
    first_frame: int = 0,
) -> dict[str, Any]:
    """Run the pipeline over a sequence and write DIR/...; returns the report (also DIR/report.json).
    ``observe`` says where frames are observed ahead of tracking (``pipeline/observe.py``): ``auto`` (a
    second process for long runs, else a thread), ``thread`` or ``process``. ``map_out``: save the map
    there too (a map file, after the final bundle adjustment). ``map_in``: go on from a saved map
    (``map_import``), ``localize_only``: only localise in it. ``first_frame``: start at that frame (and
    ``max_frames`` counts from it)."""
    cfg = config or PipelineConfig()
    out_dir = Path(out)
    t_start = time.perf_counter()
    with open_sequence(path, format=format, camera=Path(camera) if camera else None) as seq:
        setup = sensor_setup(seq, sensor)
        inertial = sensor.endswith("-inertial")
        if inertial:
            cfg = imu_config(cfg, seq)
        check_aiding(seq, odometry, gps)
        if odometry:
            cfg = odometry_config(cfg, seq)
        pipeline = SlamPipeline(setup, cfg, inertial=inertial, odometry=odometry, gps=gps)
        if localize_only and map_in is None:
            raise PipelineError("localize_only needs a map to localise in (map_in)")
        if map_in is not None:
            take_map(pipeline, load_map(map_in), localize_only, str(map_in))
        frames = seq.frame_list[first_frame:]
        frames = frames[:max_frames] if max_frames else frames
        total = len(frames)
        stream = sensor_stream(seq, frames, odometry, gps)
        tune_malloc()
        t_loop = time.perf_counter()
        done = 0
        with single_threaded_libraries():  # the read-ahead thread is the parallelism (threads.py)
            for item in observed(pipeline, stream, observe):
                if pipeline.route(item) is not None and progress is not None:
                    done += 1
                    progress(done, total, done / max(time.perf_counter() - t_loop, 1e-9))
        loop_s = time.perf_counter() - t_loop
        ba_report: dict[str, Any] | None = None
        if final_ba and pipeline.stats.keyframes >= 2 and not localize_only:
            ba_report = pipeline.final_bundle_adjustment().report()
        files = write_outputs(pipeline, seq, out_dir, cfg)
        map_report: dict[str, Any] | None = None
        if map_out is not None:
            slam_map = saved_map(pipeline)
            save_map(slam_map, map_out)
            map_report = {
                "path": str(map_out),
                "keyframes": len(slam_map.kf_ids),
                "landmarks": len(slam_map.lm_ids),
                "observations": len(slam_map.obs_kf_ids),
            }
        st = pipeline.stats
        report: dict[str, Any] = {
            "sequence": str(path),
            "format": seq.format,
            "sensor": sensor,
            "frames_in": st.frames_in,
            "samples_in": st.samples_in,
            "frames_tracked": st.frames_tracked,
            "tracked_ratio": st.frames_tracked / max(st.frames_in, 1),
            "frames_inertial": st.frames_inertial,
            "losses": st.losses,
            "segments": st.segments,
            "keyframes": st.keyframes,
            "landmarks": files["landmarks"],
            "stage_ms": {k: _stats(v) for k, v in sorted(st.stage_ms.items())},
            "backend_status": dict(st.backend_status),
            "wall_time_s": time.perf_counter() - t_start,
            "loop_time_s": loop_s,
            "fps": st.frames_in / max(loop_s, 1e-9),
            "peak_memory_mb": peak_memory_mb(),
            "final_ba": ba_report,
            "map_file": map_report,
            # what the readers left out or found odd (frames without a partner, gaps in sample files)
            "warnings": list(seq.warnings),
        }
        if inertial:
            report["inertial"] = pipeline.backend.inertial_report()
        report["pose_covariance"] = covariance_summary(
            pipeline.keyframe_covariances(),
            pipeline.covariance_reference_t_ns(),
            pipeline.backend.image_variance_factor(),
        )
        if odometry or gps:
            report["aiding"] = pipeline.backend.aiding_report()
        report["loop_closing"] = pipeline.loop_closing_report()
        gt = seq.ground_truth_cam0()
        if gt is not None and files["trajectory"] >= 3:
            align: Literal["none", "se3", "sim3"] = "sim3" if sensor == "mono" else "se3"
            if gps and report["aiding"]["gps"]["aligned"]:
                align = "none"  # the trajectory is in the fixes' frame, as the ground truth of a simulation
            elif odometry or gps:
                align = "se3"  # metric
            ev = evaluate(pipeline.trajectory(), gt, align=align, plot_path=out_dir / "trajectory.png")
            report["evaluation"] = ev.to_dict()
            if sensor == "mono-inertial":
                # how metric the IMU made it: the scale of the best Sim(3) fit (1 when exact)
                sim3 = evaluate(pipeline.trajectory(), gt, align="sim3")
                report["evaluation"]["sim3_scale"] = float(sim3.alignment.s)
    (out_dir / "report.json").write_text(json.dumps(report, indent=2))
    return report
