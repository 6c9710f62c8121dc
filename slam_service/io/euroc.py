"""EuRoC / ASL sequences: cam0, cam1, imu0, state_groundtruth_estimate0.

Layout (``mav0/`` or its contents at the root; ``../shared/tools/render_euroc`` writes the same)::

    cam0/data.csv        "#timestamp [ns],filename", images in cam0/data/<filename>
    cam0/sensor.yaml     T_BS (camera -> body, 4x4 'data' list), rate_hz, resolution [w, h],
                         camera_model pinhole, intrinsics [fu, fv, cu, cv],
                         distortion_model radial-tangential | equidistant, distortion_coefficients
    cam1/...             the right camera (optional: without it the sequence is mono)
    imu0/data.csv        "timestamp [ns], w_x, w_y, w_z [rad/s], a_x, a_y, a_z [m/s^2]" (optional)
    imu0/sensor.yaml     noise densities and random walks, rate_hz; T_BS must be the identity
    state_groundtruth_estimate0/data.csv   T_w_b (body = IMU) + velocity + biases (optional)
    odometry0/data.csv   "timestamp [ns], v_x [m/s], omega_z [rad/s]" (optional; ``slam-service simulate``)
    gps0/data.csv        "timestamp [ns], p_x, p_y, p_z [m], sigma [m]" (optional; the simulator's)
    ../simulation.json   a simulated sequence's configuration: the odometry noise (io/simulation_json.py)

The sample csv files (imu0, odometry0, gps0) are read by ``io/sample_csv.py``: strict, stamps increasing
strictly, a gap longer than ``gap_factor`` median periods a warning.

Stereo frames pair cam0 and cam1 images with identical timestamps; images of one camera without a
partner are left out (counted in ``Sequence.warnings``). Unknown keys of sensor.yaml are ignored (the
format is third-party); the keys read are validated and errors name file, field and line.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan
from slam_service.io.camera_yaml import (
    CameraConfig,
    CameraYamlError,
    YamlDoc,
    get_number,
    get_numbers,
    get_transform,
    load_yaml,
)
from slam_service.io.sample_csv import DEFAULT_GAP_FACTOR, read_sample_streams
from slam_service.io.sequence import (
    ImuNoise,
    OdometryNoise,
    Sequence,
    SequenceError,
    check_increasing,
    integer_ns,
)
from slam_service.io.sequence_source import SequenceSource
from slam_service.io.simulation_json import odometry_noise, read_simulation_json
from slam_service.io.timestamps import data_lines
from slam_service.io.trajectory_io import TrajectoryFormatError, parse_euroc_csv
from slam_service.messages import Frame

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GROUND_TRUTH = "state_groundtruth_estimate0/data.csv"
_RADTAN_NAMES = ("radial-tangential", "radtan")
_EQUI_NAMES = ("equidistant", "equi")


class EurocError(SequenceError):
    """A EuRoC/ASL sequence with a missing or malformed file (``file:line: ...``)."""


@dataclass(frozen=True, eq=False)
class CameraSensor:
    """A cam*/sensor.yaml: the camera model, ``T_b_c`` (= EuRoC's T_BS) and the frame rate."""

    camera: CameraModel
    T_b_c: FloatArray
    rate_hz: float  # 0.0 when sensor.yaml gives none


@dataclass(frozen=True, eq=False)
class EurocCalibration:
    """The calibration files of a EuRoC sequence: cam0 (required), cam1 and imu0 (if present)."""

    cameras: list[CameraSensor]
    imu_noise: ImuNoise | None


def _doc(source: SequenceSource, member: str) -> YamlDoc:
    try:
        return load_yaml(source.read_text(member), source.describe(member))
    except CameraYamlError as e:
        raise EurocError(str(e)) from e


def _require(doc: YamlDoc, keys: tuple[str, ...]) -> dict[str, Any]:
    d = doc.data
    if not isinstance(d, dict):
        raise EurocError(f"{doc.name}: expected a mapping at the top level")
    for k in keys:
        if k not in d:
            raise EurocError(f"{doc.name}: required field {k!r} is missing")
    return d


def _sensor_type(doc: YamlDoc, d: dict[str, Any], expected: str) -> None:
    if "sensor_type" in d and d["sensor_type"] != expected:
        raise EurocError(
            f"{doc.where('sensor_type')}: field 'sensor_type': expected {expected!r}, got {d['sensor_type']!r}"
        )


def parse_camera_sensor(text: str, name: str) -> CameraSensor:
    """A EuRoC cam*/sensor.yaml -> CameraSensor."""
    try:
        doc = load_yaml(text, name)
        d = _require(
            doc,
            (
                "T_BS",
                "resolution",
                "camera_model",
                "intrinsics",
                "distortion_model",
                "distortion_coefficients",
            ),
        )
        _sensor_type(doc, d, "camera")
        if d["camera_model"] != "pinhole":
            raise doc.error("camera_model", f"only 'pinhole' is supported, got {d['camera_model']!r}")
        res = d["resolution"]
        if not (
            isinstance(res, list)
            and len(res) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in res)
        ):
            raise doc.error("resolution", f"must be [width, height] positive integers, got {res!r}")
        fu, fv, cu, cv = get_numbers(doc, d["intrinsics"], "intrinsics", 4)
        coeffs = get_numbers(doc, d["distortion_coefficients"], "distortion_coefficients")
        dist_name = d["distortion_model"]
        distortion: RadTan | Equidistant
        if dist_name in _RADTAN_NAMES:
            if len(coeffs) not in (4, 5):
                raise doc.error(
                    "distortion_coefficients", f"radial-tangential needs 4 or 5, got {len(coeffs)}"
                )
            distortion = RadTan(*coeffs)
        elif dist_name in _EQUI_NAMES:
            if len(coeffs) != 4:
                raise doc.error("distortion_coefficients", f"equidistant needs 4, got {len(coeffs)}")
            distortion = Equidistant(*coeffs)
        else:
            raise doc.error(
                "distortion_model", f"must be radial-tangential or equidistant, got {dist_name!r}"
            )
        rate = get_number(doc, d, "rate_hz") if "rate_hz" in d else 0.0
        if rate < 0.0:
            raise doc.error("rate_hz", f"must be >= 0, got {rate}")
        T = get_transform(doc, d["T_BS"], "T_BS")
        try:
            camera = CameraModel(int(res[0]), int(res[1]), fu, fv, cu, cv, distortion=distortion)
        except CameraError as e:
            raise EurocError(f"{name}: invalid camera: {e}") from None
    except CameraYamlError as e:
        raise EurocError(str(e)) from e
    return CameraSensor(camera=camera, T_b_c=T, rate_hz=rate)


