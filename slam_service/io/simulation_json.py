"""The sensor noise that a simulated sequence's ``simulation.json`` states (``slam-service simulate``).

``simulation.json`` is the simulator's resolved configuration (``sim/settings.py``; ``io`` does not import
``sim``, so the few fields read here are read as plain JSON). A TUM-layout sequence has no EuRoC
``imu0/sensor.yaml``: its IMU noise is the ``imu`` section; the odometry noise of either layout is the
``odometry`` section (GPS fixes carry their sigma on every line of gps.csv). Unknown fields are ignored;
the fields read must be finite numbers >= 0 (rates > 0), else a :class:`SimulationJsonError` names the
file and the field.
"""

from __future__ import annotations

import json
import math
from typing import Any

from slam_service.io.sequence import ImuNoise, OdometryNoise, SequenceError
from slam_service.io.sequence_source import SequenceSource

SIMULATION_JSON = "simulation.json"
_IMU_FIELDS = (
    "gyro_noise_density",
    "gyro_random_walk",
    "accel_noise_density",
    "accel_random_walk",
    "rate_hz",
)
_ODOMETRY_FIELDS = ("sigma_v", "sigma_omega", "rate_hz")


class SimulationJsonError(SequenceError):
    """A simulation.json that is not JSON or whose noise fields are missing or out of range."""


def _section(doc: dict[str, Any], key: str, fields: tuple[str, ...], name: str) -> list[float]:
    sec = doc.get(key)
    if not isinstance(sec, dict):
        raise SimulationJsonError(f"{name}: field {key!r} is missing or not an object")
    out = []
    for f in fields:
        v = sec.get(f)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise SimulationJsonError(f"{name}: field '{key}.{f}' must be a number, got {v!r}")
        x = float(v)
        ok = x > 0.0 if f == "rate_hz" else x >= 0.0
        if not (math.isfinite(x) and ok):
            raise SimulationJsonError(
                f"{name}: field '{key}.{f}' must be finite and {'> 0' if f == 'rate_hz' else '>= 0'}, got {v!r}"
            )
        out.append(x)
    return out


def parse_simulation_json(text: str, name: str) -> dict[str, Any]:
    """The top-level object of a simulation.json (a syntax error names its line)."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise SimulationJsonError(f"{name}:{e.lineno}: invalid JSON: {e.msg}") from None
    if not isinstance(doc, dict):
        raise SimulationJsonError(f"{name}: expected a JSON object at the top level")
    return doc


def imu_noise(doc: dict[str, Any], name: str) -> ImuNoise:
    """The ``imu`` section as :class:`ImuNoise` (EuRoC sensor.yaml units)."""
    return ImuNoise(*_section(doc, "imu", _IMU_FIELDS, name))


def odometry_noise(doc: dict[str, Any], name: str) -> OdometryNoise:
    """The ``odometry`` section as :class:`OdometryNoise`."""
    return OdometryNoise(*_section(doc, "odometry", _ODOMETRY_FIELDS, name))


def read_simulation_json(source: SequenceSource, member: str = SIMULATION_JSON) -> dict[str, Any] | None:
    """``member`` of ``source`` parsed, or None when the sequence has none."""
    if member not in source:
        return None
    return parse_simulation_json(source.read_text(member), source.describe(member))
