"""The sensor setup of a session: its cameras with their extrinsics, and the JSON document of
``POST /v1/sessions`` that carries them (DESIGN.md, "Conventions": ``T_b_c`` maps camera to body).

Imports neither gtsam nor OpenCV: the API process parses setups with it.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Final, Literal, get_args

import numpy as np
from numpy.typing import NDArray

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan
from slam_service.messages import SensorKind
from slam_service.service.engine_errors import EngineError

FloatArray = NDArray[np.float64]

_RIGID_TOL: Final = 1e-6


def _field(doc: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(doc, Mapping):
        raise EngineError(f"{where} must be an object, got {type(doc).__name__}")
    if key not in doc:
        raise EngineError(f"{where}.{key} is missing")
    return doc[key]


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise EngineError(f"{where} must be a finite number, got {value!r}")
    return float(value)


def _rigid(value: Any, where: str) -> FloatArray:
    try:
        T = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise EngineError(f"{where} must be 4 rows of 4 numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise EngineError(f"{where} must be 4 rows of 4 finite numbers, got shape {T.shape}")
    R = T[:3, :3]
    if (
        np.abs(R.T @ R - np.eye(3)).max() > _RIGID_TOL
        or abs(np.linalg.det(R) - 1.0) > _RIGID_TOL
        or np.any(T[3] != [0.0, 0.0, 0.0, 1.0])
    ):
        raise EngineError(f"{where} is not a rigid transform (tolerance {_RIGID_TOL})")
    return T


def camera_from_document(doc: Mapping[str, Any], where: str = "camera") -> tuple[CameraModel, FloatArray]:
    """A camera of the session JSON (model, width, height, intrinsics, distortion, T_b_c)."""
    model = _field(doc, "model", where)
    if model not in ("pinhole", "fisheye"):
        raise EngineError(f"{where}.model must be 'pinhole' or 'fisheye', got {model!r}")
    k = _field(doc, "intrinsics", where)
    fu, fv, cu, cv = (
        _number(_field(k, n, f"{where}.intrinsics"), f"{where}.intrinsics.{n}") for n in "fu fv cu cv".split()
    )
    skew = _number(k.get("skew", 0.0), f"{where}.intrinsics.skew")
    dist = doc.get("distortion") or {"model": "none", "coefficients": []}
    d_model = _field(dist, "model", f"{where}.distortion")
    coeffs = [
        _number(c, f"{where}.distortion.coefficients[{i}]")
        for i, c in enumerate(dist.get("coefficients", []))
    ]
    distortion: RadTan | Equidistant | None
    allowed: dict[str, tuple[int, ...]] = (
        {"none": (0,), "radtan": (4, 5)} if model == "pinhole" else {"equidistant": (4,)}
    )
    if d_model not in allowed or len(coeffs) not in allowed[d_model]:
        counts = "; ".join(f"{m}: {' or '.join(map(str, n))}" for m, n in allowed.items())
        raise EngineError(
            f"{where}.distortion: a {model} camera takes model and coefficient count {counts}, "
            f"got {d_model!r} with {len(coeffs)}"
        )
    if d_model == "radtan":
        distortion = RadTan(*coeffs)
    elif d_model == "equidistant":
        distortion = Equidistant(*coeffs)
    else:
        distortion = None
    width, height = _field(doc, "width", where), _field(doc, "height", where)
    try:
        cam = CameraModel(width, height, fu, fv, cu, cv, skew, distortion)
    except CameraError as e:
        raise EngineError(f"{where}: {e}") from None
    T = doc.get("T_b_c")
    return cam, (np.eye(4) if T is None else _rigid(T, f"{where}.T_b_c"))


def camera_to_document(camera: CameraModel, T_b_c: FloatArray) -> dict[str, Any]:
    """The session JSON of a camera (the inverse of :func:`camera_from_document`)."""
    d = camera.distortion
    if isinstance(d, RadTan):
        dist: dict[str, Any] = {"model": "radtan", "coefficients": [d.k1, d.k2, d.p1, d.p2, d.k3]}
        if d.k3 == 0.0:
            dist["coefficients"] = dist["coefficients"][:4]
    elif isinstance(d, Equidistant):
        dist = {"model": "equidistant", "coefficients": [d.k1, d.k2, d.k3, d.k4]}
    else:
        dist = {"model": "none", "coefficients": []}
    return {
        "model": "fisheye" if isinstance(d, Equidistant) else "pinhole",
        "width": int(camera.width),
        "height": int(camera.height),
        "intrinsics": {
            "fu": float(camera.fu),
            "fv": float(camera.fv),
            "cu": float(camera.cu),
            "cv": float(camera.cv),
            "skew": float(camera.skew),
        },
        "distortion": dist,
        "T_b_c": np.asarray(T_b_c, dtype=np.float64).tolist(),
    }


# --------------------------------------------------------------------------- distortion bounds
_EDGE_SAMPLES: Final = 257  # pixels along each image edge (the distortion is largest at the edges)
_GRID_SAMPLES: Final = 33  # an interior grid of this many pixels a side
_RADTAN_NAMES: Final = ("k1", "k2", "p1", "p2", "k3")
_EQUIDISTANT_NAMES: Final = ("k1", "k2", "k3", "k4")


@dataclass(frozen=True)
class DistortionFault:
    """Why a camera's distortion cannot be inverted over its image: ``pixel`` has no undistorted ray;
    ``coefficient`` is the index of the coefficient that, set to 0 alone, makes the image invert (None when
    no single one does)."""

    pixel: tuple[float, float]
    coefficient: int | None
    message: str


def _region_pixels(camera: CameraModel) -> FloatArray:
    """Pixels that must unproject: the image's edges and an interior grid for radtan; for equidistant
    (fisheye) the same inside the largest circle about the principal point that fits in the image, as a
    fisheye image's corners may lie outside the lens's field of view."""
    lo_u, hi_u, lo_v, hi_v = -0.5, camera.width - 0.5, -0.5, camera.height - 0.5
    eu, ev = np.linspace(lo_u, hi_u, _EDGE_SAMPLES), np.linspace(lo_v, hi_v, _EDGE_SAMPLES)
    gu, gv = np.meshgrid(np.linspace(lo_u, hi_u, _GRID_SAMPLES), np.linspace(lo_v, hi_v, _GRID_SAMPLES))
    edges = [
        np.stack([eu, np.full_like(eu, lo_v)], -1),
        np.stack([eu, np.full_like(eu, hi_v)], -1),
        np.stack([np.full_like(ev, lo_u), ev], -1),
        np.stack([np.full_like(ev, hi_u), ev], -1),
    ]
    px = np.concatenate([*edges, np.stack([gu.ravel(), gv.ravel()], -1)])
    if not isinstance(camera.distortion, Equidistant):
        return px
    rho = min(camera.cu - lo_u, hi_u - camera.cu, camera.cv - lo_v, hi_v - camera.cv)
    a = np.linspace(0.0, 2.0 * np.pi, 4 * _EDGE_SAMPLES, endpoint=False)
    circle = np.stack([camera.cu + rho * np.cos(a), camera.cv + rho * np.sin(a)], -1)
    inside = np.hypot(px[:, 0] - camera.cu, px[:, 1] - camera.cv) <= rho
    return np.concatenate([circle, px[inside]])


def _first_failure(camera: CameraModel) -> tuple[float, float] | None:
    px = _region_pixels(camera)
    with np.errstate(all="ignore"):  # huge coefficients overflow to inf / NaN: those pixels fail
        _, ok = camera.unproject(px)
    bad = np.flatnonzero(~ok)
    return None if bad.size == 0 else (float(px[bad[0], 0]), float(px[bad[0], 1]))


@functools.lru_cache(maxsize=1024)  # a pure function of the camera; sessions share cameras
def distortion_fault(camera: CameraModel) -> DistortionFault | None:
    """None when every pixel of the image (radtan) or of its inscribed circle (equidistant) has an
    undistorted ray (``CameraModel.unproject``'s Newton inverse converges inside the distortion's valid
    region, notes 2.2), else what fails: the pipeline could not unproject those pixels' features."""
    d = camera.distortion
    if d is None:
        return None
    pixel = _first_failure(camera)
    if pixel is None:
        return None
    names = _RADTAN_NAMES if isinstance(d, RadTan) else _EQUIDISTANT_NAMES
    coeffs = [float(getattr(d, n)) for n in names]
    culprit = None
    for i in sorted(range(len(coeffs)), key=lambda i: -abs(coeffs[i])):  # the largest first
        if coeffs[i] == 0.0:
            continue
        zeroed = [0.0 if j == i else c for j, c in enumerate(coeffs)]
        trial = RadTan(*zeroed) if isinstance(d, RadTan) else Equidistant(*zeroed)
        if _first_failure(replace(camera, distortion=trial)) is None:
            culprit = i
            break
    model = "radtan" if isinstance(d, RadTan) else "equidistant"
    where = "image" if isinstance(d, RadTan) else "image's inscribed circle"
    what = (
        f"coefficients[{culprit}] ({names[culprit]} = {coeffs[culprit]:g}) makes "
        if culprit is not None
        else f"the coefficients ({', '.join(f'{n} = {c:g}' for n, c in zip(names, coeffs, strict=True))}) make "
    )
    message = (
        f"{what}the {model} distortion non-invertible over the {where}: pixel ({pixel[0]:g}, {pixel[1]:g}) "
        "has no undistorted ray (the distortion folds over before the image edge, or overflows)"
    )
    return DistortionFault(pixel, culprit, message)


