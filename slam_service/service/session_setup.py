"""The sensor setup of a session: its cameras with their extrinsics, and the JSON document of
``POST /v1/sessions`` that carries them (DESIGN.md, "Conventions": ``T_b_c`` maps camera to body).

Imports neither gtsam nor OpenCV: the API process parses setups with it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final, Literal, get_args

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


@dataclass(frozen=True)
class SessionSetup:
    """The cameras of a session (what ``pipeline.slam.SensorSetup`` needs, without importing gtsam).

    ``pipeline_mode`` is the visual mode the pipeline runs: an inertial sensor runs its visual part (the
    pipeline takes no IMU yet; ``warnings`` says so)."""

    sensor: SensorKind
    cameras: tuple[CameraModel, ...]
    T_b_c: tuple[FloatArray, ...]
    depth_scale: float = 1000.0
    depth_invalid: tuple[float, ...] = (0.0,)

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

    @property
    def pipeline_mode(self) -> Literal["mono", "stereo", "rgbd"]:
        return "stereo" if self.sensor.startswith("stereo") else "rgbd" if self.sensor == "rgbd" else "mono"

    @property
    def warnings(self) -> tuple[str, ...]:
        if self.sensor.endswith("-inertial"):
            return (
                f"sensor {self.sensor!r}: the pipeline takes no IMU yet; it runs {self.pipeline_mode} only",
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
        if sensor == "rgbd" and not depth:
            raise EngineError("setup.depth is missing (sensor 'rgbd' needs its scale)")
        invalid = depth.get("invalid", [0])
        return cls(
            sensor=sensor,
            cameras=tuple(c for c, _ in parsed),
            T_b_c=tuple(T for _, T in parsed),
            depth_scale=_number(depth.get("scale", 1000.0), "setup.depth.scale"),
            depth_invalid=tuple(_number(v, f"setup.depth.invalid[{i}]") for i, v in enumerate(invalid))
            or (0.0,),
        )

    def to_document(self) -> dict[str, Any]:
        """The setup JSON (``from_document(to_document())`` gives the same setup)."""
        doc: dict[str, Any] = {
            "sensor": self.sensor,
            "cameras": [camera_to_document(c, T) for c, T in zip(self.cameras, self.T_b_c, strict=True)],
        }
        if self.sensor == "rgbd":
            doc["depth"] = {"scale": self.depth_scale, "invalid": [int(v) for v in self.depth_invalid]}
        return doc
