"""TUM RGB-D sequences: rgb.txt, depth.txt, groundtruth.txt and camera.yaml.

Layout (https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats)::

    rgb.txt           "timestamp filename" per line, '#' comments; timestamps in seconds
    depth.txt         the same for the depth images (optional: without it the frames are mono)
    groundtruth.txt   "t tx ty tz qx qy qz qw", T_w_c of the camera (optional; read by trajectory_io)
    camera.yaml       the calibration (slam_service.io.camera_yaml), unless one is passed in
    imu.csv           IMU samples in EuRoC imu0/data.csv columns, in the body frame (optional)
    odometry.csv      wheel odometry "timestamp [ns], v_x [m/s], omega_z [rad/s]" (optional)
    gps.csv           GPS fixes "timestamp [ns], p_x, p_y, p_z [m], sigma [m]" (optional)
    simulation.json   a simulated sequence's configuration: the IMU and odometry noise (optional)

The three sample files are not TUM RGB-D's own: ``slam-service simulate`` writes them, and
``io/sample_csv.py`` reads them (strict; stamps increase strictly; long gaps are warnings); the IMU and
odometry noise come from simulation.json when the sequence has one (``io/simulation_json.py``).

Colour and depth are associated as TUM's ``associate.py`` does: every pair with |t_rgb - t_depth| <
max_dt is a candidate, candidates are taken greedily in order of increasing |dt| (ties by rgb time,
then depth time) and each image is used at most once. The frames are the associated pairs in rgb
time order; rgb images without a depth partner are left out (counted in ``Sequence.warnings``).
Body = camera: ``T_b_c = [T_b_c of camera.yaml or I]``, ground truth frame 'cam0'.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from slam_service.io.camera_yaml import CameraConfig, CameraYamlError, parse_camera_yaml
from slam_service.io.sample_csv import DEFAULT_GAP_FACTOR, read_sample_streams
from slam_service.io.sequence import (
    ImuNoise,
    OdometryNoise,
    Sequence,
    SequenceError,
    check_increasing,
    seconds_to_ns,
)
from slam_service.io.sequence_source import SequenceSource
from slam_service.io.simulation_json import SIMULATION_JSON, imu_noise, odometry_noise, read_simulation_json
from slam_service.io.timestamps import data_lines
from slam_service.io.trajectory_io import TrajectoryFormatError, parse_tum
from slam_service.messages import Frame

IntArray = NDArray[np.int64]

DEFAULT_MAX_DT_NS = 20_000_000  # 0.02 s, associate.py's default --max_difference


class TumError(SequenceError):
    """A TUM RGB-D sequence with a missing or malformed file (``file:line: ...``)."""


def associate(
    first_t_ns: IntArray, second_t_ns: IntArray, max_dt_ns: int = DEFAULT_MAX_DT_NS
) -> tuple[IntArray, IntArray]:
    """Index pairs (i, j) matching TUM associate.py: greedy unique pairs by increasing |dt| < max_dt.

    Returns the pairs sorted by i. Vectorised candidate search (sorted ``second``); the greedy pass
    visits only candidates, O((n + m) log(n + m) + candidates).
    """
    a = np.asarray(first_t_ns, dtype=np.int64).reshape(-1)
    b_unsorted = np.asarray(second_t_ns, dtype=np.int64).reshape(-1)
    order = np.argsort(b_unsorted, kind="stable")
    b = b_unsorted[order]
    lo = np.searchsorted(b, a - max_dt_ns, side="right")  # b > a - max_dt
    hi = np.searchsorted(b, a + max_dt_ns, side="left")  # b < a + max_dt
    counts = np.maximum(hi - lo, 0)
    ia = np.repeat(np.arange(a.size), counts)
    starts = np.repeat(lo, counts)
    offsets = np.arange(ia.size) - np.repeat(np.cumsum(counts) - counts, counts)
    jb = starts + offsets
    diff = np.abs(a[ia] - b[jb])
    ranked = np.lexsort((b[jb], a[ia], diff))
    used_a = np.zeros(a.size, dtype=bool)
    used_b = np.zeros(b.size, dtype=bool)
    pairs_i: list[int] = []
    pairs_j: list[int] = []
    for k in ranked.tolist():
        i, j = int(ia[k]), int(jb[k])
        if not used_a[i] and not used_b[j]:
            used_a[i] = used_b[j] = True
            pairs_i.append(i)
            pairs_j.append(int(order[j]))
    pi = np.array(pairs_i, dtype=np.int64)
    pj = np.array(pairs_j, dtype=np.int64)
    s = np.argsort(pi, kind="stable")
    return pi[s], pj[s]


def parse_image_list(text: str, name: str) -> tuple[IntArray, list[str], list[int]]:
    """rgb.txt / depth.txt -> (t_ns, file names, line numbers); timestamps must increase."""
    t_ns: list[int] = []
    files: list[str] = []
    lines: list[int] = []
    for line, s in data_lines(text):
        fields = s.split()
        if len(fields) != 2:
            raise TumError(f"{name}:{line}: expected 'timestamp filename', got {len(fields)} fields")
        t_ns.append(seconds_to_ns(fields[0], f"{name}:{line}"))
        files.append(fields[1])
        lines.append(line)
    if not t_ns:
        raise TumError(f"{name}: no images listed")
    check_increasing(t_ns, lines, name)
    return np.array(t_ns, dtype=np.int64), files, lines


def _image_members(source: SequenceSource, list_name: str, files: list[str], lines: list[int]) -> list[str]:
    members = []
    for f, line in zip(files, lines, strict=True):
        member = f.removeprefix("./")
        if member not in source:
            raise TumError(f"{source.describe(list_name)}:{line}: image {f!r} is not in the sequence")
        members.append(member)
    return members


def read_calibration(source: SequenceSource, camera: CameraConfig | None) -> CameraConfig:
    """The passed camera.yaml, else the sequence's own; neither is an error."""
    if camera is not None:
        return camera
    if "camera.yaml" not in source:
        raise TumError(
            f"no calibration: {source.path} has no camera.yaml (TUM RGB-D sequences carry none); "
            "pass --camera or add camera.yaml"
        )
    try:
        return parse_camera_yaml(source.read_text("camera.yaml"), source.describe("camera.yaml"))
    except CameraYamlError as e:
        raise TumError(str(e)) from e