SampleStreamName = Literal["imu", "odometry", "gps"]

MapMode = Literal["localize", "extend"]
"""How a session takes the map it starts from: only localise in it, or extend it with new keyframes."""

SAMPLE_STREAMS: Final[tuple[SampleStreamName, ...]] = ("imu", "odometry", "gps")

FUSED_IMU_SENSORS: Final[frozenset[str]] = frozenset({"mono-inertial", "stereo-inertial", "rgbd-inertial"})
"""The sensors whose pipeline fuses the IMU (``SlamPipeline(inertial=True)``): the one place that says so;
the other inertial sensors run their visual mode and store their IMU samples."""

_STREAM_NAMES: Final[dict[str, str]] = {
    "imu": "IMU samples",
    "odometry": "wheel odometry",
    "gps": "GPS fixes",
}


def fuses_imu(sensor: str) -> bool:
    """Whether the pipeline of a ``sensor`` session fuses its IMU samples (:data:`FUSED_IMU_SENSORS`)."""
    return sensor in FUSED_IMU_SENSORS


def unused_samples_reason(
    sensor: SensorKind, stream: SampleStreamName, *, odometry: bool = False, gps: bool = False
) -> str | None:
    """Why the pipeline of a ``sensor`` session does not use a sample ``stream``, or None when it does.

    Samples are stored either way (all-or-nothing, in order), so a client can send them before the
    pipeline reads them; the API says so in each batch's acknowledgement. Every stored stream reaches the
    pipeline in time order with the frames (DESIGN.md, "Sensor fusion"); the IMU of a sensor in
    :data:`FUSED_IMU_SENSORS` is fused; odometry and GPS are fused when the setup's ``aiding`` says so
    (``odometry``, ``gps``)."""
    what = _STREAM_NAMES[stream]
    if stream == "imu":
        if fuses_imu(sensor):
            return None
        if not sensor.endswith("-inertial"):
            return (
                f"sensor {sensor!r} has no IMU in its setup (only the *-inertial sessions "
                f"declare one): the {what} are stored, not used"
            )
        return (
            f"the pipeline fuses no IMU for sensor {sensor!r} yet (it runs {_visual_mode(sensor)} tracking; "
            f"only {', '.join(sorted(FUSED_IMU_SENSORS))} fuses it): the {what} are stored, not used"
        )
    if (stream == "odometry" and odometry) or (stream == "gps" and gps):
        return None
    return f"the session's setup does not fuse {what} (aiding.{stream} is false): they are stored, not used"