def parse_imu_sensor(text: str, name: str) -> ImuNoise:
    """A EuRoC imu0/sensor.yaml -> ImuNoise (its T_BS must be the identity: body = IMU)."""
    keys = (
        "gyroscope_noise_density",
        "gyroscope_random_walk",
        "accelerometer_noise_density",
        "accelerometer_random_walk",
        "rate_hz",
    )
    try:
        doc = load_yaml(text, name)
        d = _require(doc, keys)
        _sensor_type(doc, d, "imu")
        values = [get_number(doc, d, k) for k in keys]
        for k, v in zip(keys, values, strict=True):
            if v <= 0.0:
                raise doc.error(k, f"must be > 0, got {v}")
        if "T_BS" in d:
            T = get_transform(doc, d["T_BS"], "T_BS")
            if not np.allclose(T, np.eye(4), atol=1e-9):
                raise doc.error("T_BS", "must be the identity: the body frame is the IMU frame (DESIGN.md)")
    except CameraYamlError as e:
        raise EurocError(str(e)) from e
    return ImuNoise(*values)


def _base(source: SequenceSource) -> str:
    return "mav0/" if source.is_dir("mav0") else ""


def read_calibration(source: SequenceSource, base: str | None = None) -> EurocCalibration:
    """cam0/sensor.yaml (required), cam1/sensor.yaml and imu0/sensor.yaml (when present)."""
    b = _base(source) if base is None else base
    cameras = []
    for cam in ("cam0", "cam1"):
        member = f"{b}{cam}/sensor.yaml"
        if member not in source:
            if cam == "cam0":
                raise EurocError(f"not a EuRoC sequence: {source.describe(member)} is missing")
            break
        cameras.append(parse_camera_sensor(source.read_text(member), source.describe(member)))
    imu_member = f"{b}imu0/sensor.yaml"
    imu = (
        parse_imu_sensor(source.read_text(imu_member), source.describe(imu_member))
        if imu_member in source
        else None
    )
    return EurocCalibration(cameras=cameras, imu_noise=imu)