def read_tum(
    source: SequenceSource,
    name: str,
    camera: CameraConfig | None = None,
    max_dt_ns: int = DEFAULT_MAX_DT_NS,
    gap_factor: float = DEFAULT_GAP_FACTOR,
) -> Sequence:
    """Read a TUM RGB-D sequence from ``source`` (see the module docstring)."""
    if "rgb.txt" not in source:
        raise TumError(f"{source.path}: not a TUM RGB-D sequence: rgb.txt is missing")
    config = read_calibration(source, camera)
    rgb_t, rgb_files, rgb_lines = parse_image_list(source.read_text("rgb.txt"), source.describe("rgb.txt"))
    rgb = _image_members(source, "rgb.txt", rgb_files, rgb_lines)
    warnings: list[str] = []
    frames: list[Frame]
    if "depth.txt" in source:
        if config.depth_scale is None:
            raise TumError(
                f"{source.path}: depth.txt needs depth_scale in camera.yaml (depth value per metre)"
            )
        d_t, d_files, d_lines = parse_image_list(source.read_text("depth.txt"), source.describe("depth.txt"))
        depth = _image_members(source, "depth.txt", d_files, d_lines)
        ii, jj = associate(rgb_t, d_t, max_dt_ns)
        if ii.size == 0:
            raise TumError(f"{source.path}: no rgb image has a depth image within {max_dt_ns * 1e-9:g} s")
        if ii.size < rgb_t.size:
            warnings.append(
                f"{rgb_t.size - ii.size} of {rgb_t.size} rgb images have no depth image within "
                f"{max_dt_ns * 1e-9:g} s and were left out"
            )
        frames = [
            Frame(
                t_ns=int(rgb_t[i]),
                seq=k,
                image=source.image_ref(rgb[i]),
                depth=source.image_ref(depth[j]),
            )
            for k, (i, j) in enumerate(zip(ii.tolist(), jj.tolist(), strict=True))
        ]
    else:
        frames = [
            Frame(t_ns=int(t), seq=k, image=source.image_ref(m))
            for k, (t, m) in enumerate(zip(rgb_t, rgb, strict=True))
        ]
    ground_truth = None
    if "groundtruth.txt" in source:
        try:
            ground_truth = parse_tum(source.read_text("groundtruth.txt"), source.describe("groundtruth.txt"))
        except TrajectoryFormatError as e:
            raise TumError(str(e)) from e
    samples = read_sample_streams(source, "imu.csv", "odometry.csv", "gps.csv", gap_factor)
    warnings += samples.warnings
    imu: ImuNoise | None = None
    odometry: OdometryNoise | None = None
    if samples.imu_t_ns.size or samples.odometry_t_ns.size:
        doc = read_simulation_json(source)
        where = source.describe(SIMULATION_JSON)
        if doc is not None and samples.imu_t_ns.size:
            imu = imu_noise(doc, where)
        if doc is not None and samples.odometry_t_ns.size:
            odometry = odometry_noise(doc, where)
    T_b_c = np.eye(4) if config.T_b_c is None else np.array(config.T_b_c, dtype=np.float64)
    return Sequence(
        name=name,
        format="tum",
        cameras=[config.camera],
        T_b_c=[T_b_c],
        frame_list=frames,
        depth_scale=config.depth_scale if "depth.txt" in source else None,
        depth_invalid=config.depth_invalid,
        imu_noise=imu,
        ground_truth=ground_truth,
        ground_truth_frame="cam0",
        imu_t_ns=samples.imu_t_ns,
        imu_gyro=samples.imu_gyro,
        imu_accel=samples.imu_accel,
        odometry_noise=odometry,
        odometry_t_ns=samples.odometry_t_ns,
        odometry_v=samples.odometry_v,
        odometry_omega=samples.odometry_omega,
        gps_t_ns=samples.gps_t_ns,
        gps_p_w=samples.gps_p_w,
        gps_sigma=samples.gps_sigma,
        warnings=warnings,
        source=source,
    )