def _visual_mode(sensor: str) -> Literal["mono", "stereo", "rgbd"]:
    return "stereo" if sensor.startswith("stereo") else "rgbd" if sensor.startswith("rgbd") else "mono"


@dataclass(frozen=True)
class ImuSetup:
    """The IMU of an inertial session (``setup.imu``; EuRoC / Kalibr ``imu0/sensor.yaml`` units): the
    noise densities and random walks the backend's preintegration takes (``config.ImuConfig``), the sample
    rate, and Kalibr's time shift ``t_imu = t_cam + time_offset_s``. The camera-to-IMU extrinsics are the
    cameras' ``T_b_c`` (B is the IMU frame)."""

    gyro_noise_density: float  # rad / s / sqrt(Hz)
    gyro_random_walk: float  # rad / s^2 / sqrt(Hz)
    accel_noise_density: float  # m / s^2 / sqrt(Hz)
    accel_random_walk: float  # m / s^3 / sqrt(Hz)
    rate_hz: float
    time_offset_s: float = 0.0

    NOISE_FIELDS: ClassVar[tuple[str, ...]] = (
        "gyro_noise_density",
        "gyro_random_walk",
        "accel_noise_density",
        "accel_random_walk",
    )

    @property
    def noise(self) -> dict[str, float]:
        """The fields of ``config.ImuConfig`` this setup gives (``config.PipelineConfig.with_imu_noise``)."""
        return {f: getattr(self, f) for f in self.NOISE_FIELDS}

    @property
    def time_offset_ns(self) -> int:
        return round(self.time_offset_s * 1e9)

    @classmethod
    def from_document(cls, doc: Any, where: str = "setup.imu") -> ImuSetup:
        """Parse ``setup.imu``; a missing, unknown or out-of-range field raises :class:`EngineError` naming it."""
        if not isinstance(doc, Mapping):
            raise EngineError(f"{where} must be an object, got {type(doc).__name__}")
        known = (*cls.NOISE_FIELDS, "rate_hz", "time_offset_s")
        unknown = sorted(set(doc) - set(known))
        if unknown:
            raise EngineError(f"{where}.{unknown[0]} is not a field (the fields: {', '.join(known)})")
        values = {}
        for name in (*cls.NOISE_FIELDS, "rate_hz"):
            value = _number(_field(doc, name, where), f"{where}.{name}")
            if value <= 0.0:
                raise EngineError(f"{where}.{name} must be > 0, got {value!r}")
            values[name] = value
        offset = _number(doc.get("time_offset_s", 0.0), f"{where}.time_offset_s")
        if not abs(offset) < 1.0:
            raise EngineError(f"{where}.time_offset_s must lie in (-1, 1) s, got {offset!r}")
        return cls(**values, time_offset_s=offset)

    def to_document(self) -> dict[str, float]:
        return {**self.noise, "rate_hz": self.rate_hz, "time_offset_s": self.time_offset_s}