def parse_image_csv(text: str, name: str) -> tuple[list[int], list[str], list[int]]:
    """cam*/data.csv -> (t_ns, file names, line numbers); timestamps must increase."""
    t_ns: list[int] = []
    files: list[str] = []
    lines: list[int] = []
    for line, s in data_lines(text):
        fields = [f.strip() for f in s.split(",")]
        if len(fields) != 2 or not fields[1]:
            raise EurocError(f"{name}:{line}: expected 'timestamp [ns],filename', got {len(fields)} fields")
        t_ns.append(integer_ns(fields[0], f"{name}:{line}"))
        files.append(fields[1])
        lines.append(line)
    if not t_ns:
        raise EurocError(f"{name}: no images listed")
    check_increasing(t_ns, lines, name)
    return t_ns, files, lines


def _camera_stream(source: SequenceSource, b: str, cam: str) -> dict[int, str]:
    csv = f"{b}{cam}/data.csv"
    t_ns, files, lines = parse_image_csv(source.read_text(csv), source.describe(csv))
    out = {}
    for t, f, line in zip(t_ns, files, lines, strict=True):
        member = f"{b}{cam}/data/{f}"
        if member not in source:
            raise EurocError(f"{source.describe(csv)}:{line}: image {member!r} is not in the sequence")
        out[t] = member
    return out


def read_euroc(
    source: SequenceSource,
    name: str,
    camera: CameraConfig | None = None,
    gap_factor: float = DEFAULT_GAP_FACTOR,
) -> Sequence:
    """Read a EuRoC/ASL sequence from ``source`` (see the module docstring)."""
    b = _base(source)
    if f"{b}cam0/data.csv" not in source:
        raise EurocError(f"not a EuRoC sequence: {source.describe(b + 'cam0/data.csv')} is missing")
    calib = read_calibration(source, b)
    cam0 = _camera_stream(source, b, "cam0")
    stereo = f"{b}cam1/data.csv" in source
    warnings: list[str] = []
    sensors = calib.cameras[:1]
    if stereo:
        if len(calib.cameras) < 2:
            raise EurocError(
                f"{source.describe(b + 'cam1/data.csv')} exists but {source.describe(b + 'cam1/sensor.yaml')} "
                "does not"
            )
        sensors = calib.cameras[:2]
        cam1 = _camera_stream(source, b, "cam1")
        times = sorted(set(cam0) & set(cam1))
        for cam, stream in (("cam0", cam0), ("cam1", cam1)):
            if len(stream) > len(times):
                warnings.append(
                    f"{len(stream) - len(times)} {cam} images have no {'cam1' if cam == 'cam0' else 'cam0'} "
                    "image with the same timestamp and were left out"
                )
        if not times:
            raise EurocError(f"{source.path}: cam0 and cam1 share no timestamp: no stereo pair")
        frames = [
            Frame(t_ns=t, seq=k, image=source.image_ref(cam0[t]), right=source.image_ref(cam1[t]))
            for k, t in enumerate(times)
        ]
    else:
        frames = [
            Frame(t_ns=t, seq=k, image=source.image_ref(m)) for k, (t, m) in enumerate(sorted(cam0.items()))
        ]
    cameras = [s.camera for s in sensors]
    T_b_c = [s.T_b_c for s in sensors]
    if camera is not None:
        cameras[0] = camera.camera
        if camera.T_b_c is not None:
            T_b_c[0] = np.array(camera.T_b_c, dtype=np.float64)
    samples = read_sample_streams(
        source, f"{b}imu0/data.csv", f"{b}odometry0/data.csv", f"{b}gps0/data.csv", gap_factor
    )
    warnings += samples.warnings
    odometry: OdometryNoise | None = None
    if samples.odometry_t_ns.size:
        # simulation.json sits beside mav0/ (the simulator's output folder)
        doc = read_simulation_json(source)
        odometry = odometry_noise(doc, source.describe("simulation.json")) if doc is not None else None
    ground_truth = None
    gt_csv = f"{b}{GROUND_TRUTH}"
    if gt_csv in source:
        try:
            ground_truth = parse_euroc_csv(source.read_text(gt_csv), source.describe(gt_csv))
        except TrajectoryFormatError as e:
            raise EurocError(str(e)) from e
    return Sequence(
        name=name,
        format="euroc",
        cameras=cameras,
        T_b_c=T_b_c,
        frame_list=frames,
        imu_noise=calib.imu_noise if samples.imu_t_ns.size else None,
        ground_truth=ground_truth,
        ground_truth_frame="body",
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