@dataclass(frozen=True)
class SessionSetup:
    """The cameras of a session (what ``pipeline.slam.SensorSetup`` needs, without importing gtsam), and the
    IMU of an inertial one.

    ``pipeline_mode`` is the visual mode the pipeline runs; ``inertial`` says whether it also fuses the IMU
    (:data:`FUSED_IMU_SENSORS`). An inertial sensor the pipeline does not fuse yet runs its visual part;
    ``warnings`` says so."""

    sensor: SensorKind
    cameras: tuple[CameraModel, ...]
    T_b_c: tuple[FloatArray, ...]
    depth_scale: float = 1000.0
    depth_invalid: tuple[float, ...] = (0.0,)
    imu: ImuSetup | None = None  # None: the configuration's ImuConfig noise (the API requires it)
    odometry: bool = False  # fuse wheel odometry (setup.aiding.odometry)
    gps: bool = False  # fuse GPS fixes (setup.aiding.gps)
    # the map the session starts from (setup.map_id; its copy is DataDir.start_map_path) and whether it
    # only localises in it (setup.mode: localize) or extends it (extend)
    map_id: str | None = None
    map_mode: MapMode | None = None

    def __post_init__(self) -> None:
        if self.sensor not in get_args(SensorKind):
            raise EngineError(f"sensor must be one of {', '.join(get_args(SensorKind))}, got {self.sensor!r}")
        n = 2 if self.sensor.startswith("stereo") else 1
        if len(self.cameras) != n or len(self.T_b_c) != n:
            raise EngineError(
                f"sensor {self.sensor!r} takes {n} camera(s) with T_b_c, got {len(self.cameras)} cameras "
                f"and {len(self.T_b_c)} transforms"
            )
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise EngineError(f"depth scale must be a positive number, got {self.depth_scale!r}")
        if self.imu is not None and not self.sensor.endswith("-inertial"):
            raise EngineError(f"setup.imu is only for the inertial sensors, not {self.sensor!r}")
        if (self.map_id is None) != (self.map_mode is None):
            raise EngineError("setup.mode goes with setup.map_id: both or neither")
        if self.map_mode is not None and self.map_mode not in get_args(MapMode):
            raise EngineError(
                f"setup.mode must be one of {', '.join(get_args(MapMode))}, got {self.map_mode!r}"
            )

    @property
    def pipeline_mode(self) -> Literal["mono", "stereo", "rgbd"]:
        return _visual_mode(self.sensor)

    @property
    def localize_only(self) -> bool:
        """Whether the pipeline only localises in its start map (``map_import.take_map``)."""
        return self.map_mode == "localize"

    @property
    def inertial(self) -> bool:
        """Whether the pipeline fuses the IMU (``SlamPipeline(inertial=True)``)."""
        return fuses_imu(self.sensor)

    @property
    def warnings(self) -> tuple[str, ...]:
        if self.sensor.endswith("-inertial") and not self.inertial:
            return (
                f"sensor {self.sensor!r}: the pipeline fuses no IMU for it yet; it runs {self.pipeline_mode} "
                "only (its IMU samples are stored)",
            )
        return ()

    @classmethod
    def from_document(cls, doc: Mapping[str, Any]) -> SessionSetup:
        """Parse the setup JSON of ``POST /v1/sessions`` (as the store keeps it in ``SessionRecord.setup``)."""
        sensor = _field(doc, "sensor", "setup")
        cams = _field(doc, "cameras", "setup")
        if not isinstance(cams, Sequence) or isinstance(cams, str) or not cams:
            raise EngineError("setup.cameras must be a non-empty list")
        parsed = [camera_from_document(c, f"setup.cameras[{i}]") for i, c in enumerate(cams)]
        depth = doc.get("depth") or {}
        if str(sensor).startswith("rgbd") and not depth:
            raise EngineError(f"setup.depth is missing (sensor {sensor!r} needs its scale)")
        invalid = depth.get("invalid", [0])
        imu = doc.get("imu")
        aiding = doc.get("aiding") or {}
        if not isinstance(aiding, Mapping):
            raise EngineError("setup.aiding must be an object with 'odometry' and 'gps'")
        flags = {k: aiding.get(k, False) for k in ("odometry", "gps")}
        for k, v in flags.items():
            if not isinstance(v, bool):
                raise EngineError(f"setup.aiding.{k} must be true or false, got {v!r}")
        map_id = doc.get("map_id")
        if map_id is not None and not isinstance(map_id, str):
            raise EngineError(f"setup.map_id must be a string, got {map_id!r}")
        map_mode = doc.get("mode")
        if map_id is not None and map_mode is None:
            map_mode = "extend"  # the API's default
        return cls(
            sensor=sensor,
            cameras=tuple(c for c, _ in parsed),
            T_b_c=tuple(T for _, T in parsed),
            depth_scale=_number(depth.get("scale", 1000.0), "setup.depth.scale"),
            depth_invalid=tuple(_number(v, f"setup.depth.invalid[{i}]") for i, v in enumerate(invalid))
            or (0.0,),
            imu=None if imu is None else ImuSetup.from_document(imu),
            odometry=flags["odometry"],
            gps=flags["gps"],
            map_id=map_id,
            map_mode=map_mode,
        )

    def to_document(self) -> dict[str, Any]:
        """The setup JSON (``from_document(to_document())`` gives the same setup)."""
        doc: dict[str, Any] = {
            "sensor": self.sensor,
            "cameras": [camera_to_document(c, T) for c, T in zip(self.cameras, self.T_b_c, strict=True)],
        }
        if self.sensor.startswith("rgbd"):
            doc["depth"] = {"scale": self.depth_scale, "invalid": [int(v) for v in self.depth_invalid]}
        if self.imu is not None:
            doc["imu"] = self.imu.to_document()
        if self.odometry or self.gps:
            doc["aiding"] = {"odometry": self.odometry, "gps": self.gps}
        if self.map_id is not None:
            doc["map_id"] = self.map_id
            doc["mode"] = self.map_mode
        return doc
